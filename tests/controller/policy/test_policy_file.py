"""Policy files round-trip, and anything malformed or mismatched is refused clearly."""

from pathlib import Path

import msgpack
import numpy as np
import pytest

from controller.learning.api import ACTIONS_DEG_S
from controller.perception.model import Perception
from controller.policy.file import (
    PolicyFile,
    PolicyFileError,
    load_policy,
    policy_from_bytes,
    policy_to_bytes,
    save_policy,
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


def _mutate(data: bytes, **changes: object) -> bytes:
    m = msgpack.unpackb(data, raw=False)
    m.update(changes)
    return msgpack.packb(m, use_bin_type=True)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"format": "other"}, "not a policy file"),
        ({"version": 99}, "version 99"),
        ({"task": "juggling"}, "unknown task"),
        ({"n_states": 219}, "'q': shape"),
        ({"perception_hash": "0123456789abcdef"}, "perception hash mismatch"),
        ({"actions_deg_s": ["fast"]}, "actions_deg_s"),
        ({"perception": {"layers": 3}}, "'perception'"),
    ],
)
def test_malformed_fields_are_refused(
    small_perception: Perception, change: dict[str, object], message: str
) -> None:
    data = _mutate(policy_to_bytes(make_pf(small_perception)), **change)
    with pytest.raises(PolicyFileError, match=message):
        policy_from_bytes(data)


def test_missing_field_and_bad_array(small_perception: Perception) -> None:
    data = policy_to_bytes(make_pf(small_perception))
    m = msgpack.unpackb(data, raw=False)
    del m["greedy"]
    with pytest.raises(PolicyFileError, match="greedy"):
        policy_from_bytes(msgpack.packb(m, use_bin_type=True))
    m = msgpack.unpackb(data, raw=False)
    m["q"]["data"] = m["q"]["data"][:-8]
    with pytest.raises(PolicyFileError, match=r"'q'.*bytes"):
        policy_from_bytes(msgpack.packb(m, use_bin_type=True))
    m = msgpack.unpackb(data, raw=False)
    g = np.frombuffer(m["greedy"]["data"], dtype="<i8").copy()
    g[3] = 9
    m["greedy"]["data"] = g.tobytes()
    with pytest.raises(PolicyFileError, match="out of range"):
        policy_from_bytes(msgpack.packb(m, use_bin_type=True))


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
