"""Policy files: one self-describing msgpack map, written atomically, loaded strictly.

A file holds everything needed to run a learnt policy with no other data: the task, the
turn rates, the Q table and greedy policy, the active and learnt masks, the perception
model's parameters (so state numbers mean the same thing wherever the file goes) and
their content hash, the provenance, and optionally the learner's state for ``--resume``
and (checkpoints of ``train`` only) the run's state at a tick boundary for an exact one.
The file is an envelope around the content: ``format``, ``version``, the content as msgpack
bytes (``payload``) and the sha256 of exactly those bytes (``sha256``). Loading checks the
digest before it decodes anything inside, so a damaged file (a flipped bit on an SD card, a
checkpoint half-overwritten) is refused whole rather than half-applied; then it checks every
field, type and shape. A wrong, truncated, damaged or hostile file is refused with a
:class:`PolicyFileError` and nothing of it is used.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt

from controller.atomic_file import save_bytes_atomic
from controller.names import TASKS
from controller.perception.model import Perception, PerceptionError
from drivers.base import MAX_TURN_DEG_S
from drivers.errors import NomadLearnError

FORMAT = "nomad-learn/policy"
#: The learner's checkpoint in a run's directory (``train`` and ``run --learn`` alike).
CHECKPOINT = "checkpoint.msgpack"
#: The final policy ``train`` writes beside it.
POLICY = "policy.msgpack"
#: Version 2 added the digest. Version 1 files have none, so nothing shows whether one was
#: damaged: they are refused rather than driven unchecked.
VERSION = 2
#: The version of the run state a ``train`` checkpoint carries beside what was learnt
#: (``run_state``). Version 2 holds the whole run at a tick boundary (the learner's episode,
#: the twin, the tick), so that a resumed run goes on exactly as the killed one would have.
#: A checkpoint without one (format 1: what was learnt alone, as older versions and a
#: robot's ``run --learn`` write) cannot, and ``train --resume`` refuses it.
RUN_STATE_VERSION = 2
MAX_FILE_BYTES = 64 * 1024 * 1024
MAX_STATES = 100_000
MAX_ACTIONS = 64


class PolicyFileError(NomadLearnError):
    """A policy file that cannot be used; the message says what is wrong."""


def encode_array(a: npt.NDArray[Any]) -> dict[str, Any]:
    """A numpy array as a msgpack-friendly map (dtype, shape, raw little-endian bytes)."""
    arr = np.ascontiguousarray(a)
    kinds = {"f": "<f8", "i": "<i8", "b": "|b1", "u": "<i8"}
    if arr.dtype.kind not in kinds:
        raise PolicyFileError(f"cannot store an array of dtype {arr.dtype}")
    dt = kinds[arr.dtype.kind]
    return {"dtype": dt, "shape": list(arr.shape), "data": arr.astype(dt).tobytes()}


def decode_array(raw: object, name: str, dtype: str, ndim: int | None = None) -> npt.NDArray[Any]:
    """Decode and check an array written by :func:`encode_array`."""
    if not isinstance(raw, dict):
        raise PolicyFileError(f"field {name!r}: expected an array map, got {type(raw).__name__}")
    if raw.get("dtype") != dtype:
        raise PolicyFileError(f"field {name!r}: dtype {raw.get('dtype')!r}, expected {dtype!r}")
    shape = raw.get("shape")
    # No dimension can exceed the bytes a file may hold.
    if not isinstance(shape, list) or not all(
        isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= MAX_FILE_BYTES for n in shape
    ):
        raise PolicyFileError(f"field {name!r}: bad shape {shape!r}")
    if ndim is not None and len(shape) != ndim:
        raise PolicyFileError(f"field {name!r}: {len(shape)} dimensions, expected {ndim}")
    data = raw.get("data")
    if not isinstance(data, bytes):
        raise PolicyFileError(f"field {name!r}: data is not bytes")
    itemsize = np.dtype(dtype).itemsize
    count = math.prod(shape)  # exact: numpy would wrap round at 2**63
    if len(data) != count * itemsize:
        raise PolicyFileError(
            f"field {name!r}: {len(data)} bytes for shape {shape} (expected {count * itemsize})"
        )
    arr = np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise PolicyFileError(f"field {name!r}: holds NaN or infinite values")
    return arr


@dataclass
class PolicyFile:
    """A learnt policy and what it needs to run.

    Attributes:
        task: ``"wall-following"`` or ``"door-traversal"``.
        actions_deg_s: the turn rates, deg/s, indexed by action number.
        q: ``(n_states, n_actions)`` Q table.
        greedy: ``(n_states,)`` action index per state.
        active: ``(n_states,)`` states in the steady vector's support.
        learnt: ``(n_states,)`` states labelled learnt.
        perception: the perception model's parameters (see ``controller.perception.model``).
        perception_hash: content hash of those parameters.
        provenance: seed, method, ticks, robot time, created, converged, ...
        learner_state: optional learner state for resuming a killed run.
        run_state: checkpoints of ``train`` only: the run at a tick boundary
            (``version``, ``learner``, ``body``, ``tick``); never in a policy to deploy.
    """

    task: str
    actions_deg_s: tuple[float, ...]
    q: npt.NDArray[np.float64]
    greedy: npt.NDArray[np.int64]
    active: npt.NDArray[np.bool_]
    learnt: npt.NDArray[np.bool_]
    perception: dict[str, Any]
    perception_hash: str
    provenance: dict[str, Any] = field(default_factory=dict)
    learner_state: dict[str, Any] | None = None
    run_state: dict[str, Any] | None = None

    @classmethod
    def of_table(
        cls,
        model: Perception,
        task: str,
        actions_deg_s: tuple[float, ...],
        table: npt.ArrayLike,
        provenance: dict[str, Any] | None = None,
    ) -> PolicyFile:
        """A policy that takes ``table[s]`` (an action index) in each state ``s`` of
        ``model``: a table not learnt, such as a hand-written controller projected onto
        the states, to be driven as a learnt policy is.

        Raises:
            PolicyFileError: the table does not have one valid action per state.
        """
        n, n_actions = model.n_states, len(actions_deg_s)
        greedy = np.asarray(table, dtype=np.int64)
        if greedy.shape != (n,) or not ((greedy >= 0) & (greedy < n_actions)).all():
            raise PolicyFileError(f"a table needs one action in 0..{n_actions - 1} per state ({n})")
        q = np.full((n, n_actions), -1.0)
        q[np.arange(n), greedy] = 0.0
        return cls(
            task=task,
            actions_deg_s=actions_deg_s,
            q=q,
            greedy=greedy.copy(),
            active=np.ones(n, dtype=bool),
            learnt=np.ones(n, dtype=bool),
            perception=model.params,
            perception_hash=model.content_hash,
            provenance=dict(provenance or {}),
        )

    @classmethod
    def constant(
        cls,
        model: Perception,
        task: str,
        actions_deg_s: tuple[float, ...],
        action: int,
        provenance: dict[str, Any] | None = None,
    ) -> PolicyFile:
        """A policy that takes action ``action`` in every state of ``model``.

        Deployment benchmarks and tests use it: its moves are known in advance (a full
        turn circles on the spot, clear of every wall on open floor).
        """
        table = np.full(model.n_states, action, dtype=np.int64)
        return cls.of_table(model, task, actions_deg_s, table, provenance)

    @property
    def n_states(self) -> int:
        """Number of perception states."""
        return int(self.q.shape[0])

    @property
    def policy_id(self) -> str:
        """Short content hash of what decides the robot's moves (greedy table, perception)."""
        h = hashlib.sha256()
        h.update(self.task.encode())
        h.update(np.asarray(self.actions_deg_s, dtype="<f8").tobytes())
        h.update(np.asarray(self.greedy, dtype="<i8").tobytes())
        h.update(self.perception_hash.encode())
        return h.hexdigest()[:12]


