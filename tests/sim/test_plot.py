"""The run picture: a PNG with the map, the trajectory and the echoes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.driver import SimDriver
from sim.maps import load_map
from sim.plot import plot_run


def test_plot_run_writes_a_png(tmp_path: Path) -> None:
    drv = SimDriver("corridor", seed=0)
    poses, hits = [], []
    for _ in range(80):
        drv.command_sync(0.0)
        poses.append(drv.observe_sync().pose)
        hits.append(drv.twin.last_sonar_hits())
    assert np.isfinite(hits[0]).any()
    out = plot_run(load_map("corridor"), poses, hits, tmp_path / "sub" / "run.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_plot_run_with_door_and_tuples(tmp_path: Path) -> None:
    out = plot_run(load_map("door"), [(3.0, 2.0, 1.57), (3.0, 2.5, 1.57)], [], tmp_path / "d.png")
    assert out.stat().st_size > 2000


def test_plot_run_draws_other_trajectories_beneath(tmp_path: Path) -> None:
    drv = SimDriver("corridor", seed=0)
    poses = []
    for _ in range(250):  # long enough for the direction arrows
        drv.command_sync(5.0)
        poses.append(drv.observe_sync().pose)
    alone = plot_run(load_map("corridor"), poses, [], tmp_path / "one.png")
    both = plot_run(
        load_map("corridor"),
        poses,
        [],
        tmp_path / "two.png",
        label="with the guard",
        others=[("policy alone", [(p.x + 0.3, p.y, p.heading) for p in poses])],
    )
    assert both.read_bytes() != alone.read_bytes()
