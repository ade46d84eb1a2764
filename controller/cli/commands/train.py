"""``nomad-learn train``: learn a behaviour on the twin and write its policy file."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from controller.cli import arguments
from controller.cli.learner_flags import add_learner_flags, learner_settings_from_flags
from controller.learning.api import parse_actions
from controller.learning.base import LearnerBase
from controller.names import METHODS, TASKS, Method, Task
from controller.perception.model import Perception
from controller.policy.file import CHECKPOINT, PolicyFileError, load_policy
from controller.runtime.training import run_learning


def register(subparsers: Any) -> None:
    """Add ``train`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "train", help="learn wall following or door traversal on the twin"
    )
    parser.add_argument("--task", choices=TASKS, default=Task.WALL_FOLLOWING, help="behaviour")
    parser.add_argument("--method", choices=METHODS, default=Method.RLGA, help="learner")
    parser.add_argument(
        "--map", default=None, metavar="M", help="training map (default: the task's own)"
    )
    parser.add_argument(
        "--seed", type=arguments.seed, default=0, metavar="N", help="seed of the run"
    )
    parser.add_argument(
        "--out", default=None, metavar="DIR", help="run directory (policy.msgpack, checkpoint)"
    )
    parser.add_argument(
        "--max-minutes",
        type=arguments.robot_minutes,
        default=300.0,
        metavar="M",
        help="robot-time cap; a capped run is reported as not converged",
    )
    parser.add_argument(
        "--resume", default=None, metavar="DIR", help="continue a killed run from DIR"
    )
    parser.add_argument(
        "--perception",
        default=None,
        metavar="FILE",
        help="perception model (default: the shipped one; a resumed run keeps its own)",
    )
    add_learner_flags(parser, resumable=True)
    parser.add_argument("--json", action="store_true", help="print one JSON summary")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.set_defaults(func=handler)


def _progress_line(learner: LearnerBase) -> None:
    st = learner.status
    m, s = divmod(int(st.robot_time_s), 60)
    print(
        f"[{learner.method} seed {learner.seed}] robot {m:3d} min {s:02d} s  "
        f"stage {st.stage:8s} population {st.population:2d}  clean run {st.clean_run:5d}  "
        f"generation {st.generation}",
        file=sys.stderr,
        flush=True,
    )


def handler(args: argparse.Namespace) -> int:
    """Train and print the summary."""
    resume = None
    out_dir = args.out
    if args.resume:
        ckpt = Path(args.resume) / CHECKPOINT
        resume = load_policy(ckpt, expect_task=args.task)
        prov = resume.provenance
        if prov.get("method") != args.method:
            raise PolicyFileError(
                f"{ckpt}: checkpoint of method {prov.get('method')!r}, not {args.method!r}"
            )
        out_dir = out_dir or args.resume
    if out_dir is None:
        out_dir = f"runs/{args.task}-{args.method}-{args.seed}"
    seed = int(resume.provenance.get("seed", args.seed)) if resume else int(args.seed)
    perception = None
    if resume is not None:
        # A checkpoint carries the model its state numbers belong to.
        perception = Perception.from_params(resume.perception)
        if args.perception and Perception.load(args.perception).content_hash != (
            perception.content_hash
        ):
            raise PolicyFileError(
                f"{args.perception} is not the perception model the checkpoint was learnt with "
                f"({resume.perception_hash})"
            )
    elif args.perception:
        perception = Perception.load(args.perception)
    actions = parse_actions(args.actions) if args.actions else None
    if resume is not None:
        # A checkpoint's action indices belong to its own turn rates.
        kept = tuple(float(a) for a in resume.actions_deg_s)
        if actions is not None and actions != kept:
            raise PolicyFileError(
                f"--actions {args.actions} differ from the checkpoint's turn rates {list(kept)}"
            )
        actions = kept
    settings = learner_settings_from_flags(args, actions)
    result = run_learning(
        args.task,
        args.method,
        seed,
        map_name=args.map,
        max_minutes=float(args.max_minutes),
        settings=settings,
        out_dir=out_dir,
        resume=resume,
        perception=perception,
        progress=None if args.quiet else _progress_line,
    )
    summary = asdict(result)
    summary.pop("failures")
    summary.pop("policy_file")
    if args.json:
        print(json.dumps(summary))
    else:
        state = "converged" if result.converged else "did not converge"
        lt = result.learning_time_s
        extra = f" after {lt / 60:.1f} robot-minutes" if lt is not None else ""
        print(f"{args.task} {args.method} seed {seed}: {state}{extra}; policy {result.policy}")
    return 0
