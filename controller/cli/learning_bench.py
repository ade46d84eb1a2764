"""``nomad-learn bench learning``: learning time over seeds per method, as the paper's table.

Every run goes through :func:`controller.runtime.training.run_learning` (the code path of
``nomad-learn train``) and every converged policy through
:func:`controller.runtime.evaluation.evaluate_policy` in the task's test map for 10 minutes.
Runs that hit the robot-time cap count as not converged and stay in the table, as do runs
that failed twice. Each converged policy is also driven again from where its convergence
window began, with fresh sonar noise (:func:`controller.runtime.evaluation.redrive_policy`):
the share of those windows it passes says how much of a learning time is the policy and how
much the draw. A run is :mod:`controller.cli.bench_runs`; where it runs,
:mod:`controller.cli.bench_pool`.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

from controller.atomic_file import save_bytes_atomic
from controller.cli.bench_flags import BenchInputs, bench_inputs, bench_specs
from controller.cli.bench_progress import fmt_minutes
from controller.cli.bench_runner import BenchRuns, run_bench
from controller.cli.bench_runs import RunSpec, run_row
from controller.names import Method, Task
from controller.runtime.evaluation import BAR_CLEAN, room_stats
from drivers.base import TICK_S

PAPER = {
    Task.WALL_FOLLOWING: {Method.RLGA: (19, 25 * 60 + 9), Method.TTD: (6, 97 * 60 + 30)},
    Task.DOOR_TRAVERSAL: {Method.RLGA: (21, 86 * 60 + 42)},
}


def _drive_stats(prefix: str, drives: list[dict[str, Any]]) -> dict[str, Any]:
    """Clean ticks and collisions over the 10-minute drives of the converged policies."""
    framed = bool(drives) and all("frame_contacts" in t for t in drives)
    return {
        f"{prefix}_fraction_ok_mean": statistics.mean(t["fraction_ok"] for t in drives)
        if drives
        else None,
        f"{prefix}_fraction_ok_min": min(t["fraction_ok"] for t in drives) if drives else None,
        f"{prefix}_collisions_total": sum(t["collisions"] for t in drives) if drives else None,
        f"{prefix}_runs_with_collision": sum(1 for t in drives if t["collisions"] > 0),
        # A door's frame apart from the other walls (0 in maps without a door); unknown
        # for drives stored before frame contacts were counted.
        f"{prefix}_frame_contacts_total": sum(t["frame_contacts"] for t in drives)
        if framed
        else None,
        f"{prefix}_runs_touching_frame": sum(1 for t in drives if t["frame_contacts"])
        if framed
        else None,
    }


def rooms_stats(runs: list[dict[str, Any]], rooms: list[str]) -> dict[str, Any]:
    """Per ``--test-maps`` room, the drives of the converged policies, alone and guarded."""
    return {
        room: {
            how: room_stats([r["rooms"][room][how] for r in runs if room in (r.get("rooms") or {})])
            for how in ("alone", "guarded")
        }
        for room in rooms
    }


def run_stats(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures of a row of runs: a method's, or a sweep cell's (failed runs are
    counted, and left out of every other figure)."""
    runs = [r for r in records if not r.get("failed")]
    conv = [r for r in runs if r["converged"]]
    lts = [r["learning_time_s"] for r in conv]
    tests = [r["test"] for r in conv if r["test"] is not None]
    guarded = [r["test_guarded"] for r in conv if r.get("test_guarded") is not None]
    redrives = [r["redrive"] for r in conv if r.get("redrive") is not None]
    windows = sum(d["windows"] for d in redrives)
    return {
        "runs": len(records),
        "failed": len(records) - len(runs),
        "converged": len(conv),
        "mean_learning_time_s": statistics.mean(lts) if lts else None,
        "learning_time_se_s": statistics.stdev(lts) / len(lts) ** 0.5 if len(lts) > 1 else None,
        "median_learning_time_s": statistics.median(lts) if lts else None,
        "min_learning_time_s": min(lts) if lts else None,
        "max_learning_time_s": max(lts) if lts else None,
        "mean_wall_s": statistics.mean(r["wall_s"] for r in runs) if runs else None,
        "mean_generations": statistics.mean(r["generations"] for r in runs) if runs else None,
        **_drive_stats("test", tests),
        "test_backoffs_total": sum(t.get("backoffs", 0) for t in tests) if tests else None,
        "test_runs_stuck": sum(1 for t in tests if t.get("stuck_ticks", 0) > 0),
        **_drive_stats("guarded_test", guarded),
        "redrive_windows": windows,
        "redrive_pass_fraction": sum(d["passed"] for d in redrives) / windows if windows else None,
        "redrive_runs_passing_half": sum(1 for d in redrives if 2 * d["passed"] >= d["windows"]),
        **_cycle_stats(runs),
    }


