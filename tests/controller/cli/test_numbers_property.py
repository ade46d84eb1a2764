"""Whatever is typed for a number, the CLI answers exit 0 or 2 and never a traceback."""

import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.cli import arguments
from controller.cli.main import main
from controller.policy.file import POLICY

# Numbers as a person might type them (negative, huge, nan, inf, 1e400) and text that is none.
NUMBERS = st.one_of(
    st.floats().map(repr),
    st.integers(min_value=-(2**80), max_value=2**80).map(str),
    st.sampled_from(["nan", "inf", "-inf", "1e400", "-0", "0x10", "1_000", " 7 ", ""]),
    st.text(max_size=8),
)
# Small budgets, so that every accepted value is a drive or a run of a few ticks.
SMALL_MINUTES = st.one_of(
    st.floats(max_value=0.05).map(repr),
    st.sampled_from(["nan", "inf", "-inf", "0", "-5", "0.005", "0.02"]),
    st.text(max_size=5),
)
SEEDS = st.one_of(
    st.integers(min_value=-(2**70), max_value=2**70).map(str),
    st.sampled_from([str(2**63 - 1), str(2**63), "-1", "1.5", "1e3"]),
    st.text(max_size=5),
)
PROPERTY = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)


def _exit_code(argv: list[str], capsys: pytest.CaptureFixture[str]) -> int:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    if code == 2:
        assert sum(": error: " in line for line in err.splitlines()) == 1, err
    return code


@PROPERTY
@given(text=NUMBERS)
def test_the_types_accept_or_explain(text: str) -> None:
    for rule in (
        arguments.robot_minutes,
        arguments.seed,
        arguments.positive_int,
        arguments.non_negative_int,
    ):
        try:
            value = rule(text)
        except Exception as exc:
            assert type(exc).__name__ == "ArgumentTypeError" and repr(text) in str(exc)
            continue
        assert math.isfinite(value)


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("policy") / "run"
    assert main(["train", "--out", str(run), "--max-minutes", "0.005", "--quiet"]) == 0
    return run / POLICY


@PROPERTY
@given(minutes=SMALL_MINUTES, seed=SEEDS)
def test_evaluate_numbers(
    policy: Path, minutes: str, seed: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["evaluate", "--policy", str(policy), f"--minutes={minutes}", f"--seed={seed}"]
    assert _exit_code([*argv, "--json"], capsys) in (0, 2)


@PROPERTY
@given(minutes=NUMBERS, seed=SEEDS)
def test_evaluate_numbers_of_any_size_are_refused_or_parsed(
    minutes: str, seed: str, capsys: pytest.CaptureFixture[str]
) -> None:
    # No policy there: an accepted number goes on to a typed error about the file.
    argv = ["evaluate", "--policy", "absent.msgpack", f"--minutes={minutes}", f"--seed={seed}"]
    assert _exit_code(argv, capsys) == 2


@settings(PROPERTY, max_examples=20)
@given(minutes=SMALL_MINUTES, seed=SEEDS)
def test_train_numbers(minutes: str, seed: str, capsys: pytest.CaptureFixture[str]) -> None:
    with tempfile.TemporaryDirectory() as folder:
        argv = ["train", "--out", str(Path(folder) / "run"), "--quiet", "--json"]
        assert _exit_code([*argv, f"--max-minutes={minutes}", f"--seed={seed}"], capsys) in (0, 2)
