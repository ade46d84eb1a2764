"""Policy files round-trip, and anything malformed, damaged or mismatched is refused clearly."""

import hashlib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from controller.learning.api import ACTIONS_DEG_S
from controller.perception.model import Perception
from controller.policy.file import (
    FORMAT,
    PolicyFile,
    PolicyFileError,
    decode_array,
    load_policy,
    open_envelope,
    policy_from_bytes,
    policy_to_bytes,
    save_policy,
    seal_payload,
)
from controller.policy.greedy import GreedyPolicy


def make_pf(p: Perception) -> PolicyFile:
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 0, size=(p.n_states, len(ACTIONS_DEG_S)))
    return PolicyFile(
        task="wall-following",
        actions_deg_s=ACTIONS_DEG_S,
        q=q,
        greedy=np.argmax(q, axis=1),
        active=np.ones(p.n_states, dtype=bool),
        learnt=np.zeros(p.n_states, dtype=bool),
        perception=p.params,
        perception_hash=p.content_hash,
        provenance={"seed": 1, "method": "rlga"},
    )


def test_round_trip(tmp_path: Path, small_perception: Perception) -> None:
    pf = make_pf(small_perception)
    save_policy(tmp_path / "p.msgpack", pf)
    back = load_policy(tmp_path / "p.msgpack")
    assert np.array_equal(back.q, pf.q) and np.array_equal(back.greedy, pf.greedy)
    assert back.policy_id == pf.policy_id and back.n_states == 220
    assert back.actions_deg_s == ACTIONS_DEG_S
    assert not list(tmp_path.glob(".*tmp"))  # the temporary file is gone
    g = GreedyPolicy(back)
    assert g.perception.content_hash == small_perception.content_hash


def _content(data: bytes) -> dict[str, Any]:
    m = msgpack.unpackb(open_envelope(data), raw=False)
    assert isinstance(m, dict)
    return m


def _reseal(m: dict[str, Any]) -> bytes:
    """Content changed on purpose, sealed again so the field checks behind the digest run."""
    return seal_payload(msgpack.packb(m, use_bin_type=True))


def _mutate(data: bytes, **changes: object) -> bytes:
    m = _content(data)
    m.update(changes)
    return _reseal(m)


def _envelope(data: bytes, **changes: object) -> bytes:
    m = msgpack.unpackb(data, raw=False)
    m.update(changes)
    return msgpack.packb(m, use_bin_type=True)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"task": "juggling"}, "unknown task"),
        ({"n_states": 219}, "'q': shape"),
        ({"perception_hash": "0123456789abcdef"}, "perception hash mismatch"),
        ({"actions_deg_s": ["fast"]}, "actions_deg_s"),
        ({"actions_deg_s": []}, r"'actions_deg_s': 0 turn rates"),
        ({"perception": {"layers": 3}}, "'perception'"),
    ],
)
def test_malformed_fields_are_refused(
    small_perception: Perception, change: dict[str, object], message: str
) -> None:
    data = _mutate(policy_to_bytes(make_pf(small_perception)), **change)
    with pytest.raises(PolicyFileError, match=message):
        policy_from_bytes(data)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"format": "other"}, "not a policy file"),
        ({"version": 99}, "version 99"),
        ({"version": 1}, "version 1 has no digest.*train the policy again"),
        ({"extra": 1}, "unknown field 'extra'"),
        ({"sha256": 7}, "'sha256': wrong type"),
    ],
)
def test_malformed_envelopes_are_refused(
    small_perception: Perception, change: dict[str, object], message: str
) -> None:
    data = _envelope(policy_to_bytes(make_pf(small_perception)), **change)
    with pytest.raises(PolicyFileError, match=message):
        policy_from_bytes(data)


@pytest.mark.parametrize("rates", [[-300.0, 0.0, 300.0], [0.0, 60.5], [float("nan")]])
def test_turn_rates_beyond_the_robot_are_refused(
    small_perception: Perception, rates: list[float]
) -> None:
    pf = make_pf(small_perception)
    pf.actions_deg_s = tuple(rates)
    pf.q = pf.q[:, : len(rates)]
    pf.greedy = np.zeros(pf.n_states, dtype=np.int64)
    with pytest.raises(
        PolicyFileError, match=r"'actions_deg_s'\[\d\]: .* beyond the robot's \+-60"
    ):
        policy_from_bytes(policy_to_bytes(pf))


def test_turn_rates_at_the_limit_load(small_perception: Perception) -> None:
    pf = make_pf(small_perception)
    pf.actions_deg_s = (-60.0, *ACTIONS_DEG_S[1:-1], 60.0)
    assert policy_from_bytes(policy_to_bytes(pf)).actions_deg_s[-1] == 60.0


def test_the_digest_covers_the_exact_payload(small_perception: Perception) -> None:
    data = policy_to_bytes(make_pf(small_perception))
    m = msgpack.unpackb(data, raw=False)
    assert m["format"] == FORMAT and m["version"] == 2
    assert m["sha256"] == hashlib.sha256(m["payload"]).hexdigest()


def test_a_damaged_file_is_refused_naming_it(tmp_path: Path, small_perception: Perception) -> None:
    path = tmp_path / "p.msgpack"
    save_policy(path, make_pf(small_perception))
    data = bytearray(path.read_bytes())
    # 64 bytes flipped inside the Q table's data: still valid msgpack, still plausible floats.
    start = data.index(np.asarray(make_pf(small_perception).q, "<f8").tobytes()[:16]) + 800
    for k in range(start, start + 64):
        data[k] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(PolicyFileError, match=r"p\.msgpack: damaged: its digest does not match"):
        load_policy(path)


