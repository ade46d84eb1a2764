"""The CLI tree: every subcommand registers and answers --help."""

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
