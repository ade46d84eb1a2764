"""``nomad-learn train``: learn a behaviour on the twin and write its policy file."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from controller.cli import arguments
from controller.cli.commands import SUMMARIES
from controller.cli.learner_flags import (
    actions_from_flags,
    add_learner_flags,
    add_perception_flags,
    learner_settings_from_flags,
    perception_from_flags,
)
from controller.cli.observe_flags import add_observe_flags, check_observe_args, observe_session
from controller.learning.api import LearnerSettings, settings_from_dict, settings_to_dict
from controller.learning.base import LearnerBase
from controller.names import METHODS, TASKS, Method, Task
from controller.perception.model import Perception
from controller.policy.file import (
    CHECKPOINT,
    POLICY,
    PolicyFile,
    PolicyFileError,
    load_checkpoint,
)
from controller.runtime.training import run_learning
from controller.tasks import default_map
from drivers.errors import NomadLearnError
from sim.maps import MapSpec, load_map, parse_map

log = logging.getLogger(__name__)

# What a run leaves in its folder, and what save_bytes_atomic's temp files of them are
# called (.<name>.<random>.tmp) when a kill comes between the write and the rename.
RUN_FILES = (CHECKPOINT, POLICY)
TEMP_GLOBS = tuple(f".{name}.*.tmp" for name in RUN_FILES)


#: The robot-time cap of a new run, in minutes (the method's).
DEFAULT_MAX_MINUTES = 300.0


class RunFolderError(NomadLearnError):
    """A run folder that already holds another run."""


def register(subparsers: Any) -> None:
    """Add ``train`` to the CLI."""
    parser: argparse.ArgumentParser = subparsers.add_parser("train", help=SUMMARIES["train"])
    parser.add_argument(
        "--task",
        choices=TASKS,
        default=None,
        help=f"behaviour (default: {Task.WALL_FOLLOWING}, or a resumed run's)",
    )
    parser.add_argument(
        "--method",
        choices=METHODS,
        default=None,
        help=f"learner (default: {Method.RLGA}, or a resumed run's)",
    )
    parser.add_argument(
        "--map",
        default=None,
        metavar="M",
        help="training map (default: the task's own, or a resumed run's)",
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
        default=None,
        metavar="M",
        help=f"robot-time cap; a capped run is reported as not converged (default: "
        f"{DEFAULT_MAX_MINUTES:g}, or a resumed run's)",
    )
    parser.add_argument(
        "--resume", default=None, metavar="DIR", help="continue a killed run from DIR"
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="start a new run even if --out already holds one (its files are replaced)",
    )
    add_perception_flags(parser, resumable=True)
    add_learner_flags(parser, resumable=True)
    add_observe_flags(parser)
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


def _same_folder(a: str | Path, b: str | Path) -> bool:
    return Path(a).resolve() == Path(b).resolve()


def _check_run_folder(out_dir: Path, args: argparse.Namespace) -> list[str]:
    """The run files in ``out_dir`` that this run replaces (``--force``).

    Raises:
        RunFolderError: ``out_dir`` holds a run that neither ``--resume`` nor ``--force``
            names.
    """
    if args.resume is not None and _same_folder(args.resume, out_dir):
        return []
    held = [name for name in RUN_FILES if (out_dir / name).exists()]
    if held and not args.force:
        raise RunFolderError(
            f"{out_dir} already holds a run ({', '.join(held)}); give another --out, "
            f"--resume {out_dir} to continue it, or --force to replace it"
        )
    return held


def _clear_run_folder(out_dir: Path, replaced: list[str]) -> None:
    """Remove the replaced run's files and the temp files a kill left in ``out_dir``."""
    # A new run's checkpoint beside the old run's policy would pass for one run.
    for name in replaced:
        (out_dir / name).unlink(missing_ok=True)
        log.info("removed %s of the run --force replaces", out_dir / name)
    for pattern in TEMP_GLOBS:
        for tmp in sorted(out_dir.glob(pattern)):
            tmp.unlink(missing_ok=True)
            log.info("removed %s, left by a write that was interrupted", tmp)


def _from_checkpoint(
    given: Any, kept: Any, flag: str, ckpt: Path, *, same: bool | None = None
) -> Any:
    """A setting of a resumed run: the checkpoint's, and a flag may only repeat it.

    Raises:
        PolicyFileError: the flag names something else than the checkpoint holds.
    """
    if given is None or kept is None:
        return kept if given is None else given
    if not (given == kept if same is None else same):
        raise PolicyFileError(
            f"{ckpt}: the checkpoint's run has {flag} {kept}, not {given}: leave {flag} out "
            "to resume it as it was"
        )
    return kept


