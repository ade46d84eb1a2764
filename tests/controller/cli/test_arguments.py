"""The CLI's numbers: a bad value is one line naming the flag and exit 2, before any work."""

import pytest

from controller.cli.main import main


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("bad", ["-5", "0", "nan", "inf", "-inf", "1e400", "0.001", "ten"])
def test_evaluate_minutes_must_be_robot_time(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    # The policy file does not exist: a refusal must come before it is even read.
    err = _refused(["evaluate", "--policy", "absent.msgpack", f"--minutes={bad}"], capsys)
    assert "--minutes" in err and "one tick" in err


@pytest.mark.parametrize("bad", ["-5", "0", "nan", "inf"])
def test_train_max_minutes_must_be_robot_time(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(["train", "--out", "absent", "--max-minutes", bad], capsys)
    assert "--max-minutes" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--seed", "-1"],
        ["evaluate", "--policy", "p", "--seed", "-1"],
        ["run", "--driver", "sim", "--seed", "-1"],
        ["bench", "sim", "--seed", "-1"],
        ["bench", "loop", "--seed", "-1"],
        ["bench", "deploy", "--seed", "-1"],
        ["bench", "learning", "--first-seed", "-1"],
        ["train", "--seed", str(2**63)],
        ["train", "--seed", "1.5"],
    ],
)
def test_seeds_are_whole_numbers_from_0(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    err = _refused(argv, capsys)
    assert "seed" in err and "from 0 to 2**63-1" in err


@pytest.mark.parametrize(
    ("flag", "bad"),
    [("--seeds", "0"), ("--seeds", "-3"), ("--workers", "0"), ("--redrives", "-1")],
)
def test_bench_learning_counts(flag: str, bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(["bench", "learning", flag, bad], capsys)
    assert flag in err


def test_run_ticks_at_least_one(capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(["run", "--driver", "sim", "--ticks", "0"], capsys)
    assert "--ticks" in err and "at least 1" in err


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith("nomad-learn ") and out.split()[1][0].isdigit()
