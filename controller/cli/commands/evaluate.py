"""``nomad-learn evaluate``: run a policy file greedily in a map and score it."""

from __future__ import annotations

import argparse
import contextlib
import json
from dataclasses import asdict
from typing import Any

from controller.cli import arguments
from controller.cli.commands import SUMMARIES
from controller.cli.observe_flags import add_observe_flags, check_observe_args, observe_session
from controller.names import Task
from controller.policy.file import load_policy
from controller.runtime.evaluation import evaluate_policy
from controller.runtime.guard import GuardSettings
from controller.runtime.wall_search import WallSearchSettings
from controller.tasks import default_test_map
from sim.maps import load_map
from sim.plot import plot_run


def register(subparsers: Any) -> None:
    """Add ``evaluate`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser("evaluate", help=SUMMARIES["evaluate"])
    parser.add_argument("--policy", required=True, metavar="FILE", help="policy file")
    parser.add_argument("--map", default=None, metavar="M", help="map (default: test map)")
    parser.add_argument(
        "--minutes", type=arguments.robot_minutes, default=10.0, metavar="M", help="robot time"
    )
    parser.add_argument("--seed", type=arguments.seed, default=0, metavar="N", help="seed")
    parser.add_argument("--plot", default=None, metavar="PNG", help="draw the trajectory")
    parser.add_argument(
        "--guard",
        action="store_true",
        help="pass every turn through the sonar collision guard, as a robot running a "
        "policy does (default: the policy alone)",
    )
    parser.add_argument(
        "--no-search",
        action="store_true",
        help="let a wall-following policy that lost its wall drive on as it chose (default: "
        "the search a robot runs drives it to a wall again, as `run` does)",
    )
    parser.add_argument(
        "--no-noise",
        action="store_true",
        help="drive the twin without sonar noise and drop-outs, to tell what the noise does "
        "to a policy (the seed then gives only the start)",
    )
    add_observe_flags(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Evaluate and print the figures."""
    if args.plot:
        # Before the drive: a long drive must not end in a figure that cannot be drawn.
        arguments.check_plot_file(args.plot, "--plot")
    check_observe_args(args)
    pf = load_policy(args.policy)
    search = None if args.no_search else WallSearchSettings()
    spec = load_map(args.map or default_test_map(pf.task))
    poses: list[tuple[float, float, float]] = []
    hits: list[Any] = []
    session = observe_session(args, spec, pf.task, robot_time=True, ground_truth=True)
    with session or contextlib.nullcontext():
        res = evaluate_policy(
            pf,
            spec,
            minutes=float(args.minutes),
            seed=int(args.seed),
            record=poses if args.plot else None,
            hits=hits if args.plot else None,
            guard=GuardSettings() if args.guard else None,
            search=search,
            watchers=() if session is None else (session.watch,),
            noise=not args.no_noise,
        )
    if args.plot:
        others: list[tuple[str, list[tuple[float, float, float]]]] = []
        if args.guard:
            # The picture puts the guarded drive over the policy alone, from the same
            # start and noise, so what the guard changed can be seen.
            alone: list[tuple[float, float, float]] = []
            evaluate_policy(
                pf,
                spec,
                minutes=float(args.minutes),
                seed=int(args.seed),
                record=alone,
                search=search,
                noise=not args.no_noise,
            )
            others.append(("policy alone", alone))
        plot_run(
            spec,
            poses,
            hits[::3],
            args.plot,
            contacts=res.contacts,
            label="with the guard" if args.guard else "trajectory",
            others=others,
            title=f"{pf.task} policy {pf.policy_id} in {spec.name}: "
            f"{100 * res.fraction_ok:.1f} % clean, {res.collisions} collisions",
        )
    if args.json:
        print(json.dumps(asdict(res)))
    else:
        print(
            f"{spec.name}: {res.ticks} ticks, {100 * res.fraction_ok:.1f} % clean, "
            f"{res.failures} failures, {res.collisions} collisions"
            + (f" ({res.frame_contacts} at the door's frame)" if spec.door is not None else "")
            + f", longest run {res.longest_run}, longest negative stretch {res.longest_negative}"
            + (
                f", {res.far_ticks} of {res.negative_reinforcements} negative ticks too far "
                "from the wall"
                if pf.task == Task.WALL_FOLLOWING
                else ""
            )
            + (
                f"; the guard bent {res.guard_turns} turns and turned in place on "
                f"{res.guard_stops} ticks"
                if res.guarded
                else ""
            )
            + (
                f"; lost its wall {res.searches} times, searched {res.search_ticks} ticks"
                if res.searches
                else ""
            )
        )
        if res.contacts:
            shown = ", ".join(f"({x:.2f}, {y:.2f})" for x, y in res.contacts[:10])
            more = f" and {len(res.contacts) - 10} more" if len(res.contacts) > 10 else ""
            print(f"contacts at (x, y) m: {shown}{more}")
            # Where contacts begin: a contact from a state the learner never labelled learnt
            # asks for a training room that shows that place, not a longer run.
            print(
                f"{sum(res.contact_learnt)} of {len(res.contact_learnt)} contacts came from a "
                f"state labelled learnt; {100 * res.learnt_ticks / res.ticks:.0f} % of the "
                "ticks read one"
            )
    return 0
