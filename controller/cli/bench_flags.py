"""What ``bench learning`` and ``bench sweep`` share: their flags and the runs they ask."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from controller.cli import arguments
from controller.cli.arguments import check_output_dir, check_output_file, check_plot_file
from controller.cli.bench_runs import RunSpec, code_digest, map_digest
from controller.cli.learner_flags import (
    actions_from_flags,
    add_learner_flags,
    add_perception_flags,
    learner_settings_from_flags,
    perception_from_flags,
)
from controller.learning.api import LearnerSettings
from controller.names import METHODS, TASKS, Task
from controller.perception.model import Perception, default_perception
from controller.tasks import default_map
from drivers.errors import NomadLearnError
from sim.maps import MapSpec, load_map


class BenchError(NomadLearnError):
    """Bad benchmark arguments."""


def add_bench_flags(parser: argparse.ArgumentParser, *, default_methods: str) -> None:
    """The flags of a bench over seeds and methods, where its runs run and what it writes."""
    parser.add_argument("--task", choices=TASKS, default=Task.WALL_FOLLOWING, help="behaviour")
    parser.add_argument(
        "--seeds", type=arguments.positive_int, default=19, metavar="N", help="runs per method"
    )
    parser.add_argument(
        "--first-seed",
        type=arguments.seed,
        default=0,
        metavar="N",
        help="seeds are first..first+N-1",
    )
    parser.add_argument(
        "--methods",
        default=default_methods,
        metavar="LIST",
        help=f"comma list of {', '.join(METHODS)}",
    )
    parser.add_argument(
        "--workers",
        type=arguments.positive_int,
        default=1,
        metavar="W",
        help="processes; with --ray alone, the CPUs of the Ray it starts",
    )
    parser.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run every run as a Ray task: alone, on a Ray of this machine's own that the "
        "bench starts and stops (--workers CPUs); with ADDRESS (host:port), on the cluster "
        "`ray start --head` began there (needs nomad-learn[sweep])",
    )
    parser.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="keep each run's result in DIR as it finishes; the same command again runs "
        "only the runs DIR does not hold",
    )
    parser.add_argument(
        "--max-minutes",
        type=arguments.robot_minutes,
        default=300.0,
        metavar="M",
        help="robot-time cap per run",
    )
    add_perception_flags(parser)
    parser.add_argument(
        "--map",
        default=None,
        metavar="M",
        help="training map for every run, built-in name or file (default: the task's); "
        "policies are still scored in the task's test map",
    )
    parser.add_argument(
        "--test-maps",
        default=None,
        metavar="LIST",
        help="comma list of maps (built-in names or files) each converged policy is also "
        "driven in for 10 minutes, alone and with the guard: runs with no contact and at "
        "least 95 %% clean ticks, per room",
    )
    add_learner_flags(parser)
    parser.add_argument(
        "--no-search",
        action="store_true",
        help="drive the converged policies without the lost-wall search that evaluate and "
        "run drive them with (a lost policy then drives on as it chose)",
    )
    parser.add_argument(
        "--redrives",
        type=arguments.non_negative_int,
        default=10,
        metavar="N",
        help="drive each converged policy N more times from its window's start, each with "
        "fresh sonar noise, and count the windows it passes again (0: skip)",
    )
    parser.add_argument("--json", default=None, metavar="FILE", help="write the JSON result")
    parser.add_argument("--markdown", default=None, metavar="FILE", help="write the table")
    parser.add_argument("--plot", default=None, metavar="PNG", help="the bench's figure")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


@dataclass(frozen=True)
class BenchInputs:
    """A bench's inputs, read and checked before any run.

    Attributes:
        methods: the methods, in the order given.
        seeds: the seeds.
        train_map: the training map.
        perception: the perception model of every run.
        settings: the learner settings the flags ask.
        actions: the turn rates ``--actions`` asks (None: the default).
        rooms: the ``--test-maps`` rooms, as given.
        room_digests: their contents' digests.
        room_maps: those rooms as read.
    """

    methods: list[str]
    seeds: list[int]
    train_map: MapSpec
    perception: Perception
    settings: LearnerSettings
    actions: tuple[float, ...] | None
    rooms: list[str]
    room_digests: tuple[str, ...]
    room_maps: tuple[MapSpec, ...]


def bench_inputs(args: argparse.Namespace) -> BenchInputs:
    """Check the outputs, methods, map, perception model and learner flags.

    Raises:
        BenchError, OutputPathError, MapError, PerceptionError, SettingsError: one line.
    """
    # Before any run: hours of learning must not end in a result that cannot be written.
    if args.json:
        check_output_file(args.json, "--json")
    if args.markdown:
        check_output_file(args.markdown, "--markdown")
    if args.plot:
        check_plot_file(args.plot, "--plot")
    if args.out:
        check_output_dir(args.out, "--out")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods:
        raise BenchError(f"--methods is empty; expected some of {', '.join(METHODS)}")
    for m in methods:
        if m not in METHODS:
            raise BenchError(f"unknown method {m!r}; expected some of {', '.join(METHODS)}")
    # Loaded here first so that a bad file stops the bench before any worker starts.
    train_map = load_map(args.map or default_map(args.task))
    perception = perception_from_flags(args) or default_perception(args.task)
    actions = actions_from_flags(args)
    rooms = [r.strip() for r in (args.test_maps or "").split(",") if r.strip()]
    # Each read now: a bad name or file stops the bench before any run.
    room_maps = tuple(load_map(room) for room in rooms)
    return BenchInputs(
        methods=methods,
        seeds=list(range(args.first_seed, args.first_seed + args.seeds)),
        train_map=train_map,
        perception=perception,
        settings=learner_settings_from_flags(args, actions),
        actions=actions,
        rooms=rooms,
        room_digests=tuple(map_digest(room) for room in room_maps),
        room_maps=room_maps,
    )


def bench_specs(
    args: argparse.Namespace,
    inputs: BenchInputs,
    settings: LearnerSettings,
    cell: tuple[tuple[str, object], ...] = (),
) -> list[RunSpec]:
    """Every (method, seed) run of ``settings``, methods in the order given."""
    digest = map_digest(inputs.train_map)
    return [
        RunSpec(
            task=str(args.task),
            method=m,
            seed=s,
            max_minutes=float(args.max_minutes),
            redrives=int(args.redrives),
            settings=settings,
            train_map=inputs.train_map,
            perception_params=inputs.perception.params,
            map_digest=digest,
            perception_hash=inputs.perception.content_hash,
            rooms=tuple(inputs.rooms),
            room_digests=inputs.room_digests,
            room_maps=inputs.room_maps,
            cell=cell,
            wall_search=not args.no_search,
            code=code_digest(),
        )
        for m in inputs.methods
        for s in inputs.seeds
    ]