#: The envelope's keys; anything else at the top of a file is refused.
_ENVELOPE_KEYS = frozenset({"format", "version", "sha256", "payload"})


def _to_map(pf: PolicyFile) -> dict[str, Any]:
    out: dict[str, Any] = {
        "task": pf.task,
        "actions_deg_s": [float(a) for a in pf.actions_deg_s],
        "n_states": pf.n_states,
        "q": encode_array(pf.q),
        "greedy": encode_array(pf.greedy),
        "active": encode_array(pf.active),
        "learnt": encode_array(pf.learnt),
        "perception": pf.perception,
        "perception_hash": pf.perception_hash,
        "provenance": pf.provenance,
    }
    if pf.learner_state is not None:
        out["learner_state"] = pf.learner_state
    if pf.run_state is not None:
        out["run_state"] = pf.run_state
    return out


def _default(obj: object) -> object:
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def _pack(obj: object) -> bytes:
    data = msgpack.packb(obj, use_bin_type=True, default=_default)
    assert isinstance(data, bytes)
    return data


def seal_payload(payload: bytes) -> bytes:
    """Wrap encoded content in the file's envelope, with the sha256 of those exact bytes.

    Args:
        payload: the content map, msgpack-encoded.

    Returns:
        The bytes of a policy file.
    """
    return _pack(
        {
            "format": FORMAT,
            "version": VERSION,
            "sha256": hashlib.sha256(payload).hexdigest(),
            "payload": payload,
        }
    )


