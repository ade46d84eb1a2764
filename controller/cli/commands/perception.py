"""``nomad-learn perception check|fit``: can the states hold the task's controller?"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from typing import Any

from controller.cli import arguments
from controller.cli.commands import SUMMARIES
from controller.names import TASKS, Task
from controller.perception.check import FOLLOWER_MAP, FollowerPolicy, door_gate, fit_command, gate
from controller.perception.model import (
    MAX_RANGE_M,
    NEAREST_OF,
    SONAR_GROUPS,
    Perception,
    PerceptionError,
    check_reach,
    default_perception,
)
from controller.policy.file import PolicyFile, load_policy
from controller.policy.greedy import GreedyPolicy
from controller.runtime.evaluation import BAR_CLEAN, BAR_MINUTES, room_drives
from controller.runtime.wall_search import WallSearchSettings
from controller.tasks import ACTIONS_DEG_S
from sim.maps import MapError, MapSpec, load_map

#: The rooms a wall follower's competence bar is judged in.
BAR_ROOMS = "test,corridor,room"


def _probability(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} is not a probability in [0, 1]")
    return value


def _map_side(text: str) -> int:
    value = int(text)
    if not 2 <= value <= 32:
        raise argparse.ArgumentTypeError(f"{text} units a side: expected 2 to 32")
    return value


def _reach(text: str) -> float:
    try:
        return check_reach(float(text))
    except PerceptionError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _state_grid(text: str) -> tuple[int, int]:
    rows, sep, cols = text.partition("x")
    if not sep or not rows.isdigit() or not cols.isdigit() or int(rows) < 2 or int(cols) < 2:
        raise argparse.ArgumentTypeError(f"{text!r}: expected ROWSxCOLS such as 20x11")
    return int(rows), int(cols)


def register(subparsers: Any) -> None:
    """Add ``perception`` and its subcommands."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "perception", help=SUMMARIES["perception"]
    )
    sub = parser.add_subparsers(dest="perception", required=True, metavar="ACTION")
    check = sub.add_parser(
        "check",
        help="project a hand-written controller onto the states and run that table",
    )
    check.add_argument(
        "--task",
        choices=TASKS,
        default=Task.WALL_FOLLOWING,
        help="wall following: a sonar wall follower in training and test; door traversal: "
        "the door steering by odometry, in door episodes from the door map's starts",
    )
    check.add_argument(
        "--model",
        default=None,
        metavar="FILE",
        help="perception model file (default: the task's shipped model)",
    )
    check.add_argument(
        "--policy",
        default=None,
        metavar="FILE",
        help="also drive this policy file's greedy table (over its own perception) the same way",
    )
    check.add_argument(
        "--ticks", type=arguments.positive_int, default=6000, metavar="N", help="ticks per run"
    )
    check.add_argument("--seed", type=arguments.seed, default=0, metavar="N", help="seed")
    check.add_argument(
        "--drives",
        type=arguments.non_negative_int,
        default=0,
        metavar="N",
        help=f"wall following: also drive the follower, its projected table (and --policy) "
        f"N times for {BAR_MINUTES:.0f} minutes in each of --rooms, as a bench drives a "
        f"converged policy (alone, with the lost-wall search, carrying on after a failure), "
        f"and count the drives with no contact and at least {100 * BAR_CLEAN:.0f} %% clean "
        f"ticks (0: none)",
    )
    check.add_argument(
        "--rooms",
        default=BAR_ROOMS,
        metavar="LIST",
        help="comma list of maps (built-in names or files) for --drives",
    )
    check.add_argument(
        "--map",
        default=None,
        metavar="M",
        help="wall following: gather the follower's scans for the projection in this map "
        "(built-in name or file; default training), such as the one a --model was fitted in",
    )
    check.add_argument("--json", action="store_true", help="print one JSON object")
    check.set_defaults(func=check_handler)
    fit = sub.add_parser(
        "fit", help="gather scans in the follower's room (or --map) and fit the maps"
    )
    fit.add_argument("--out", required=True, metavar="FILE", help="model file to write")
    fit.add_argument("--seed", type=arguments.seed, default=0, metavar="N", help="seed")
    fit.add_argument("--ticks", type=int, default=30000, metavar="N", help="scans to gather")
    fit.add_argument("--layers", type=int, choices=(1, 2), default=2, help="Kohonen layers")
    fit.add_argument(
        "--disturb",
        type=_probability,
        default=0.25,
        metavar="P",
        help="chance a tick that the gathering driver holds a random turn for a while",
    )
    fit.add_argument(
        "--l1-units",
        type=_map_side,
        default=8,
        metavar="N",
        help="each layer-1 map is N x N units",
    )
    fit.add_argument(
        "--task",
        choices=TASKS,
        default=Task.WALL_FOLLOWING,
        help="whose scans: the follower's in training, or the door scenario's",
    )
    fit.add_argument(
        "--map",
        default=None,
        metavar="M",
        help="wall following: gather the scans in this map (built-in name or file) "
        "instead of training",
    )
    fit.add_argument(
        "--groups",
        choices=tuple(SONAR_GROUPS),
        default="front-right",
        help="layer 1's sonar groups: the front and the right (the paper's), or the left as well",
    )
    fit.add_argument(
        "--state-grid",
        type=_state_grid,
        default=(20, 11),
        metavar="RxC",
        help="the state map's grid: R x C states (default 20x11, the paper's 220)",
    )
    fit.add_argument(
        "--nearest-of",
        type=int,
        choices=NEAREST_OF,
        default=1,
        metavar="N",
        help="each sonar's input is the nearest reading of the N sonars centred on it "
        "(1: its own, the paper's; 3: with its two neighbours, so that an echo a steep wall "
        "reflects away is filled by a neighbour's)",
    )
    fit.add_argument(
        "--max-range",
        type=_reach,
        default=MAX_RANGE_M,
        metavar="M",
        help="the farthest range the states tell apart, metres: every reading beyond reads "
        "as M (3.0; wall following's shipped model: 1.2)",
    )
    fit.add_argument(
        "--close-ahead",
        action="store_true",
        help="record in the model that every state is split by the follower's test for "
        "something close ahead, as train --close-ahead does (wall following's shipped model)",
    )
    fit.add_argument(
        "--min2",
        action="store_true",
        help="record in the model that its states are read from each sonar's lesser of its "
        "last two readings, as train --min2 does (wall following's shipped model)",
    )
    fit.add_argument("--json", action="store_true", help="print one JSON object")
    fit.set_defaults(func=fit_handler)


