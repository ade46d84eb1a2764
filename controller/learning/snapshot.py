"""A learner's run state in a checkpoint: written as msgpack holds it, read back checked.

What was learnt (the Q table, the counts, the generator, the failures) travels in a
checkpoint's ``learner_state``; a ``train`` checkpoint also carries the run state, which
is what the next tick reads that the earlier ones wrote (the episode so far, the GA's
population and its place in it, the TTD buffer, the task monitor's streak, ...), so that
a killed run resumed goes on exactly as it would have. :class:`StateReader` reads it with
a check on every value: a value of the wrong type, shape or range is refused with a
:class:`~controller.policy.file.PolicyFileError` naming it, never used.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.policy.file import PolicyFileError, decode_array, encode_array
from drivers.base import Pose

#: The largest magnitude a number of a run state may have (times, coordinates, values):
#: far beyond any real run, and far enough below overflow that arithmetic on it stays
#: finite.
MAX_MAGNITUDE = 1e12


def _plain(v: object) -> bool:
    return (
        not isinstance(v, bool)
        and isinstance(v, (int, float))
        and math.isfinite(v)
        and abs(v) <= MAX_MAGNITUDE
    )


def pose_out(pose: Pose | None) -> list[float] | None:
    """A pose as ``[x, y, heading]`` (None stays None)."""
    return None if pose is None else [pose.x, pose.y, pose.heading]


def poses_out(poses: list[Pose]) -> dict[str, Any]:
    """Poses as one ``(n, 3)`` array."""
    return encode_array(np.array([(p.x, p.y, p.heading) for p in poses], dtype=np.float64))


def ints_out(values: list[int] | npt.NDArray[Any]) -> dict[str, Any]:
    """Integers (states, actions, a chromosome) as one int64 array."""
    return encode_array(np.asarray(values, dtype=np.int64))


def floats_out(values: list[float] | npt.NDArray[Any]) -> dict[str, Any]:
    """Numbers (reinforcements, fitness) as one float64 array."""
    return encode_array(np.asarray(values, dtype=np.float64))


def mask_out(mask: npt.NDArray[np.bool_]) -> dict[str, Any]:
    """A per-state mask."""
    return encode_array(np.asarray(mask, dtype=np.bool_))


class StateReader:
    """Checked reads from one map of a run state.

    Args:
        raw: the map.
        where: its name in messages (``run_state.learner``, ...).
    """

    def __init__(self, raw: object, where: str) -> None:
        if not isinstance(raw, dict):
            raise PolicyFileError(f"{where}: expected a map, got {type(raw).__name__}")
        self.raw = raw
        self.where = where

    def _get(self, key: str) -> Any:
        if key not in self.raw:
            raise PolicyFileError(f"{self.where}: missing {key!r}")
        return self.raw[key]

    def _bad(self, key: str, what: str) -> PolicyFileError:
        return PolicyFileError(f"{self.where}.{key}: expected {what}")

    def map(self, key: str) -> StateReader:
        """A nested map."""
        return StateReader(self._get(key), f"{self.where}.{key}")

    def maps(self, key: str) -> list[StateReader]:
        """A list of nested maps."""
        raw = self._get(key)
        if not isinstance(raw, list):
            raise self._bad(key, "a list")
        return [StateReader(v, f"{self.where}.{key}[{i}]") for i, v in enumerate(raw)]

    def flag(self, key: str) -> bool:
        """True or false."""
        v = self._get(key)
        if not isinstance(v, bool):
            raise self._bad(key, "true or false")
        return v

    def integer(self, key: str, lo: int = 0, hi: int | None = None) -> int:
        """An integer in ``[lo, hi)`` (``hi`` None: no upper bound)."""
        v = self._get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo or (hi is not None and v >= hi):
            raise self._bad(key, f"an integer from {lo}" + ("" if hi is None else f" below {hi}"))
        return v

    def opt_integer(self, key: str, lo: int = 0, hi: int | None = None) -> int | None:
        """An integer as :meth:`integer` reads it, or None."""
        return None if self._get(key) is None else self.integer(key, lo, hi)

    def number(self, key: str) -> float:
        """A finite number."""
        v = self._get(key)
        if not _plain(v):
            raise self._bad(key, f"a number within +-{MAX_MAGNITUDE:g}")
        return float(v)

    def text(self, key: str, allowed: tuple[str, ...]) -> str:
        """One of ``allowed``."""
        v = self._get(key)
        if v not in allowed:
            raise self._bad(key, f"one of {', '.join(allowed)}")
        return str(v)

    def pose(self, key: str) -> Pose:
        """A pose written by :func:`pose_out`."""
        v = self._get(key)
        if not isinstance(v, list) or len(v) != 3 or not all(_plain(c) for c in v):
            raise self._bad(key, "a pose [x, y, heading]")
        return Pose(float(v[0]), float(v[1]), float(v[2]))

    def opt_pose(self, key: str) -> Pose | None:
        """A pose, or None."""
        return None if self._get(key) is None else self.pose(key)

    def poses(self, key: str) -> list[Pose]:
        """Poses written by :func:`poses_out`."""
        a = decode_array(self._get(key), f"{self.where}.{key}", "<f8")
        if a.size == 0:
            return []
        if a.ndim != 2 or a.shape[1] != 3 or np.abs(a).max() > MAX_MAGNITUDE:
            raise self._bad(key, "an (n, 3) array of poses")
        return [Pose(float(x), float(y), float(h)) for x, y, h in a]

    def ints(self, key: str, lo: int, hi: int, n: int | None = None) -> list[int]:
        """Integers in ``[lo, hi)`` written by :func:`ints_out` (``n`` of them, if given)."""
        return [int(v) for v in self.int_array(key, lo, hi, n)]

    def int_array(self, key: str, lo: int, hi: int, n: int | None = None) -> npt.NDArray[np.int64]:
        """As :meth:`ints`, as an int64 array."""
        a = decode_array(self._get(key), f"{self.where}.{key}", "<i8", 1)
        if (n is not None and a.shape != (n,)) or (a.size and (a.min() < lo or a.max() >= hi)):
            raise self._bad(key, f"{'' if n is None else n} integers from {lo} below {hi}")
        return a.astype(np.int64)

    def floats(self, key: str, n: int | None = None) -> npt.NDArray[np.float64]:
        """Finite numbers written by :func:`floats_out` (``n`` of them, if given)."""
        a = decode_array(self._get(key), f"{self.where}.{key}", "<f8", 1)
        if (n is not None and a.shape != (n,)) or (a.size and np.abs(a).max() > MAX_MAGNITUDE):
            raise self._bad(key, f"{'' if n is None else n} numbers within +-{MAX_MAGNITUDE:g}")
        return a.astype(np.float64)

    def mask(self, key: str, n: int) -> npt.NDArray[np.bool_]:
        """A mask of ``n`` states written by :func:`mask_out`."""
        a = decode_array(self._get(key), f"{self.where}.{key}", "|b1", 1)
        if a.shape != (n,):
            raise self._bad(key, f"a mask of {n} states")
        return a.astype(np.bool_)

    def masks(self, key: str, n: int) -> list[npt.NDArray[np.bool_]]:
        """A list of masks of ``n`` states."""
        raw = self._get(key)
        if not isinstance(raw, list):
            raise self._bad(key, "a list of masks")
        return [
            StateReader({"m": v}, f"{self.where}.{key}[{i}]").mask("m", n)
            for i, v in enumerate(raw)
        ]

    def int_arrays(self, key: str, lo: int, hi: int, n: int) -> list[npt.NDArray[np.int64]]:
        """A list of int64 arrays of ``n`` values in ``[lo, hi)``."""
        raw = self._get(key)
        if not isinstance(raw, list):
            raise self._bad(key, "a list of arrays")
        return [
            StateReader({"a": v}, f"{self.where}.{key}[{i}]").int_array("a", lo, hi, n)
            for i, v in enumerate(raw)
        ]
