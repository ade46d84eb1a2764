"""One learning run of a bench: what it is (:class:`RunSpec`), its fingerprint, and the run.

``bench learning`` and ``bench sweep`` are lists of runs; every run goes through
:func:`controller.runtime.training.run_learning` (the code path of ``nomad-learn train``)
and every converged policy through :func:`controller.runtime.evaluation.evaluate_policy`
in the task's test map for 10 minutes, alone and with the collision guard. Each converged
policy is also driven again from where its convergence window began, with fresh sonar
noise (:func:`controller.runtime.evaluation.redrive_policy`). :func:`run_one` is the
same function in the local pool and in a Ray task, so a seed gives the same figures on
either.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import controller
import drivers
import sim
from controller.learning.api import LearnerSettings
from controller.perception.model import Perception
from controller.runtime.evaluation import BAR_MINUTES, evaluate_policy, redrive_policy
from controller.runtime.guard import GuardSettings
from controller.runtime.training import run_learning
from controller.runtime.wall_search import WallSearchSettings
from controller.tasks import default_map, default_test_map
from drivers.errors import NomadLearnError
from sim.maps import MapSpec, load_map

#: Bumped when a stored run's record changes shape or meaning (2: the drives carry the
#: lost-wall search's counts and run with it unless ``wall_search`` is off).
RECORD_FORMAT = 2

#: The fields of a run that tables and the JSON's ``runs`` carry.
RUN_FIELDS = (
    "seed",
    "converged",
    "learning_time_s",
    "ticks",
    "generations",
    "wall_s",
    "failures",
    "test",
    "test_guarded",
    "window_start",
    "redrive",
    "rooms",
    "local_problems",
    "gene_masks",
    "candidate_genes",
    "kept_genes",
    "repins",
    "explore_ticks",
    "greedy_explore_ticks",
)


@dataclass(frozen=True)
class RunSpec:
    """One run of a bench: everything its figures depend on.

    Attributes:
        task: task name.
        method: method name.
        seed: seed of the run.
        max_minutes: robot-time cap.
        redrives: re-drives of a converged policy (0: none).
        settings: the learner settings (the cap is set from ``max_minutes``).
        train_map: the training map as the bench read it (None: the task's).
        perception_params: the perception model's parameters (None: the shipped one).
        map_digest: sha256 of the training map's content.
        perception_hash: the perception model's content hash.
        rooms: the names of more maps each converged policy is driven in
            (``--test-maps``), as the record's ``rooms`` keys them.
        room_digests: sha256 of each room's content.
        room_maps: those rooms as the bench read them.
        code: :func:`code_digest` of the bench that made the spec ("": not checked).
        cell: the settings of a sweep's cell this run belongs to, as the grid named them
            (empty outside a sweep).
        wall_search: the converged policy's drives run the lost-wall search
            (:mod:`controller.runtime.wall_search`), as ``evaluate`` and ``run`` do.

    The maps and the model travel in the spec, as content: a worker on another machine
    reads no file of the bench's, and runs what the fingerprint names.
    """

    task: str
    method: str
    seed: int
    max_minutes: float
    redrives: int
    settings: LearnerSettings
    train_map: MapSpec | None = field(compare=False)
    perception_params: dict[str, Any] | None = field(compare=False)
    map_digest: str
    perception_hash: str
    rooms: tuple[str, ...] = ()
    room_digests: tuple[str, ...] = ()
    room_maps: tuple[MapSpec, ...] = field(default=(), compare=False)
    cell: tuple[tuple[str, Any], ...] = ()
    wall_search: bool = True
    code: str = ""

    @property
    def fingerprint(self) -> str:
        """A digest of every input of the run: the same run has the same one anywhere.

        The map and the perception model count by content, not by file name; the
        cell's names do not count (the settings hold their values). The code counts by
        the content of its modules (:func:`code_digest`): after any change to them a run
        is run again rather than read back.
        """
        key = {
            "format": RECORD_FORMAT,
            "task": str(self.task),
            "method": str(self.method),
            "seed": self.seed,
            "max_minutes": self.max_minutes,
            "redrives": self.redrives,
            "settings": asdict(self.settings),
            "map": self.map_digest,
            "perception": self.perception_hash,
            "code": code_digest(),
            "wall_search": self.wall_search,
        }
        if self.rooms:
            # Only when asked: a run without rooms keeps the fingerprint it had before.
            key["rooms"] = list(self.room_digests)
        text = json.dumps(key, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:32]

    @property
    def label(self) -> str:
        """``rlga seed 3``, after the cell's settings in a sweep."""
        cell = " ".join(f"{name}={value}" for name, value in self.cell)
        return f"{cell + ' ' if cell else ''}{self.method} seed {self.seed}"


@functools.cache
def code_digest() -> str:
    """sha256 of every module of the packages a run executes (their paths and bytes)."""
    digest = hashlib.sha256()
    for package in (controller, drivers, sim):
        root = Path(next(iter(package.__path__)))
        for path in sorted(root.rglob("*.py")):
            digest.update(str(path.relative_to(root.parent)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:32]


def map_digest(spec: MapSpec) -> str:
    """sha256 of a map's content (its walls, starts and door; not where it was read from)."""
    content = dict(spec.to_dict(), name="")
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


class WorkerCodeError(NomadLearnError):
    """A worker whose nomad-learn code is not the code of the bench that sent the run."""


#: Models rebuilt from specs, by content hash: a worker builds each once.
_PERCEPTIONS: dict[str, Perception] = {}


def _perception(spec: RunSpec) -> Perception | None:
    if spec.perception_params is None:
        return None
    model = _PERCEPTIONS.get(spec.perception_hash)
    if model is None:
        model = _PERCEPTIONS[spec.perception_hash] = Perception.from_params(spec.perception_params)
    return model


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Learn, score the converged policy and re-drive it: the run's record.

    Raises:
        WorkerCodeError: this process runs other code than the bench that made ``spec``
            (a machine of a Ray cluster with another version installed): its figures
            would not be the run the fingerprint names.
    """
    if spec.code and spec.code != code_digest():
        raise WorkerCodeError(
            f"this worker's nomad-learn code ({code_digest()[:12]}) is not the bench's "
            f"({spec.code[:12]}): install the same version on every machine"
        )
    # The drives' bumper and back-off notices are a robot's news; across hundreds of
    # bench drives they would bury the progress lines (the figures count them all).
    logging.getLogger("controller.runtime").setLevel(logging.ERROR)

    perception = _perception(spec)
    settings = spec.settings
    train_map = spec.train_map if spec.train_map is not None else load_map(default_map(spec.task))
    res = run_learning(
        spec.task,
        spec.method,
        spec.seed,
        map_name=train_map,
        max_minutes=spec.max_minutes,
        keep_policy=True,
        perception=perception,
        settings=settings,
    )
    pf = res.policy_file
    res.policy_file = None
    out = asdict(res)
    out["failed"] = False
    out["test"] = None
    out["test_guarded"] = None
    out["redrive"] = None
    out["rooms"] = {}
    if res.converged and pf is not None:
        search = WallSearchSettings() if spec.wall_search else None

        def drive(room_map: MapSpec, guard: GuardSettings | None) -> dict[str, Any]:
            """10 minutes of the policy in ``room_map``, with the lost-wall search a robot
            runs (unless the spec says not), alone (``guard`` None) or guarded."""
            return asdict(
                evaluate_policy(
                    pf, room_map, minutes=BAR_MINUTES, seed=spec.seed, guard=guard, search=search
                )
            )

        for room, room_map in zip(spec.rooms, spec.room_maps, strict=True):
            out["rooms"][room] = {
                "alone": drive(room_map, None),
                "guarded": drive(room_map, GuardSettings()),
            }
        test_map = load_map(default_test_map(spec.task))
        out["test"] = drive(test_map, None)
        # The same drive with the collision guard a deployed robot runs: the policy
        # alone stays the figure the paper's method is judged by.
        out["test_guarded"] = drive(test_map, GuardSettings())
        if spec.redrives > 0 and res.window_start is not None:
            rd = redrive_policy(
                pf,
                train_map,
                res.window_start,
                windows=spec.redrives,
                ticks=LearnerSettings().cycle.converge_ticks,
                seed=spec.seed,
                segment_ticks=settings.cycle.window_segment_ticks,
            )
            out["redrive"] = asdict(rd)
    # As a stored record reads back: lists, not tuples.
    return dict(json.loads(json.dumps(out)))


def failed_record(spec: RunSpec, error: str) -> dict[str, Any]:
    """The record of a run that failed on every attempt: a row of its own in the table."""
    out: dict[str, Any] = dict.fromkeys(RUN_FIELDS)
    out.update(
        task=str(spec.task),
        method=str(spec.method),
        seed=spec.seed,
        converged=False,
        failed=True,
        error=error,
        failures=[],
        rooms={},
    )
    return out


def run_row(record: dict[str, Any]) -> dict[str, Any]:
    """A run as the JSON's ``runs`` lists it."""
    row = {k: record.get(k) for k in RUN_FIELDS}
    row["failed"] = bool(record.get("failed"))
    if row["failed"]:
        row["error"] = record.get("error")
    return row