def policy_to_bytes(pf: PolicyFile) -> bytes:
    """Serialise a policy file: its content encoded once, sealed with that encoding's digest."""
    return seal_payload(_pack(_to_map(pf)))


def _require(m: dict[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    if key not in m:
        raise PolicyFileError(f"missing field {key!r}")
    v = m[key]
    if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
        raise PolicyFileError(f"field {key!r}: wrong type {type(v).__name__}")
    return v


def _check_actions(actions: list[Any]) -> list[float]:
    if not 1 <= len(actions) <= MAX_ACTIONS:
        raise PolicyFileError(
            f"field 'actions_deg_s': {len(actions)} turn rates, expected 1 to {MAX_ACTIONS}"
        )
    for i, a in enumerate(actions):
        if isinstance(a, bool) or not isinstance(a, (int, float)):
            raise PolicyFileError(f"field 'actions_deg_s'[{i}]: not a number ({type(a).__name__})")
        # The body would clip a faster rate without a word, so the policy would not do what
        # its table says: such a file is refused rather than driven differently.
        if not abs(a) <= MAX_TURN_DEG_S:
            raise PolicyFileError(
                f"field 'actions_deg_s'[{i}]: {a} deg/s is beyond the robot's "
                f"+-{MAX_TURN_DEG_S:g} deg/s"
            )
    return [float(a) for a in actions]


def _unpack(data: bytes, what: str) -> object:
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_FILE_BYTES,
        )
    except Exception as exc:  # msgpack raises several unrelated types on bad input
        raise PolicyFileError(f"{what} (msgpack: {exc})") from None


def open_envelope(data: bytes) -> bytes:
    """Check a policy file's envelope and digest; return the content's encoded bytes.

    Args:
        data: the file's bytes.

    Returns:
        The payload, whose sha256 matches the one the file holds.

    Raises:
        PolicyFileError: not a policy file, another version, or damaged.
    """
    if len(data) > MAX_FILE_BYTES:
        raise PolicyFileError(f"file of {len(data)} bytes is larger than {MAX_FILE_BYTES}")
    m = _unpack(data, "not a policy file")
    if not isinstance(m, dict):
        raise PolicyFileError("not a policy file: top level is not a map")
    if m.get("format") != FORMAT:
        raise PolicyFileError(f"not a policy file: format {m.get('format')!r}, expected {FORMAT!r}")
    version = _require(m, "version", int)
    if version == 1:
        raise PolicyFileError(
            "policy file version 1 has no digest, so nothing shows it is undamaged; "
            f"this program reads version {VERSION}: train the policy again"
        )
    if version != VERSION:
        raise PolicyFileError(f"policy file version {version}; this program reads {VERSION}")
    extra = sorted(str(k) for k in m if k not in _ENVELOPE_KEYS)
    if extra:
        raise PolicyFileError(f"not a policy file: unknown field {extra[0]!r} beside the payload")
    digest = _require(m, "sha256", str)
    payload = _require(m, "payload", bytes)
    if hashlib.sha256(payload).hexdigest() != digest:
        raise PolicyFileError("damaged: its digest does not match its content")
    return payload


def policy_from_bytes(data: bytes, *, expect_task: str | None = None) -> PolicyFile:
    """Parse and check a policy file.

    The digest is checked first: nothing inside a damaged file is decoded.

    Args:
        data: the file's bytes.
        expect_task: refuse a file for another task.

    Raises:
        PolicyFileError: anything malformed, damaged, inconsistent or of another version.
    """
    m = _unpack(open_envelope(data), "policy payload is not msgpack")
    if not isinstance(m, dict):
        raise PolicyFileError("policy payload is not a map")
    task = _require(m, "task", str)
    if task not in TASKS:
        raise PolicyFileError(f"field 'task': unknown task {task!r}")
    if expect_task is not None and task != expect_task:
        raise PolicyFileError(f"policy is for {task!r}, not {expect_task!r}")
    actions = _check_actions(_require(m, "actions_deg_s", list))
    n_states = _require(m, "n_states", int)
    if not 1 <= n_states <= MAX_STATES:
        raise PolicyFileError(f"field 'n_states': {n_states} out of range")
    n_actions = len(actions)
    q = decode_array(m.get("q"), "q", "<f8", 2)
    if q.shape != (n_states, n_actions):
        raise PolicyFileError(f"field 'q': shape {q.shape}, expected ({n_states}, {n_actions})")
    greedy = decode_array(m.get("greedy"), "greedy", "<i8", 1)
    if greedy.shape != (n_states,) or (
        greedy.size and (greedy.min() < 0 or greedy.max() >= n_actions)
    ):
        raise PolicyFileError("field 'greedy': wrong length or an action out of range")
    active = decode_array(m.get("active"), "active", "|b1", 1)
    learnt = decode_array(m.get("learnt"), "learnt", "|b1", 1)
    for name, arr in (("active", active), ("learnt", learnt)):
        if arr.shape != (n_states,):
            raise PolicyFileError(f"field {name!r}: length {arr.shape[0]}, expected {n_states}")
    perception = _require(m, "perception", dict)
    perception_hash = _require(m, "perception_hash", str)
    provenance = _require(m, "provenance", dict)
    learner_state = m.get("learner_state")
    if learner_state is not None and not isinstance(learner_state, dict):
        raise PolicyFileError("field 'learner_state': expected a map")
    run_state = m.get("run_state")
    if run_state is not None and not isinstance(run_state, dict):
        raise PolicyFileError("field 'run_state': expected a map")
    # The embedded perception must be the one the hash names, with this many states.

    try:
        model = Perception.from_params(perception)
    except PerceptionError as exc:
        raise PolicyFileError(f"field 'perception': {exc}") from None
    if model.content_hash != perception_hash:
        raise PolicyFileError(
            f"perception hash mismatch: file says {perception_hash}, "
            f"parameters hash to {model.content_hash}"
        )
    if model.n_states != n_states:
        raise PolicyFileError(f"perception has {model.n_states} states, the policy {n_states}")
    return PolicyFile(
        task=task,
        actions_deg_s=tuple(float(a) for a in actions),
        q=q,
        greedy=greedy.astype(np.int64),
        active=active.astype(bool),
        learnt=learnt.astype(bool),
        perception=perception,
        perception_hash=perception_hash,
        provenance=provenance,
        learner_state=learner_state,
        run_state=run_state,
    )


def save_policy(path: str | Path, pf: PolicyFile) -> None:
    """Write a policy file atomically (a reader sees the old file or the new, never half)."""
    save_bytes_atomic(path, policy_to_bytes(pf))


def load_policy(path: str | Path, *, expect_task: str | None = None) -> PolicyFile:
    """Read and check a policy file.

    Raises:
        PolicyFileError: the file is missing, unreadable or malformed.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise PolicyFileError(f"{path}: {size} bytes is larger than {MAX_FILE_BYTES}")
        data = path.read_bytes()
    except FileNotFoundError:
        raise PolicyFileError(f"{path}: no such policy file") from None
    except IsADirectoryError:
        raise PolicyFileError(f"{path}: is a directory, not a policy file") from None
    except OSError as exc:
        raise PolicyFileError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        return policy_from_bytes(data, expect_task=expect_task)
    except PolicyFileError as exc:
        raise PolicyFileError(f"{path}: {exc}") from None


def require_run_state(pf: PolicyFile) -> dict[str, Any]:
    """The run state of a checkpoint ``train --resume`` can go on from exactly (one of
    :data:`RUN_STATE_VERSION`; what is inside it is checked on restore).

    Raises:
        PolicyFileError: the file holds none, or one of another version.
    """
    rs = pf.run_state
    if rs is None:
        raise PolicyFileError(
            "a checkpoint of format 1 holds what was learnt but not the run in progress, so "
            "the run cannot go on exactly as it would have (this program resumes format "
            f"{RUN_STATE_VERSION}): start the run again"
        )
    if rs.get("version") != RUN_STATE_VERSION:
        raise PolicyFileError(
            f"checkpoint format {rs.get('version')!r}; this program resumes format "
            f"{RUN_STATE_VERSION}"
        )
    return rs


def load_checkpoint(path: str | Path) -> PolicyFile:
    """Read a checkpoint ``train --resume`` can go on from (see :func:`require_run_state`).

    Raises:
        PolicyFileError: not a policy file, or not such a checkpoint.
    """
    pf = load_policy(path)
    try:
        require_run_state(pf)
    except PolicyFileError as exc:
        raise PolicyFileError(f"{path}: {exc} (train --force replaces the run)") from None
    return pf