def _resolve(args: argparse.Namespace, resume: PolicyFile | None, ckpt: Path) -> None:
    """Fill ``args`` in: a resumed run's task, method, map and cap come from its checkpoint
    (``--max-minutes`` may set a new cap), a new run's from the defaults."""
    if resume is None:
        args.task = args.task or Task.WALL_FOLLOWING
        args.method = args.method or Method.RLGA
        args.max_minutes = args.max_minutes or DEFAULT_MAX_MINUTES
        return
    prov = resume.provenance
    args.task = _from_checkpoint(args.task, resume.task, "--task", ckpt)
    args.method = _from_checkpoint(args.method, prov.get("method"), "--method", ckpt)
    if args.map is not None:
        # A map file's name is its "name" field, which the checkpoint records.
        _from_checkpoint(
            args.map,
            prov.get("map"),
            "--map",
            ckpt,
            same=load_map(args.map).name == prov.get("map"),
        )
    elif isinstance(prov.get("map_spec"), dict):
        # The map itself, as it was learnt in: a file moved or edited since cannot change
        # the resumed run.
        args.map = parse_map(prov["map_spec"], f"{ckpt}: the checkpoint's map")
    else:
        args.map = prov.get("map")
    if args.max_minutes is None:
        # The cap is a budget, not part of what was learnt: a resumed run keeps its own
        # unless --max-minutes gives it a new one (to go on past it, say).
        kept_s = prov.get("max_robot_s")
        args.max_minutes = DEFAULT_MAX_MINUTES if kept_s is None else float(kept_s) / 60.0


def _settings(
    args: argparse.Namespace,
    actions: tuple[float, ...] | None,
    resume: PolicyFile | None,
    ckpt: Path,
) -> LearnerSettings:
    """A new run's settings from the flags; a resumed run's from its checkpoint, which the
    flags may only repeat (the cap, a budget, is set by ``--max-minutes`` alone)."""
    kept_raw = None if resume is None else resume.provenance.get("settings")
    if kept_raw is None:
        return learner_settings_from_flags(args, actions)
    if args.paper:
        raise PolicyFileError(
            f"{ckpt}: a resumed run keeps the settings it began with: leave --paper out"
        )
    kept = settings_from_dict(kept_raw, f"{ckpt}: the checkpoint's settings")
    asked = learner_settings_from_flags(args, actions, base=kept)
    if asked != kept:
        changed = ", ".join(_differences(settings_to_dict(kept), settings_to_dict(asked)))
        raise PolicyFileError(
            f"{ckpt}: the flags change the checkpoint's settings ({changed}): leave them out "
            "to resume the run as it was"
        )
    return kept


def _differences(kept: dict[str, Any], asked: dict[str, Any], prefix: str = "") -> list[str]:
    out: list[str] = []
    for name, value in kept.items():
        if isinstance(value, dict):
            out += _differences(value, asked[name], f"{prefix}{name}.")
        elif asked[name] != value:
            out.append(f"{prefix}{name} {value} -> {asked[name]}")
    return out


def handler(args: argparse.Namespace) -> int:
    """Train and print the summary."""
    resume = None
    ckpt = Path(args.resume or ".") / CHECKPOINT
    if args.resume:
        resume = load_checkpoint(ckpt)
    _resolve(args, resume, ckpt)
    out_dir = args.out
    if out_dir is None and args.resume is None:
        out_dir = f"runs/{args.task}-{args.method}-{args.seed}"
    # Before any work: a run must not end in a folder it cannot write or must not touch.
    out_path = arguments.check_output_dir(
        out_dir or args.resume, "--out" if out_dir else "--resume"
    )
    replaced = _check_run_folder(out_path, args)
    check_observe_args(args)
    seed = int(resume.provenance.get("seed", args.seed)) if resume else int(args.seed)
    perception = None
    if resume is not None:
        # A checkpoint carries the model its state numbers belong to.
        perception = Perception.from_params(resume.perception)
        asked = perception_from_flags(args)
        if asked is not None and asked.content_hash != perception.content_hash:
            flags = [
                f
                for f, on in (
                    ("--close-ahead", args.close_ahead),
                    ("--min2", args.min2),
                    ("--paper", args.paper and not args.perception),
                )
                if on
            ]
            raise PolicyFileError(
                f"{' '.join(flags) or args.perception} is not the "
                f"perception the checkpoint was learnt with ({resume.perception_hash})"
            )
    else:
        perception = perception_from_flags(args)
    actions = actions_from_flags(args)
    if resume is not None:
        # A checkpoint's action indices belong to its own turn rates.
        kept = tuple(float(a) for a in resume.actions_deg_s)
        if actions is not None and actions != kept:
            raise PolicyFileError(
                f"--actions {args.actions} differ from the checkpoint's turn rates {list(kept)}"
            )
        actions = kept
    settings = _settings(args, actions, resume, ckpt)
    _clear_run_folder(out_path, replaced)
    session = observe_session(
        args,
        args.map if isinstance(args.map, MapSpec) else load_map(args.map or default_map(args.task)),
        args.task,
        robot_time=True,
        ground_truth=True,
    )
    with session or contextlib.nullcontext():
        result = run_learning(
            args.task,
            args.method,
            seed,
            map_name=args.map,
            max_minutes=float(args.max_minutes),
            settings=settings,
            out_dir=out_path,
            resume=resume,
            perception=perception,
            progress=None if args.quiet else _progress_line,
            watchers=() if session is None else (session.watch,),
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