def test_random_bytes_in_a_checkpoint_are_refused(
    tmp_path: Path, small_perception: Perception
) -> None:
    pf = make_pf(small_perception)
    pf.learner_state = {"pinned": list(range(50)), "generation": 3}
    path = tmp_path / "checkpoint.msgpack"
    save_policy(path, pf)
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = np.random.default_rng(1).bytes(64)
    path.write_bytes(bytes(data))
    with pytest.raises(
        PolicyFileError, match=r"checkpoint\.msgpack: damaged: its digest does not match"
    ):
        load_policy(path, expect_task="wall-following")


_SAMPLE: dict[str, bytes] = {}


def _sample(p: Perception) -> bytes:
    if "data" not in _SAMPLE:
        pf = make_pf(p)
        pf.learner_state = {"pinned": [1, 2, 3]}
        _SAMPLE["data"] = policy_to_bytes(pf)
    return _SAMPLE["data"]


def _load_or_refuse(data: bytes, original: bytes) -> None:
    try:
        policy_from_bytes(data)
    except PolicyFileError:
        return
    # Loading anything but the original bytes would be changed content taken as good.
    assert data == original


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_any_flipped_byte_is_refused(small_perception: Perception, data: st.DataObject) -> None:
    original = _sample(small_perception)
    at = data.draw(st.integers(0, len(original) - 1), label="at")
    mask = data.draw(st.integers(1, 255), label="mask")
    damaged = bytearray(original)
    damaged[at] ^= mask
    _load_or_refuse(bytes(damaged), original)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_any_spliced_bytes_are_refused(small_perception: Perception, data: st.DataObject) -> None:
    original = _sample(small_perception)
    at = data.draw(st.integers(0, len(original)), label="at")
    cut = data.draw(st.integers(0, 64), label="cut")
    junk = data.draw(st.binary(min_size=0, max_size=64), label="junk")
    spliced = original[:at] + junk + original[at + cut :]
    assume(spliced != original)
    _load_or_refuse(spliced, original)


def test_missing_field_and_bad_array(small_perception: Perception) -> None:
    data = policy_to_bytes(make_pf(small_perception))
    m = _content(data)
    del m["greedy"]
    with pytest.raises(PolicyFileError, match="greedy"):
        policy_from_bytes(_reseal(m))
    m = _content(data)
    m["q"]["data"] = m["q"]["data"][:-8]
    with pytest.raises(PolicyFileError, match=r"'q'.*bytes"):
        policy_from_bytes(_reseal(m))
    m = _content(data)
    g = np.frombuffer(m["greedy"]["data"], dtype="<i8").copy()
    g[3] = 9
    m["greedy"]["data"] = g.tobytes()
    with pytest.raises(PolicyFileError, match="out of range"):
        policy_from_bytes(_reseal(m))


def test_truncated_and_garbage_files(tmp_path: Path, small_perception: Perception) -> None:
    data = policy_to_bytes(make_pf(small_perception))
    (tmp_path / "cut.msgpack").write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyFileError, match=r"cut\.msgpack"):
        load_policy(tmp_path / "cut.msgpack")
    (tmp_path / "junk").write_bytes(b"\xc1\x00garbage")
    with pytest.raises(PolicyFileError, match="not a policy file"):
        load_policy(tmp_path / "junk")
    with pytest.raises(PolicyFileError, match="no such policy file"):
        load_policy(tmp_path / "missing.msgpack")


def test_wrong_task_is_refused(small_perception: Perception) -> None:
    data = policy_to_bytes(make_pf(small_perception))
    with pytest.raises(PolicyFileError, match="not 'door-traversal'"):
        policy_from_bytes(data, expect_task="door-traversal")


def test_failed_save_keeps_the_old_file(tmp_path: Path, small_perception: Perception) -> None:
    pf = make_pf(small_perception)
    path = tmp_path / "p.msgpack"
    save_policy(path, pf)
    before = path.read_bytes()
    bad = make_pf(small_perception)
    bad.provenance = {"x": object()}
    with pytest.raises(TypeError):
        save_policy(path, bad)
    assert path.read_bytes() == before
    assert not list(tmp_path.glob(".*tmp"))


@pytest.mark.parametrize("shape", [[False], [True, 3], [2**70], [2**26, 2**26, 2**26], [-1]])
def test_an_array_of_an_impossible_shape_is_refused(shape: list[object]) -> None:
    # [2**26] * 3 has a size numpy's product wraps round to 0, which empty data would match.
    with pytest.raises(PolicyFileError, match="shape"):
        decode_array({"dtype": "<f8", "shape": shape, "data": b""}, "x", "<f8")


def test_a_table_not_learnt_becomes_a_policy_that_drives_it(small_perception: Perception) -> None:
    n = small_perception.n_states
    table = np.arange(n) % len(ACTIONS_DEG_S)
    pf = PolicyFile.of_table(small_perception, "wall-following", ACTIONS_DEG_S, table)
    assert np.array_equal(pf.greedy, table)
    # Its Q table agrees with it, so a reader of either sees the same policy.
    assert np.array_equal(np.argmax(pf.q, axis=1), table)
    assert policy_from_bytes(policy_to_bytes(pf)).policy_id == pf.policy_id
    for bad in (table[:-1], np.full(n, len(ACTIONS_DEG_S)), np.full(n, -1)):
        with pytest.raises(PolicyFileError, match="one action"):
            PolicyFile.of_table(small_perception, "wall-following", ACTIONS_DEG_S, bad)