def _cycle_stats(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """What the RL+GA cycle reports: the genes a generation could mutate, before and after
    the steady vector; the states re-pinned; the share of robot time spent exploring."""
    masks = sum(r.get("gene_masks", 0) for r in runs)
    if not masks:
        return {
            "genes_offered_mean": None,
            "genes_kept_mean": None,
            "repins_mean": None,
            "explore_share": None,
            "greedy_explore_share": None,
        }
    # Unknown, not 0, if a run stored before exploring ticks were counted is among them.
    counted = [r for r in runs if r.get("converged") and "explore_ticks" in r]
    learning = sum(r["learning_time_s"] for r in counted) / TICK_S
    known = bool(counted) and len(counted) == sum(bool(r.get("converged")) for r in runs)
    return {
        "genes_offered_mean": sum(r["candidate_genes"] for r in runs) / masks,
        "genes_kept_mean": sum(r["kept_genes"] for r in runs) / masks,
        # Unknown, not 0, if a run stored before pins were counted is among them.
        "repins_mean": sum(r["repins"] for r in runs) / len(runs)
        if all("repins" in r for r in runs)
        else None,
        # Of the converged runs' robot time before their windows, the share spent driving
        # chromosomes (all of it comes before the window), and the greedy chromosome's.
        "explore_share": sum(r["explore_ticks"] for r in counted) / learning
        if known and learning
        else None,
        "greedy_explore_share": sum(r["greedy_explore_ticks"] for r in counted) / learning
        if known and learning
        else None,
    }


def _count(total: int | None, runs: int | None, what: str = "") -> str:
    if total is None:
        return "-"
    if runs is None:
        return str(total)
    return f"{total} ({runs}{' ' + what if what else ''})"


def runs_text(st: dict[str, Any]) -> str:
    """``19``, or ``19 (1 failed)``: a failed run stays in the table."""
    failed = st.get("failed") or 0
    return f"{st['runs']} ({failed} failed)" if failed else str(st["runs"])


def wall_text(result: dict[str, Any]) -> str:
    """``Wall clock 148 s with 2 workers``, and the runs an earlier call left in ``--out``."""
    text = f"Wall clock {result['wall_s']:.0f} s with {result['pool']}"
    if result.get("stored_runs"):
        text += f" for {result['ran_runs']} runs ({result['stored_runs']} more from --out)"
    return text


def _rates(actions: list[float] | None) -> str:
    return ", ".join(f"{a:g}" for a in actions) if actions else "-"


def _cycle_notes(result: dict[str, Any]) -> str:
    n = int(result.get("window_segment_ticks") or 0)
    text = f"; the window moved to a random start every {n} ticks" if n else ""
    if result.get("extend_pins"):
        text += "; unpinned states take the nearest pinned state's action"
    if result.get("adopt_at_progress") and result.get("progress_m"):
        text += (
            f"; a chromosome {result['progress_m']:g} m past its problem becomes the greedy"
            " policy there"
        )
    if result.get("reuse_greedy_drive"):
        text += "; a problem's first generation takes the greedy run from the drive that met it"
    margin = result.get("contact_margin_m")
    if margin:
        text += (
            f"; the learning twin's bumpers close {100 * margin:g} cm before the body touches"
            " (the test drives feel the body's)"
        )
    near = result.get("near_miss_m")
    if near:
        text += f"; an echo within {near:g} m of the centre is a contact while learning"
    reflex = result.get("reflex_visits")
    if reflex:
        text += (
            f"; the policy files give the states left fewer than {reflex} times, not pinned"
            " and not in the convergence window, the follower's turn where something is"
            " close ahead (the hardest left) or a near miss is read"
        )
    return text


def _per_method(
    result: dict[str, Any], figure: Callable[[dict[str, Any]], str | None], sentence: str
) -> list[str]:
    """A paragraph of the summary giving ``figure`` for each method that has it (none: no
    paragraph); ``sentence`` holds one ``{}`` for the list."""
    parts = [
        f"{name} {text}"
        for name, st in result["methods"].items()
        if (text := figure(st)) is not None
    ]
    return ["", sentence.format("; ".join(parts))] if parts else []


def collisions_header(task: str) -> str:
    """The tables' contacts column: for door traversal, the runs touching its frame too."""
    if task == Task.DOOR_TRAVERSAL:
        return "test collisions (runs with one; runs touching the door's frame)"
    return "test collisions (runs with one)"


def test_figures(st: dict[str, Any], task: str = Task.WALL_FOLLOWING) -> dict[str, str]:
    """A row's test-map, guarded and re-drive figures as the tables print them (door
    traversal's contacts with the runs touching the door's frame:
    :meth:`sim.maps.Door.frame_touched`)."""
    fo = st["test_fraction_ok_mean"]
    fm = st["test_fraction_ok_min"]
    go = st.get("guarded_test_fraction_ok_mean")
    gm = st.get("guarded_test_fraction_ok_min")
    rp = st.get("redrive_pass_fraction")
    guarded = _count(st["guarded_test_collisions_total"], st["guarded_test_runs_with_collision"])
    return {
        "clean": f"{100 * fo:.1f} % / {100 * fm:.1f} %" if fo is not None else "-",
        "collisions": _count(st["test_collisions_total"], st["test_runs_with_collision"])
        if task != Task.DOOR_TRAVERSAL or st.get("test_runs_touching_frame") is None
        else f"{st['test_collisions_total']} ({st['test_runs_with_collision']}; "
        f"{st['test_runs_touching_frame']})",
        "backoffs": _count(st.get("test_backoffs_total"), st.get("test_runs_stuck"), "stuck"),
        "guard": f"{100 * go:.1f} % / {100 * gm:.1f} %, {guarded}"
        if go is not None and gm is not None
        else "-",
        "redrive": f"{100 * rp:.0f} % of {st['redrive_windows']} "
        f"({st['redrive_runs_passing_half']})"
        if rp is not None
        else "-",
    }


def markdown(result: dict[str, Any]) -> str:
    """The paper's table with our rows beside it."""
    task = result["task"]
    lines = [
        f"Learning {task} on the twin in map {result.get('map', '-')!r} "
        f"({result['seeds']} seeds per method, cap "
        f"{result['max_minutes']:.0f} robot-minutes; learning time is robot time before the "
        "10-minute convergence window; turn rates "
        f"{_rates(result.get('actions_deg_s'))} deg/s{_cycle_notes(result)}).",
        "",
        "| method | runs | converged | mean learning time | median | min | max "
        f"| test map: clean ticks (mean / min) | {collisions_header(task)} "
        "| test back-offs | with the guard: clean ticks (mean / min), collisions (runs) "
        "| re-drives passed (runs passing half) | paper |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    paper = PAPER.get(task, {})
    for name, st in result["methods"].items():
        p = paper.get(name)
        ptxt = f"{p[0]} runs, {fmt_minutes(p[1])}" if p else "-"
        fig = test_figures(st, task)
        lines.append(
            f"| {name} | {runs_text(st)} | {st['converged']}"
            f" | {fmt_minutes(st['mean_learning_time_s'])}"
            f" | {fmt_minutes(st['median_learning_time_s'])}"
            f" | {fmt_minutes(st['min_learning_time_s'])}"
            f" | {fmt_minutes(st['max_learning_time_s'])} | {fig['clean']}"
            f" | {fig['collisions']} | {fig['backoffs']} | {fig['guard']} | {fig['redrive']}"
            f" | {ptxt} |"
        )
    lines += _per_method(
        result,
        lambda st: (
            f"{st['genes_kept_mean']:.0f} of {st['genes_offered_mean']:.0f}"
            if st.get("genes_offered_mean")
            else None
        ),
        "Genes a generation's chromosomes could mutate, kept by the steady vector of those "
        "offered (mean per generation): {}.",
    )
    lines += _per_method(
        result,
        lambda st: f"{st['repins_mean']:.1f}" if st.get("repins_mean") is not None else None,
        "States a solution gave another action than the solution that pinned them before "
        "(mean per run): {}.",
    )
    lines += _per_method(
        result,
        lambda st: (
            f"{100 * st['explore_share']:.0f} % (the greedy chromosome "
            f"{100 * st['greedy_explore_share']:.1f} %)"
            if st.get("explore_share") is not None
            else None
        ),
        "Robot time before the window spent driving chromosomes (converged runs): {}.",
    )
    if result.get("rooms"):
        lines += [
            "",
            f"Converged policies driven 10 minutes in each room, alone and with the guard: "
            f"runs meeting the bar (no contact, at least {100 * BAR_CLEAN:.0f} % clean ticks), "
            "clean ticks (mean / min), contacts (runs with one), the longest stretch of "
            "negative ticks in a row (a lost wall), and the share of the negative ticks with "
            "the wall beyond the band (too far from it, not too near).",
            "",
            "| method | room | alone: meeting the bar | clean | contacts | longest negative "
            "| too far | guarded: meeting the bar | clean | contacts | longest negative "
            "| too far |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, st in result["methods"].items():
            for room, by in st.get("rooms", {}).items():
                cells = []
                for how in ("alone", "guarded"):
                    r = by[how]
                    if not r["drives"]:
                        cells.append("- | - | - | - | -")
                        continue
                    negative = r.get("negative_total", 0)
                    far = (
                        f"{100 * r.get('far_ticks_total', 0) / negative:.0f} %"
                        if negative and result.get("task") == Task.WALL_FOLLOWING
                        else "-"
                    )
                    cells.append(
                        f"{r['meeting_bar']} of {r['drives']}"
                        f" | {100 * r['fraction_ok_mean']:.1f} %"
                        f" / {100 * r['fraction_ok_min']:.1f} %"
                        f" | {r['collisions_total']} ({r['runs_with_collision']})"
                        f" | {r['longest_negative_max']} | {far}"
                    )
                lines.append(f"| {name} | {room} | {cells[0]} | {cells[1]} |")
    if result.get("speedup_mean") is not None:
        lines += [
            "",
            f"TTD / RL+GA mean learning time: {result['speedup_mean']:.2f}x (paper 3.9x).",
        ]
    lines += [
        "",
        "Test runs: 10 minutes of the converged greedy policy; a contact that holds the "
        "robot is backed away from as the control loop does (back-offs: count, and in "
        "brackets runs the back-off could not free); "
        + (
            "a wall-following robot that lost its wall is driven to one again as a robot's "
            "loop does (controller.runtime.wall_search). "
            if result.get("wall_search", True)
            else "no lost-wall search (--no-search). "
        )
        + "With the guard: the same drive with "
        "every turn checked by the sonar collision guard a deployed robot runs "
        "(controller.runtime.guard), which bends a turn or stops and turns in place before a "
        "contact it can see. Re-drives: each converged policy "
        "driven again from its convergence window's start with fresh sonar noise; the "
        "share of those windows without a failure (in brackets, runs that pass half or "
        "more).",
        "",
        f"{wall_text(result)}; perception model {result.get('perception_hash', '-')}.",
    ]
    return "\n".join(lines) + "\n"


def plot_curves(result: dict[str, Any], path: str | Path) -> None:
    """Time between greedy-policy failures against robot time, per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, runs) in enumerate(result["runs"].items()):
        c = colours[i % len(colours)]
        for j, r in enumerate(runs):
            pts = r["failures"]
            xs = [t / 60.0 for t, _ in pts]
            ys = [n * 0.3 for _, n in pts]
            if r["converged"] and r["learning_time_s"] is not None:
                xs.append((r["learning_time_s"] + 600.0) / 60.0)
                ys.append(600.0)
            ax.plot(xs, ys, ".-", color=c, alpha=0.35, lw=0.8, ms=2, label=name if j == 0 else None)
        # The median over seeds of the time to failure, in 5-minute bins (a converged
        # run counts as 600 s from the start of its window on).
        edges = list(range(0, 305, 5))
        med_x, med_y = [], []
        for lo, hi in itertools.pairwise(edges):
            vals = []
            for r in runs:
                if (
                    r["converged"]
                    and r["learning_time_s"] is not None
                    and (r["learning_time_s"] / 60.0 < lo)
                ):
                    vals.append(600.0)
                    continue
                vals += [n * 0.3 for t, n in r["failures"] if lo <= t / 60.0 < hi]
            if vals:
                med_x.append((lo + hi) / 2.0)
                med_y.append(statistics.median(vals))
        ax.plot(med_x, med_y, "-", color=c, lw=2.4, label=f"{name} (median)")
    ax.axhline(600.0, color="k", lw=0.6, ls="--")
    ax.set_yscale("log")
    ax.set_xlabel("robot time (min)")
    ax.set_ylabel("greedy policy: time to failure (s)")
    ax.set_title(f"{result['task']}: learning curves ({result['seeds']} seeds)")
    ax.legend()
    fig.tight_layout()
    # As every other output of the program, the figure's folders are made on the way.
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def bench_learning_command(args: argparse.Namespace) -> int:
    """Run every method on every seed and print the table; exit 1 if a run failed."""
    inputs = bench_inputs(args)
    specs = bench_specs(args, inputs, inputs.settings)
    runs = run_bench(
        specs, workers=args.workers, ray_address=args.ray, out=args.out, quiet=args.quiet
    )
    result = learning_result(args, inputs, specs, runs)
    write_outputs(args, result, markdown(result), plot_curves)
    return 1 if runs.failed else 0


def write_outputs(
    args: argparse.Namespace,
    result: dict[str, Any],
    text: str,
    plot: Callable[[dict[str, Any], str | Path], None],
) -> None:
    """Print a bench's table and write what ``--json``, ``--markdown`` and ``--plot`` ask
    (their paths were checked before any run)."""
    print(text)
    if args.json:
        save_bytes_atomic(args.json, json.dumps(result, indent=1).encode())
    if args.markdown:
        save_bytes_atomic(args.markdown, text.encode())
    if args.plot:
        plot(result, args.plot)


def bench_header(
    args: argparse.Namespace, inputs: BenchInputs, runs: BenchRuns, failed_runs: int
) -> dict[str, Any]:
    """What ``bench learning`` and ``bench sweep`` say first in their JSON: the bench, the
    pool it ran in, the machine, the perception model, whether the drives searched."""
    return {
        "task": args.task,
        "map": inputs.train_map.name,
        "seeds": args.seeds,
        "first_seed": args.first_seed,
        "max_minutes": float(args.max_minutes),
        "workers": args.workers,
        "pool": runs.pool,
        "wall_s": runs.wall_s,
        "ran_runs": runs.ran,
        "stored_runs": runs.stored,
        "failed_runs": failed_runs,
        "machine": f"{platform.machine()}, {os.cpu_count()} cpus, "
        f"Python {platform.python_version()}",
        "perception_hash": inputs.perception.content_hash,
        "wall_search": not args.no_search,
    }


def learning_result(
    args: argparse.Namespace,
    inputs: BenchInputs,
    specs: list[RunSpec],
    runs: BenchRuns,
) -> dict[str, Any]:
    """The JSON of ``bench learning``: the bench, per method its figures and its runs."""
    settings = inputs.settings
    methods = list(dict.fromkeys(s.method for s in specs))
    by_method = {
        m: sorted((runs.of(s) for s in specs if s.method == m), key=lambda r: r["seed"])
        for m in methods
    }
    failed = sum(r.get("failed", False) for rs in by_method.values() for r in rs)
    result: dict[str, Any] = {
        **bench_header(args, inputs, runs, failed),
        "actions_deg_s": list(settings.actions_deg_s),
        "window_segment_ticks": int(args.window_segment or 0),
        "extend_pins": settings.cycle.extend_pins,
        "adopt_at_progress": settings.cycle.adopt_at_progress,
        "reuse_greedy_drive": settings.cycle.reuse_greedy_drive,
        "progress_m": settings.cycle.progress_m,
        "contact_margin_m": settings.cycle.contact_margin_m,
        "near_miss_m": settings.task.near_miss_m,
        "reflex_visits": settings.reflex_visits,
        "methods": {m: run_stats(rs) for m, rs in by_method.items()},
        "rooms": inputs.rooms,
    }
    for m, rs in by_method.items():
        result["methods"][m]["rooms"] = rooms_stats(rs, inputs.rooms)
    r_mean = result["methods"].get(Method.RLGA, {}).get("mean_learning_time_s")
    t_mean = result["methods"].get(Method.TTD, {}).get("mean_learning_time_s")
    result["speedup_mean"] = t_mean / r_mean if r_mean and t_mean else None
    result["runs"] = {m: [run_row(r) for r in rs] for m, rs in by_method.items()}
    return result