def _rooms(text: str) -> list[MapSpec]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise MapError("--rooms names no map")
    return [load_map(n) for n in names]


def _print_drives(name: str, drives: dict[str, dict[str, Any]]) -> None:
    for room, v in drives.items():
        print(
            f"  {name:9s} {room:9s} {v['meeting_bar']:3d} of {v['drives']} drives meet the bar, "
            f"clean {100 * v['fraction_ok_mean']:.1f} % (min {100 * v['fraction_ok_min']:.1f} %), "
            f"{v['collisions_total']} contacts in {v['runs_with_collision']} drives"
        )


def check_handler(args: argparse.Namespace) -> int:
    """Run the perception gate of ``--task`` (and drive ``--policy``'s table beside it)."""
    task = str(args.task)
    pf = None
    policy = None
    if (args.drives or args.map is not None) and task == Task.DOOR_TRAVERSAL:
        flag = "--drives" if args.drives else "--map"
        print(
            f"nomad-learn: {flag} is for wall following (door episodes are the gate's own)",
            file=sys.stderr,
        )
        return 2
    try:
        rooms = _rooms(args.rooms) if args.drives else []
        scans_map = load_map(args.map or FOLLOWER_MAP)
    except MapError as exc:
        print(f"nomad-learn: {exc}", file=sys.stderr)
        return 2
    if args.policy is not None:
        pf = load_policy(args.policy, expect_task=task)
        # The policy's figures come from the greedy policy a robot runs, over its own model.
        policy = GreedyPolicy(pf).decide
    perception = Perception.load(args.model) if args.model else default_perception(task)
    t0 = time.perf_counter()
    if task == Task.DOOR_TRAVERSAL:
        result, table = door_gate(perception, int(args.ticks), int(args.seed), policy)
    else:
        result, table = gate(perception, int(args.ticks), int(args.seed), policy, scans_map)
    if rooms:
        # The table as a policy file, driven by the code that drives a learnt one.
        projected = PolicyFile.of_table(
            perception, task, ACTIONS_DEG_S, table, {"method": "projected"}
        )
        tables = [("projected", projected)] + ([("policy", pf)] if pf is not None else [])
        # Each contact of a drive is the loop's warning; here only the counts are wanted.
        runtime_log = logging.getLogger("controller.runtime")
        level = runtime_log.level
        runtime_log.setLevel(logging.ERROR)
        try:
            search = WallSearchSettings()
            result["drives"] = {
                # The follower itself, then the tables: what the controller does, what the
                # states keep of it, what learning made of them.
                "follower": room_drives(
                    projected, rooms, int(args.drives), search=search, controller=FollowerPolicy()
                )
            } | {name: room_drives(p, rooms, int(args.drives), search=search) for name, p in tables}
        finally:
            runtime_log.setLevel(level)
    result["wall_s"] = time.perf_counter() - t0
    if pf is not None:
        result["policy_id"] = pf.policy_id
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"perception {result['perception_hash']} ({result['layers']} layer(s)"
        + (f", nearest of {result['nearest_of']}" if result["nearest_of"] > 1 else "")
        + "): "
        f"{result['n_states']} states, {result['states_used']} used, "
        f"action purity {100 * result['purity']:.1f} %"
    )
    if task == Task.DOOR_TRAVERSAL:
        names = {"steering": "door steering", "table": "projected", "policy": "policy"}
        for name, v in result["runs"].items():
            print(
                f"  {names[name]:13s} {v['crossings']:5d} crossings, {v['failures']:4d} failures "
                f"({v['failures_per_100_episodes']:.2f} per 100 episodes), longest run "
                f"{v['longest_run']:6d} ticks, {v['collisions']} collisions"
            )
        return 0
    print(f"  projected from the follower's scans in {result['scans_map']}")
    runs = [("projected", result["maps"])]
    if policy is not None:
        runs.append(("policy", result["policy"]["maps"]))
    for name, maps in runs:
        for m, v in maps.items():
            print(
                f"  {name:9s} {m:9s} longest run {v['longest_run']:5d} ticks, "
                f"{v['failures_per_1000_ticks']:.2f} failures / 1000 ticks, "
                f"{100 * v['negative_fraction']:.1f} % negative, {v['collisions']} collisions"
            )
    for name, drives in result.get("drives", {}).items():
        _print_drives(name, drives)
    return 0


def fit_handler(args: argparse.Namespace) -> int:
    """Fit a perception model."""
    # Before the fit: minutes of scans must not end in a file that cannot be written.
    arguments.check_output_file(args.out, "--out")
    return fit_command(args)
