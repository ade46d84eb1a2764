"""The CLI tree: every subcommand registers and answers --help."""

import subprocess
import sys

import pytest

from controller.cli.main import build_parser, main


def test_every_subcommand_registers() -> None:
    parser = build_parser()
    assert parser.prog == "nomad-learn"


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--help"],
        ["evaluate", "--help"],
        ["bench", "sim", "--help"],
        ["bench", "learning", "--help"],
        ["bench", "loop", "--help"],
        ["bench", "deploy", "--help"],
        ["perception", "check", "--help"],
        ["run", "--help"],
        ["sim", "serve-serial", "--help"],
        ["deploy", "--help"],
        ["monitor", "--help"],
        ["keygen", "--help"],
    ],
)
def test_help(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0


@pytest.mark.parametrize(
    "argv",
    [
        ["train"],
        ["evaluate"],
        ["bench", "sim"],
        ["bench", "learning"],
        ["perception", "fit"],
        ["run"],
        ["sim", "serve-serial"],
        ["deploy"],
        ["monitor"],
        ["keygen"],
    ],
)
def test_help_says_what_the_command_does_and_its_defaults(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as ended:
        main([*argv, "--help"])
    assert ended.value.code == 0
    text = capsys.readouterr().out
    # A description paragraph after the usage block, and no "(default: None)" noise.
    paragraphs = [p for p in text.split("\n\n") if p.strip()]
    assert not paragraphs[1].lstrip().startswith(("options:", "positional arguments:"))
    assert "(default: None)" not in text and "(default: False)" not in text


def test_help_shows_the_defaults_of_numbers(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    assert "(default: 10.0)" in capsys.readouterr().out  # --minutes


def test_a_command_loads_only_its_own_module() -> None:
    # `--version` and `keygen` need neither the twin's compiled kernels nor MQTT; `train`
    # needs the kernels but not MQTT. Each in a fresh interpreter, as a shell starts it.
    code = (
        "import sys\n"
        "from controller.cli.main import main\n"
        "try:\n"
        "    main(sys.argv[1:])\n"
        "except SystemExit:\n"
        "    pass\n"
        "names = sorted(m for m in ('numba', 'aiomqtt', 'foxglove') if m in sys.modules)\n"
        "print(' '.join(names), file=sys.stderr)\n"
    )
    loaded = {
        argv: subprocess.run(
            [sys.executable, "-c", code, *argv.split()], capture_output=True, text=True, check=True
        ).stderr.split()
        for argv in ("--version", "keygen --help", "train --help", "deploy --help")
    }
    assert loaded["--version"] == [] and loaded["keygen --help"] == []
    assert "numba" in loaded["train --help"] and "aiomqtt" not in loaded["train --help"]
    assert "aiomqtt" in loaded["deploy --help"]
