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
