"""``nomad-learn bench sweep``: a grid of learner settings x seeds, one table and one figure.

Every cell of the grid (:mod:`controller.cli.settings_grid`) is ``bench learning``'s runs
with the cell's settings on top of the flags': the same runs (:mod:`controller.cli.bench_runs`),
in the same pool, kept in the same ``--out`` folder, so a cell that equals an earlier
``bench learning`` takes its runs from there.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from controller.cli.bench_flags import bench_inputs, bench_specs
from controller.cli.bench_progress import fmt_minutes
from controller.cli.bench_runner import run_bench
from controller.cli.bench_runs import RunSpec, run_row
from controller.cli.learning_bench import (
    bench_header,
    collisions_header,
    run_stats,
    runs_text,
    test_figures,
    wall_text,
    write_outputs,
)
from controller.cli.settings_grid import check_axes, grid_cells, parse_grid


def _jsonable(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def bench_sweep_command(args: argparse.Namespace) -> int:
    """Run every cell of the grid on every seed and print the table; exit 1 if a run failed."""
    axes = [parse_grid(text) for text in args.grid]
    check_axes(axes)
    inputs = bench_inputs(args)
    cells = grid_cells(inputs.settings, axes)
    specs_by_cell: list[tuple[tuple[tuple[str, str], ...], list[RunSpec]]] = [
        (names, bench_specs(args, inputs, settings, names)) for names, settings in cells
    ]
    specs = [s for _, cell_specs in specs_by_cell for s in cell_specs]
    runs = run_bench(
        specs, workers=args.workers, ray_address=args.ray, out=args.out, quiet=args.quiet
    )
    rows: list[dict[str, Any]] = []
    run_rows: list[dict[str, Any]] = []
    values = {a.name: dict(zip(a.texts, a.values, strict=True)) for a in axes}
    for names, cell_specs in specs_by_cell:
        setting = {n: _jsonable(values[n][t]) for n, t in names}
        for method in inputs.methods:
            records = sorted(
                (runs.of(s) for s in cell_specs if s.method == method), key=lambda r: r["seed"]
            )
            rows.append({"settings": setting, "method": method, **run_stats(records)})
            run_rows += [{"settings": setting, "method": method, **run_row(r)} for r in records]
    result: dict[str, Any] = {
        **bench_header(args, inputs, runs, sum(1 for r in run_rows if r["failed"])),
        "methods": inputs.methods,
        "grid": [
            {"name": a.name, "setting": a.path, "values": [_jsonable(v) for v in a.values]}
            for a in axes
        ],
        "cells": rows,
        "runs": run_rows,
    }
    write_outputs(args, result, sweep_markdown(result), plot_sweep)
    return 1 if runs.failed else 0


def _mean_se(row: dict[str, Any]) -> str:
    mean = row["mean_learning_time_s"]
    se = row["learning_time_se_s"]
    if mean is None:
        return "-"
    return f"{fmt_minutes(mean)} ± {fmt_minutes(se)}" if se is not None else fmt_minutes(mean)


def _setting_text(value: Any) -> str:
    if isinstance(value, list):
        return "/".join(f"{v:g}" for v in value)
    if isinstance(value, bool) or value is None:
        return str(value).lower()
    return f"{value:g}" if isinstance(value, float) else str(value)


def sweep_markdown(result: dict[str, Any]) -> str:
    """One row per cell and method."""
    names = [a["name"] for a in result["grid"]]
    shape = " x ".join(f"{len(a['values'])} {a['name']}" for a in result["grid"])
    lines = [
        f"Sweep of {result['task']} on the twin in map {result['map']!r}: {shape}"
        f" settings, {result['seeds']} seeds from {result['first_seed']} per cell and method, "
        f"cap {result['max_minutes']:g} robot-minutes. Learning time is robot time before "
        "the 10-minute convergence window, over the converged runs, ± its standard error; "
        "the test columns are bench learning's.",
        "",
        "| "
        + " | ".join(names)
        + " | method | runs | converged | mean learning time ± s.e. | median "
        f"| test map: clean ticks (mean / min) | {collisions_header(result['task'])} "
        "| with the guard: clean ticks (mean / min), collisions (runs) "
        "| re-drives passed (runs passing half) |",
        "|" + "---|" * (len(names) + 9),
    ]
    for row in result["cells"]:
        fig = test_figures(row, result["task"])
        cells = " | ".join(_setting_text(row["settings"][n]) for n in names)
        lines.append(
            f"| {cells} | {row['method']} | {runs_text(row)} | {row['converged']}"
            f" | {_mean_se(row)} | {fmt_minutes(row['median_learning_time_s'])}"
            f" | {fig['clean']} | {fig['collisions']} | {fig['guard']} | {fig['redrive']} |"
        )
    lines += ["", f"{wall_text(result)}; perception model {result['perception_hash']}."]
    return "\n".join(lines) + "\n"


def plot_sweep(result: dict[str, Any], path: str | Path) -> None:
    """Mean learning time with its standard error per cell, one series per method."""
    # matplotlib is imported where the figure is drawn, as sim/plot.py does: every
    # command line would pay its start-up for the one bench that plots.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [a["name"] for a in result["grid"]]
    methods = result["methods"]
    labels: list[str] = []
    for row in result["cells"]:
        label = "\n".join(f"{n}={_setting_text(row['settings'][n])}" for n in names)
        if label not in labels:
            labels.append(label)
    fig, ax = plt.subplots(figsize=(min(20.0, max(6.0, 1.6 * len(labels) + 2.0)), 4.5))
    width = 0.6 / max(1, len(methods))
    for k, method in enumerate(methods):
        rows = [r for r in result["cells"] if r["method"] == method]
        xs, ys, es = [], [], []
        for i, row in enumerate(rows):
            if row["mean_learning_time_s"] is None:
                continue
            x = i + (k - (len(methods) - 1) / 2) * width
            xs.append(x)
            ys.append(row["mean_learning_time_s"] / 60.0)
            es.append((row["learning_time_se_s"] or 0.0) / 60.0)
            ax.annotate(
                f"{row['converged']}/{row['runs']}",
                (x, ys[-1]),
                textcoords="offset points",
                xytext=(4, 4),
                fontsize=7,
            )
        ax.errorbar(xs, ys, yerr=es, fmt="o", capsize=3, label=method)
    ax.set_xticks(range(len(labels)), labels, fontsize=8, rotation=30 if len(labels) > 8 else 0)
    ax.set_ylabel("mean learning time (robot min) ± s.e.")
    ax.set_title(
        f"{result['task']}: {result['seeds']} seeds per cell (converged / runs beside each)"
    )
    ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
