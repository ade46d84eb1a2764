"""Perception: sonar ranges to one of 220 states through two layers of Kohonen maps.

Layer 1 is one self-organising map per sonar group (front: sonars 2, 1, 0, 15, 14;
right: 14, 13, 12, 11, 10; for a task that needs both sides, left: 6, 5, 4, 3, 2 as well);
each passes on its winning unit's weights (a quantised, denoised copy of the group's scan)
or, as an option, the unit's two grid coordinates. Layer 2 is a map of 220 units (the
paper's; another grid is an option) over the layer-1 outputs; its winner is the state. Ranges are
clipped to [0.15, ``max_m``] m and scaled as ``0.15 / range`` so that the near readings, which
decide a move, get the resolution. ``max_m`` is the model's own (recorded in the file):
3.0 m by default; wall following's shipped model sees no farther than 1.2 m, so that the
fit does not spend states on far readings (the far side of a room, a corner 2 m ahead),
which a right-wall follower has no use for yet and which differ from room to room
(docs/experiments/competence.md, "How far the states see").

As an option (``nearest_of``), each sonar's input is first the nearest reading of the
sonars centred on it (itself and its neighbours on the ring): a wall struck beyond the
specular limit sends no echo to one transducer while its neighbour still sees it, and
without that the lost echo reads as open floor and moves the scan to another state from
one tick to the next.

As another option (``close_ahead``), every state is split in two by the hand-written
follower's test for something close ahead (``controller.perception.close_ahead``): 440
states, the second half the first's units with a wall just ahead.

As a third (``min2``), the states are read from each sonar's lesser of its last two
readings (:meth:`Perception.steadied`): a drop-out or a reading that misses a wall for one
tick does not move the robot to another state. The scan before is the caller's to keep (the
learner within an episode, a driven policy for its drive): the state of one scan stays a
function of the scan.

A one-layer variant (a 220-unit map straight over the scaled ranges) exists to be
measured against: ``nomad-learn perception check --model FILE`` reports how well a
model's states hold a hand-written wall follower.

The maps are a short vectorised numpy batch SOM rather than a library: the batch rule
is deterministic for a given ``numpy.random.Generator`` (MiniSom seeds a legacy
``RandomState`` of its own), fits 30,000 scans in seconds, and the winner search of one
scan is a single matrix expression that the control loop calls every tick.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt

from controller.atomic_file import save_bytes_atomic
from controller.names import Task
from controller.perception.close_ahead import close_ahead, close_ahead_rows
from drivers.errors import NomadLearnError

FloatArray = npt.NDArray[np.float64]

N_STATES = 220
MIN_RANGE_M = 0.15
MAX_RANGE_M = 3.0
FRONT_SONARS = (2, 1, 0, 15, 14)
RIGHT_SONARS = (14, 13, 12, 11, 10)
LEFT_SONARS = (6, 5, 4, 3, 2)
#: The sonar groups of layer 1, by the sides a task looks to: a right-wall follower needs
#: the front and the right (the paper's); a robot passing between two posts sees the one
#: on its left only through sonars 2 to 6.
SONAR_GROUPS: dict[str, tuple[tuple[int, ...], ...]] = {
    "front-right": (FRONT_SONARS, RIGHT_SONARS),
    "all-round": (LEFT_SONARS, FRONT_SONARS, RIGHT_SONARS),
}
# One shipped model per task. Wall following's is fitted with layer-1 maps of 10 x 10 units
# on scans of 18 rooms drawn at random (``sim rooms --seed 11 --rooms 18``) read to 1.2 m,
# its states split by the follower's test for something close ahead and read from each
# sonar's lesser of its last two readings; the door's on scans of its training map
# (docs/experiments/competence.md, "The default" and "How far the states see").
TASK_MODELS: dict[str, str] = {
    Task.WALL_FOLLOWING: "perception-wall.msgpack",
    Task.DOOR_TRAVERSAL: "perception-door.msgpack",
}
# What ``--paper`` reads its states with: for wall following the model fitted on scans of
# ``training`` alone, with neither split nor filter.
PAPER_MODELS: dict[str, str] = TASK_MODELS | {Task.WALL_FOLLOWING: "perception-training.msgpack"}


#: What a model file may hold, at the top and in each layer-1 group.
_MODEL_KEYS = frozenset(
    {"layers", "groups", "sonars", "states", "min_m", "max_m", "nearest_of", "close_ahead", "min2"}
)
_GROUP_KEYS = frozenset({"sonars", "weights", "rows", "cols", "gain", "output"})

#: Rows of the winner table computed at once when a model is loaded.
_TABLE_BLOCK = 16384


class PerceptionError(NomadLearnError):
    """A perception model that cannot be used."""


#: Widths of the ring window a sonar's input may be the nearest reading of (1: its own).
NEAREST_OF = (1, 3, 5)


@functools.cache
def _ring_windows(width: int) -> npt.NDArray[np.intp]:
    """``(width, 16)``: row ``j`` holds, for every sonar, the ring index ``j - width // 2``
    places from it, so one gather and one minimum give every window (the per-tick call
    pays for one array, not for a roll per neighbour)."""
    offsets = np.arange(width) - width // 2
    return (np.arange(16)[None, :] + offsets[:, None]) % 16


def nearest_of(sonar_m: npt.ArrayLike, width: int) -> FloatArray:
    """Each reading replaced by the nearest of the ``width`` sonars centred on it around
    the ring (rows of 16; ``width`` 1 returns the readings as they are)."""
    r = np.asarray(sonar_m, dtype=np.float64)
    if width == 1:
        return r
    return r[..., _ring_windows(width)].min(axis=-2)


def check_reach(reach: object) -> float:
    """A model's ``max_m``: a number above the sonars' 0.15 m floor and at most 3.0 m (a
    reach beyond would give far readings a resolution no model was fitted with)."""
    if (
        isinstance(reach, bool)
        or not isinstance(reach, (int, float))
        or not MIN_RANGE_M < reach <= MAX_RANGE_M
    ):
        raise PerceptionError(
            f"'max_m' must be a number above {MIN_RANGE_M} and at most {MAX_RANGE_M} m, "
            f"got {reach!r}"
        )
    return float(reach)


def scale_ranges(sonar_m: npt.ArrayLike, width: int = 1, max_m: float = MAX_RANGE_M) -> FloatArray:
    """``0.15 / clip(range, 0.15, max_m)``: 1 when touching, 0.05 at 3 m and beyond (with
    ``max_m`` 3); with ``width`` > 1, of the nearest reading of each sonar's window
    (:func:`nearest_of`)."""
    # minimum(maximum()) rather than clip: the same floats, at a third of clip's cost on the
    # one scan of a tick (state() reads it every 300 ms, the twin's benches every 60 us).
    return MIN_RANGE_M / np.minimum(np.maximum(nearest_of(sonar_m, width), MIN_RANGE_M), max_m)


def grid(rows: int, cols: int) -> FloatArray:
    """Unit coordinates of a ``rows x cols`` map, shape ``(rows*cols, 2)``."""
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    return np.stack([r.ravel(), c.ravel()], axis=1).astype(np.float64)


def winners(weights: FloatArray, x: FloatArray) -> npt.NDArray[np.int64]:
    """Best-matching unit of each row of ``x`` (squared Euclidean distance)."""
    # |w|^2 - 2 w.x (the |x|^2 term does not change the winner).
    d = (weights * weights).sum(axis=1)[None, :] - 2.0 * x @ weights.T
    return np.argmin(d, axis=1).astype(np.int64)


def fit_som(
    data: FloatArray,
    rows: int,
    cols: int,
    rng: np.random.Generator,
    *,
    epochs: int = 30,
    sigma0: float | None = None,
    sigma1: float = 0.5,
) -> FloatArray:
    """Fit a ``rows x cols`` self-organising map by the batch rule.

    Each epoch assigns every sample to its winner, then sets every unit to the
    neighbourhood-weighted mean of the samples, with a Gaussian neighbourhood whose
    width shrinks geometrically from ``sigma0`` to ``sigma1``.

    Returns:
        ``(rows*cols, dim)`` unit weights.
    """
    n_units = rows * cols
    coords = grid(rows, cols)
    w = data[rng.choice(len(data), size=n_units, replace=len(data) < n_units)].copy()
    s0 = sigma0 if sigma0 is not None else max(rows, cols) / 2.0
    d2 = ((coords[:, None, :] - coords[None, :, :]) ** 2).sum(axis=2)
    for e in range(epochs):
        sigma = s0 * (sigma1 / s0) ** (e / max(1, epochs - 1))
        h = np.exp(-d2 / (2.0 * sigma * sigma))
        bmu = winners(w, data)
        onehot_sum = np.zeros((n_units, data.shape[1]))
        np.add.at(onehot_sum, bmu, data)
        counts = np.bincount(bmu, minlength=n_units).astype(np.float64)
        num = h @ onehot_sum
        den = h @ counts
        ok = den > 1e-12
        w[ok] = num[ok] / den[ok, None]
    return w


def _enc(a: FloatArray) -> dict[str, Any]:
    arr = np.ascontiguousarray(a, dtype="<f8")
    return {"dtype": "<f8", "shape": list(arr.shape), "data": arr.tobytes()}


def _dec(raw: object, name: str) -> FloatArray:
    if not isinstance(raw, dict) or raw.get("dtype") != "<f8":
        raise PerceptionError(f"{name}: expected a float64 array map")
    shape = raw.get("shape")
    data = raw.get("data")
    if (
        not isinstance(shape, list)
        or len(shape) != 2
        or not all(isinstance(n, int) and 0 < n <= 100_000 for n in shape)
        or not isinstance(data, bytes)
        or len(data) != 8 * shape[0] * shape[1]
    ):
        raise PerceptionError(f"{name}: bad shape or size")
    arr = np.frombuffer(data, dtype="<f8").reshape(shape).copy()
    if not np.all(np.isfinite(arr)):
        raise PerceptionError(f"{name}: holds NaN or infinite values")
    return arr


def _indices(raw: object, name: str) -> tuple[int, ...]:
    if (
        not isinstance(raw, list)
        or not raw
        or not all(isinstance(i, int) and 0 <= i < 16 for i in raw)
    ):
        raise PerceptionError(f"{name}: expected a list of sonar numbers 0..15")
    return tuple(raw)


@dataclass(frozen=True)
class _Layer1:
    sonars: tuple[int, ...]
    weights: FloatArray
    rows: int
    cols: int
    gain: float
    output: str = "grid"

    def outputs(self, scaled: FloatArray) -> FloatArray:
        x = scaled[:, list(self.sonars)]
        bmu = winners(self.weights, x)
        if self.output == "codebook":
            return self.gain * self.weights[bmu]
        coords = grid(self.rows, self.cols)[bmu]
        span = np.array([max(1, self.rows - 1), max(1, self.cols - 1)], dtype=np.float64)
        return self.gain * coords / span


class Perception:
    """A fitted sonar-to-state model.

    Build one with :func:`fit_perception`, :meth:`from_params` or
    :func:`default_perception`.
    """

    def __init__(self, params: dict[str, Any]) -> None:
        self._params = params
        # A key this version does not read may change what the states mean (as
        # ``nearest_of`` does): refuse the model rather than number its states otherwise.
        unknown = sorted(str(k) for k in params if k not in _MODEL_KEYS)
        if unknown:
            raise PerceptionError(f"unknown model keys {unknown} (a newer model format?)")
        layers = params.get("layers")
        if layers not in (1, 2):
            raise PerceptionError(f"'layers' must be 1 or 2, got {layers!r}")
        self.layers: int = int(layers)
        self._l1: list[_Layer1] = []
        if self.layers == 2:
            groups = params.get("groups")
            if not isinstance(groups, list) or not groups:
                raise PerceptionError("'groups': expected a list of layer-1 maps")
            for i, g in enumerate(groups):
                if not isinstance(g, dict):
                    raise PerceptionError(f"groups[{i}]: expected a map")
                extra = sorted(str(k) for k in g if k not in _GROUP_KEYS)
                if extra:
                    raise PerceptionError(f"groups[{i}]: unknown keys {extra}")
                sonars = _indices(g.get("sonars"), f"groups[{i}].sonars")
                w = _dec(g.get("weights"), f"groups[{i}].weights")
                rows, cols, gain = g.get("rows"), g.get("cols"), g.get("gain")
                if (
                    not isinstance(rows, int)
                    or not isinstance(cols, int)
                    or rows * cols != w.shape[0]
                ):
                    raise PerceptionError(f"groups[{i}]: rows x cols does not match the weights")
                if w.shape[1] != len(sonars):
                    raise PerceptionError(f"groups[{i}]: weights width differs from sonars")
                if not isinstance(gain, (int, float)) or not gain > 0:
                    raise PerceptionError(f"groups[{i}]: bad gain")
                output = g.get("output", "grid")
                if output not in ("grid", "codebook"):
                    raise PerceptionError(f"groups[{i}]: output must be 'grid' or 'codebook'")
                self._l1.append(_Layer1(sonars, w, rows, cols, float(gain), output))
            dim = sum(2 if g.output == "grid" else len(g.sonars) for g in self._l1)
            self._sonars: tuple[int, ...] = ()
        else:
            self._sonars = _indices(params.get("sonars"), "sonars")
            dim = len(self._sonars)
        width = params.get("nearest_of", 1)
        if width not in NEAREST_OF or isinstance(width, bool):
            raise PerceptionError(f"'nearest_of' must be one of {NEAREST_OF}, got {width!r}")
        #: The ring window each sonar's input is the nearest reading of (1: its own).
        self.nearest_of: int = int(width)
        # ``min_m`` is recorded but not read: every model's states start at the sonars'
        # 0.15 m floor, which is also the scaling's numerator.
        #: The farthest range the states tell apart: every reading beyond reads as this.
        self.max_m: float = check_reach(params.get("max_m", MAX_RANGE_M))
        self._w2 = _dec(params.get("states"), "states")
        if self._w2.shape[1] != dim:
            raise PerceptionError(f"'states': width {self._w2.shape[1]}, expected {dim}")
        self._w2_sq = (self._w2 * self._w2).sum(axis=1)
        split = params.get("close_ahead", False)
        if not isinstance(split, bool):
            raise PerceptionError(f"'close_ahead' must be true or false, got {split!r}")
        #: Every state split in two by :func:`close_ahead`: state ``s + units`` is unit
        #: ``s`` with something close ahead.
        self.close_ahead: bool = split
        steadied = params.get("min2", False)
        if not isinstance(steadied, bool):
            raise PerceptionError(f"'min2' must be true or false, got {steadied!r}")
        #: The states are read from :meth:`steadied` ranges.
        self.min2: bool = steadied
        self.content_hash: str = hashlib.sha256(
            msgpack.packb(params, use_bin_type=True)
        ).hexdigest()[:16]
        self._one_scan = self._one_scan_lookup()

    def _one_scan_lookup(self) -> tuple[Any, ...]:
        """What :meth:`state` needs, prepared once.

        With two layers, the state is a function of the layer-1 winners alone (layer 2
        sees only what they pass on), so it is tabulated for every combination of
        winners: a tick then costs one small winner search per group and a table read
        instead of the layer-2 search.
        """
        if self.layers == 1:
            return ((np.array(self._sonars), self._w2, self._w2_sq, 1),), None
        groups = []
        stride = 1
        for g in reversed(self._l1):
            groups.append((np.array(g.sonars), g.weights, (g.weights**2).sum(axis=1), stride))
            stride *= g.weights.shape[0]
        groups.reverse()
        if stride > 1 << 20:  # too many combinations to tabulate: search layer 2 each tick
            return tuple(groups), None
        # Every combination of winners, in the order the strides index them.
        units = [np.arange(g.weights.shape[0]) for g in self._l1]
        combos = np.stack(np.meshgrid(*units, indexing="ij"), axis=-1).reshape(-1, len(units))
        outputs = []
        for k, g in enumerate(self._l1):
            if g.output == "codebook":
                per_unit = g.gain * g.weights
            else:
                span = np.array([max(1, g.rows - 1), max(1, g.cols - 1)], dtype=np.float64)
                per_unit = g.gain * grid(g.rows, g.cols) / span
            outputs.append(per_unit[combos[:, k]])
        x = np.concatenate(outputs, axis=1)
        # In blocks: three groups of 64 units are 262,144 combinations, whose distances to
        # every state at once would take 460 MB.
        table = np.empty(len(x), dtype=np.int64)
        for i in range(0, len(x), _TABLE_BLOCK):
            block = x[i : i + _TABLE_BLOCK]
            table[i : i + _TABLE_BLOCK] = np.argmin(
                self._w2_sq[None, :] - 2.0 * block @ self._w2.T, axis=1
            )
        return tuple(groups), table

    @property
    def n_states(self) -> int:
        """Number of states (units of the last layer, twice as many with
        :attr:`close_ahead`)."""
        return self.units * (2 if self.close_ahead else 1)

    @property
    def units(self) -> int:
        """Units of the last layer."""
        return int(self._w2.shape[0])

    def close_ahead_states(self) -> npt.NDArray[np.bool_]:
        """Which states are of the close-ahead half (none without :attr:`close_ahead`)."""
        mask = np.zeros(self.n_states, dtype=bool)
        if self.close_ahead:
            mask[self.units :] = True
        return mask

    def with_close_ahead(self) -> Perception:
        """This model with every state split by :func:`close_ahead`."""
        return Perception.from_params(dict(self._params, close_ahead=True))

    def with_min2(self) -> Perception:
        """This model reading its states from :meth:`steadied` ranges."""
        return Perception.from_params(dict(self._params, min2=True))

    def steadied(self, sonar_m: FloatArray, previous: FloatArray | None) -> FloatArray:
        """The ranges this model's states are read from: with :attr:`min2`, each sonar's
        lesser of ``sonar_m`` and ``previous`` (the scan of the tick before; None at a
        drive's or an episode's first tick), else ``sonar_m`` as it is."""
        if not self.min2 or previous is None:
            return sonar_m
        return np.minimum(sonar_m, previous)

    @property
    def params(self) -> dict[str, Any]:
        """The parameters (msgpack-ready); :meth:`from_params` rebuilds the model."""
        return self._params

    @classmethod
    def from_params(cls, params: object) -> Perception:
        """Rebuild a model from :attr:`params`; refuses anything malformed."""
        if not isinstance(params, dict):
            raise PerceptionError("perception parameters must be a map")
        return cls(params)

    def nearest_within(self, allowed: npt.NDArray[np.bool_]) -> npt.NDArray[np.int64]:
        """For every state, the closest state (by unit weights) among ``allowed``; with
        :attr:`close_ahead`, one on the same side of the test while there is one."""
        idx = np.flatnonzero(allowed)
        if idx.size == 0:
            return np.arange(self.n_states, dtype=np.int64)
        w = self._w2
        if self.close_ahead:
            # The two halves as one map, one more coordinate apart than any two units are.
            far = np.full((self.units, 1), 1.0 + float(np.ptp(w, axis=0).sum()))
            w = np.vstack([np.hstack([w, np.zeros_like(far)]), np.hstack([w, far])])
        d = ((w[:, None, :] - w[None, idx, :]) ** 2).sum(axis=2)
        return idx[np.argmin(d, axis=1)].astype(np.int64)

    def features(self, sonar_m: npt.ArrayLike) -> FloatArray:
        """The last layer's input for a batch ``(n, 16)`` of scans."""
        scaled = scale_ranges(np.atleast_2d(sonar_m), self.nearest_of, self.max_m)
        if self.layers == 1:
            return scaled[:, list(self._sonars)]
        return np.concatenate([g.outputs(scaled) for g in self._l1], axis=1)

    def states(self, sonar_m: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """State of each scan in a batch ``(n, 16)``."""
        x = self.features(sonar_m)
        d = self._w2_sq[None, :] - 2.0 * x @ self._w2.T
        units = np.argmin(d, axis=1).astype(np.int64)
        if self.close_ahead:
            units += self.units * close_ahead_rows(sonar_m)
        return units

    def state(self, sonar_m: npt.ArrayLike) -> int:
        """State of one scan of 16 ranges in metres (the per-tick call; same as
        :meth:`states` on a batch of one, at a fraction of its cost)."""
        groups, table = self._one_scan
        if table is None and self.layers == 2:
            return int(self.states(np.asarray(sonar_m).reshape(1, -1))[0])
        r = np.asarray(sonar_m, dtype=np.float64).reshape(-1)
        scaled = scale_ranges(r, self.nearest_of, self.max_m)
        index = 0
        for sonars, w, w_sq, stride in groups:
            index += stride * int(np.argmin(w_sq - 2.0 * (w @ scaled[sonars])))
        unit = index if table is None else int(table[index])
        if self.close_ahead and close_ahead(sonar_m):
            return unit + self.units
        return unit

    def to_bytes(self) -> bytes:
        """Serialise the model."""
        data = msgpack.packb(self._params, use_bin_type=True)
        assert isinstance(data, bytes)
        return data

    @classmethod
    def from_bytes(cls, data: bytes) -> Perception:
        """Load a model serialised by :meth:`to_bytes`."""
        try:
            params = msgpack.unpackb(data, raw=False)
        except Exception as exc:  # msgpack raises several types on bad input
            raise PerceptionError(f"not a perception model ({exc})") from None
        return cls.from_params(params)

    def save(self, path: str | Path) -> None:
        """Write the model atomically."""

        save_bytes_atomic(path, self.to_bytes())

    @classmethod
    def load(cls, path: str | Path) -> Perception:
        """Read a model file."""
        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            raise PerceptionError(f"{path}: cannot read perception model ({exc})") from None
        return cls.from_bytes(data)


def fit_perception(
    scans: FloatArray,
    rng: np.random.Generator,
    *,
    layers: int = 2,
    n_states: int = N_STATES,
    l1_shape: tuple[int, int] = (8, 8),
    l2_shape: tuple[int, int] = (20, 11),
    groups: tuple[tuple[int, ...], ...] = SONAR_GROUPS["front-right"],
    epochs: int = 30,
    l1_output: str = "codebook",
    nearest: int = 1,
    max_m: float = MAX_RANGE_M,
) -> Perception:
    """Fit a perception model on scans ``(n, 16)`` in metres.

    Args:
        scans: sonar ranges gathered in the training map.
        rng: generator (initial units).
        layers: 2 (the paper's two layers) or 1 (one map over the scaled ranges).
        n_states: states; must equal ``l2_shape[0] * l2_shape[1]``.
        l1_shape: grid of each layer-1 map.
        l2_shape: grid of the state map.
        groups: the sonars of each layer-1 map (:data:`SONAR_GROUPS`); a one-layer
            model takes their union.
        epochs: batch SOM epochs per map.
        l1_output: what layer 1 passes on: ``"codebook"`` (the winning unit's weights,
            a quantised, denoised scan) or ``"grid"`` (its two grid coordinates).
        nearest: each sonar's input is the nearest reading of this many sonars centred
            on it (:data:`NEAREST_OF`; 1, its own reading, leaves it out of the file, so
            that a model fitted without it keeps its content hash).
        max_m: the farthest range the states tell apart (recorded in the model).
    """
    if l2_shape[0] * l2_shape[1] != n_states:
        raise PerceptionError(f"state grid {l2_shape} does not hold {n_states} states")
    if nearest not in NEAREST_OF:
        raise PerceptionError(f"nearest: expected one of {NEAREST_OF}, got {nearest!r}")
    max_m = check_reach(max_m)
    scaled = scale_ranges(scans, nearest, max_m)
    window: dict[str, Any] = {} if nearest == 1 else {"nearest_of": nearest}
    if layers == 1:
        sonars = tuple(dict.fromkeys(i for g in groups for i in g))
        w2 = fit_som(scaled[:, list(sonars)], *l2_shape, rng, epochs=epochs)
        return Perception(
            {
                "layers": 1,
                "sonars": list(sonars),
                "states": _enc(w2),
                "min_m": MIN_RANGE_M,
                "max_m": max_m,
            }
            | window
        )
    maps: list[dict[str, Any]] = []
    outs = []
    for sonars in groups:
        w1 = fit_som(scaled[:, list(sonars)], *l1_shape, rng, epochs=epochs)
        layer = _Layer1(tuple(sonars), w1, l1_shape[0], l1_shape[1], 1.0, l1_output)
        outs.append(layer.outputs(scaled))
        maps.append(
            {
                "sonars": list(sonars),
                "weights": _enc(w1),
                "rows": l1_shape[0],
                "cols": l1_shape[1],
                "gain": 1.0,
                "output": l1_output,
            }
        )
    feats = np.concatenate(outs, axis=1)
    w2 = fit_som(feats, *l2_shape, rng, epochs=epochs)
    return Perception(
        {
            "layers": 2,
            "groups": maps,
            "states": _enc(w2),
            "min_m": MIN_RANGE_M,
            "max_m": max_m,
        }
        | window
    )


@functools.cache
def default_perception(task: str = Task.WALL_FOLLOWING) -> Perception:
    """The fitted model shipped with the package for ``task``
    (``controller/perception/models/``)."""
    return _shipped(TASK_MODELS, task)


@functools.cache
def paper_perception(task: str = Task.WALL_FOLLOWING) -> Perception:
    """The shipped model ``--paper`` learns over for ``task``."""
    return _shipped(PAPER_MODELS, task)


def _shipped(models: dict[str, str], task: str) -> Perception:
    name = models.get(task)
    if name is None:
        raise PerceptionError(f"no perception model for task {task!r}")
    ref = resources.files("controller.perception").joinpath("models", name)
    try:
        data = ref.read_bytes()
    except (FileNotFoundError, OSError):
        raise PerceptionError(
            f"the shipped perception model controller/perception/models/{name} is missing; "
            "fit one with `nomad-learn perception fit --out FILE`"
        ) from None
    return Perception.from_bytes(data)
