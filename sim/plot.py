"""A run drawn as the paper's figure 3: the map, the trajectory, the sonar echoes."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.base import ROBOT_RADIUS_M
from drivers.errors import NomadLearnError
from sim.maps import MapSpec

# Farther than a tick can drive (4.6 cm) by a wide margin: consecutive poses this far
# apart were a teleport.
JUMP_M = 0.3

# The file types every matplotlib this program runs with writes (a test holds them to the
# installed one): named here so that a path is checked before a long run, without paying
# matplotlib's import at start-up.
PLOT_FORMATS = (
    "png",
    "pdf",
    "svg",
    "svgz",
    "eps",
    "ps",
    "jpg",
    "jpeg",
    "tif",
    "tiff",
    "webp",
    "pgf",
    "raw",
    "rgba",
)


class PlotError(NomadLearnError):
    """A figure path matplotlib cannot write."""


def check_plot_path(path: str | Path, what: str = "plot") -> Path:
    """``path`` if its extension is a file type matplotlib writes.

    Args:
        path: the figure to write.
        what: how the message names the path (a flag, say ``--plot``).

    Raises:
        PlotError: naming ``what``, the path and the extensions allowed.
    """
    out = Path(path)
    if out.suffix.lower().lstrip(".") not in PLOT_FORMATS:
        raise PlotError(
            f"{what} {out}: matplotlib cannot write {out.suffix or 'a name without an extension'}"
            f"; end it in one of {', '.join('.' + f for f in PLOT_FORMATS)}"
        )
    return out


def _xyh(p: Any) -> tuple[float, float, float]:
    if hasattr(p, "x"):
        return float(p.x), float(p.y), float(getattr(p, "heading", 0.0))
    x, y, *rest = p
    return float(x), float(y), float(rest[0]) if rest else 0.0


#: The end pose's colour (red marks contacts), and the other trajectories' colours.
END_COLOUR = "tab:purple"
OTHER_COLOURS = ("tab:orange", "tab:olive", "tab:cyan")
#: Ticks between the arrows that show which way the robot drove (every 30 s of robot time).
ARROW_EVERY_TICKS = 100


def _trajectory(
    ax: Any, poses: Sequence[Any], label: str, colour: str, *, lw: float, alpha: float
) -> npt.NDArray[np.float64]:
    """Draw one trajectory, with arrows along it for the direction of travel."""
    xyh = np.array([_xyh(p) for p in poses], dtype=float).reshape(-1, 3)
    if not len(xyh):
        return xyh
    # A relocation (a new episode's start) is a jump, not a path: break the line.
    jumps = np.hypot(*np.diff(xyh[:, :2], axis=0).T) > JUMP_M
    pieces = np.split(xyh[:, :2], np.flatnonzero(jumps) + 1)
    for i, piece in enumerate(pieces):
        ax.plot(
            piece[:, 0],
            piece[:, 1],
            "-",
            color=colour,
            lw=lw,
            alpha=alpha,
            label=label if i == 0 else None,
        )
    marks = xyh[ARROW_EVERY_TICKS // 2 :: ARROW_EVERY_TICKS]
    if len(marks):
        ax.quiver(
            marks[:, 0],
            marks[:, 1],
            np.cos(marks[:, 2]),
            np.sin(marks[:, 2]),
            color=colour,
            alpha=alpha,
            angles="xy",
            scale_units="xy",
            scale=1 / 0.25,  # 25 cm arrows
            width=0.004,
        )
    return xyh


def plot_run(
    map_spec: MapSpec,
    poses: Sequence[Any],
    sonar_hits: Iterable[npt.ArrayLike] = (),
    path: str | Path = "run.png",
    title: str | None = None,
    *,
    contacts: Sequence[tuple[float, float]] = (),
    label: str = "trajectory",
    others: Sequence[tuple[str, Sequence[Any]]] = (),
    dpi: int = 120,
) -> Path:
    """Write a PNG of a run.

    Args:
        map_spec: the map the run was in.
        poses: the robot's poses, oldest first: ``(x, y, heading_rad)`` tuples or objects
            with ``x``, ``y`` (and ``heading``) attributes.
        sonar_hits: per tick, an ``(n, 2)`` array of echo points (as from
            :meth:`sim.twin.Twin.last_sonar_hits`); NaN rows are skipped.
        path: the PNG to write (parent folders are created).
        title: the figure's title; default the map's name and the run's length.
        contacts: ``(x, y)`` of the robot's centre at each bumper contact, marked.
        label: what the legend calls ``poses``' trajectory.
        others: more trajectories drawn beneath it, each ``(label, poses)``: the same
            policy driven another way, say.
        dpi: resolution.

    Returns:
        The path written.
    """
    out = check_plot_path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    xmin, ymin, xmax, ymax = map_spec.bounds
    width, height = xmax - xmin, ymax - ymin
    scale = 9.0 / max(width, height, 1e-9)
    # matplotlib is imported here, the one place that draws: it takes a third of a second,
    # and every command line would pay it at start-up for the one that plots.
    import matplotlib

    matplotlib.use("Agg")  # files only; no display is needed or assumed
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(max(3.0, width * scale + 1), max(2.5, height * scale + 1)))
    try:
        hits = [np.asarray(h, dtype=float).reshape(-1, 2) for h in sonar_hits]
        if hits:
            pts = np.concatenate(hits)
            pts = pts[np.isfinite(pts).all(axis=1)]
            ax.plot(pts[:, 0], pts[:, 1], ".", ms=1.0, color="tab:gray", label="sonar echoes")
        for x1, y1, x2, y2 in map_spec.walls:
            ax.plot([x1, x2], [y1, y2], "-", color="black", lw=2.0, solid_capstyle="round")
        if map_spec.door is not None:
            (ax_, ay_), (bx, by) = map_spec.door.a, map_spec.door.b
            ax.plot([ax_, bx], [ay_, by], ":", color="tab:green", lw=1.5, label="door")
        for (other_label, other_poses), colour in zip(others, OTHER_COLOURS, strict=False):
            _trajectory(ax, other_poses, other_label, colour, lw=0.8, alpha=0.6)
        if len(poses):
            xyh = _trajectory(ax, poses, label, "tab:blue", lw=1.0, alpha=1.0)
            ax.plot(xyh[0, 0], xyh[0, 1], "o", color="tab:green", ms=5, label="start")
            # The end pose in a colour of its own: red is the contacts' colour.
            x, y, h = xyh[-1]
            ax.add_patch(Circle((x, y), ROBOT_RADIUS_M, fill=False, color=END_COLOUR, lw=1.2))
            ax.plot(
                [x, x + ROBOT_RADIUS_M * math.cos(h)],
                [y, y + ROBOT_RADIUS_M * math.sin(h)],
                "-",
                color=END_COLOUR,
                lw=1.2,
                label="end (body and heading)",
            )
        if len(contacts):
            cxy = np.asarray(contacts, dtype=float).reshape(-1, 2)
            ax.plot(cxy[:, 0], cxy[:, 1], "x", color="tab:red", ms=6, mew=1.5, label="contacts")
        ax.set_aspect("equal")
        margin = 0.3
        ax.set_xlim(xmin - margin, xmax + margin)
        ax.set_ylim(ymin - margin, ymax + margin)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(title or f"{map_spec.name}: {len(poses)} ticks")
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7)
        fig.tight_layout()
        fig.savefig(out, dpi=dpi)
    finally:
        plt.close(fig)
    return out
