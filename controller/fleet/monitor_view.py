"""What ``nomad-learn monitor`` knows of a robot, and how it draws it.

:class:`MonitorState` folds the robot's MQTT messages into figures (tick rate, reward rate,
deployment outcomes); it does no I/O, so it is tested with plain payloads. :func:`render`
turns it into a rich renderable for the live view.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from rich.console import Group
from rich.table import Table
from rich.text import Text

# Figures are over the last this-many ticks: about 15 s of robot time at 300 ms a tick.
WINDOW_TICKS = 50


@dataclass
class MonitorState:
    """A robot as seen from its topics.

    Args:
        robot_id: the robot watched.
        clock: wall-clock source in seconds (monotonic); injectable for tests.
    """

    robot_id: str
    clock: Any = time.monotonic
    status: str | None = None
    last: dict[str, Any] | None = None
    telemetry_count: int = 0
    missed_ticks: int = 0
    checkpoint_bytes: int | None = None
    checkpoint_count: int = 0
    deploy_results: list[dict[str, Any]] = field(default_factory=list)
    garbage: int = 0
    events: dict[str, int] = field(default_factory=dict)
    _arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW_TICKS))
    _rewards: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW_TICKS))
    _lateness: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW_TICKS))

    def on_message(self, topic: str, value: Any) -> None:
        """Fold one decoded message (``value`` is None for an undecodable payload)."""
        base = f"nomad/{self.robot_id}/"
        if not topic.startswith(base):
            return
        sub = topic[len(base) :]
        if sub == "status":
            if isinstance(value, str):
                self.status = value
            else:
                self.garbage += 1
        elif sub == "telemetry":
            if isinstance(value, dict) and isinstance(value.get("tick"), int):
                self._on_telemetry(value)
            else:
                self.garbage += 1
        elif sub == "deploy/result":
            if isinstance(value, dict):
                self.deploy_results.append(value)
                del self.deploy_results[:-20]
            else:
                self.garbage += 1
        elif sub == "checkpoint":
            self.checkpoint_count += 1
            self.checkpoint_bytes = len(value) if isinstance(value, bytes) else None

    def _on_telemetry(self, value: dict[str, Any]) -> None:
        if self.last is not None and value["tick"] > self.last["tick"] + 1:
            self.missed_ticks += value["tick"] - self.last["tick"] - 1
        self.last = value
        self.telemetry_count += 1
        self._arrivals.append(float(self.clock()))
        reward = value.get("reward")
        if isinstance(reward, int | float):
            self._rewards.append(float(reward))
        for event in value.get("events") or ():
            if isinstance(event, str):
                self.events[event] = self.events.get(event, 0) + 1
        lateness = value.get("lateness_s")
        if isinstance(lateness, int | float):
            self._lateness.append(float(lateness))

    @property
    def tick_rate_hz(self) -> float | None:
        """Telemetry messages per second of wall time over the recent window."""
        if len(self._arrivals) < 2:
            return None
        span = self._arrivals[-1] - self._arrivals[0]
        return (len(self._arrivals) - 1) / span if span > 0 else None

    @property
    def negative_rate(self) -> float | None:
        """Fraction of recent ticks with a negative reinforcement."""
        if not self._rewards:
            return None
        return sum(1 for r in self._rewards if r < 0) / len(self._rewards)

    @property
    def mean_reward(self) -> float | None:
        """Mean reinforcement per tick over the recent window."""
        return sum(self._rewards) / len(self._rewards) if self._rewards else None

    @property
    def max_lateness_s(self) -> float | None:
        """Worst tick lateness the robot reported in the recent window."""
        return max(self._lateness) if self._lateness else None

    def summary(self) -> dict[str, Any]:
        """The figures as a JSON-ready map (``monitor --json``)."""
        last = self.last or {}
        return {
            "robot_id": self.robot_id,
            "status": self.status,
            "telemetry_messages": self.telemetry_count,
            "missed_ticks": self.missed_ticks,
            "tick": last.get("tick"),
            "robot_time_s": last.get("robot_time_s"),
            "tick_rate_hz": _round(self.tick_rate_hz),
            "stage": last.get("stage"),
            "state": last.get("state"),
            "action_deg_s": last.get("action_deg_s"),
            "mean_reward": _round(self.mean_reward),
            "negative_rate": _round(self.negative_rate),
            "max_lateness_s": _round(self.max_lateness_s),
            "policy_id": last.get("policy_id"),
            "telemetry_dropped_by_robot": last.get("dropped"),
            "checkpoints": self.checkpoint_count,
            "checkpoint_bytes": self.checkpoint_bytes,
            "safety_events": dict(self.events),
            "deploy_results": list(self.deploy_results),
            "undecodable_messages": self.garbage,
        }


def _round(value: float | None, digits: int = 4) -> float | None:
    return None if value is None else round(value, digits)


def _fmt(value: Any, spec: str = "") -> str:
    if value is None:
        return "-"
    return format(value, spec) if spec else str(value)


STATUS_STYLE = {"online": "bold green", "offline": "yellow", "lost": "bold red"}
RESULT_STYLE = {
    "accepted": "green",
    "committed": "bold green",
    "rejected": "red",
    "rolled_back": "bold red",
}


def render(state: MonitorState) -> Group:
    """A rich view of ``state``: a figures table and the recent deployment results."""
    s = state.summary()
    table = Table(title=f"nomad-learn monitor: {state.robot_id}", show_header=False)
    table.add_column("what", style="bold")
    table.add_column("value")
    status = s["status"] or "unknown"
    table.add_row("status", Text(status, style=STATUS_STYLE.get(status, "")))
    table.add_row("tick", f"{_fmt(s['tick'])}  (robot time {_fmt(s['robot_time_s'], '.1f')} s)")
    table.add_row("tick rate", f"{_fmt(s['tick_rate_hz'], '.2f')} Hz")
    table.add_row("stage", _fmt(s["stage"]))
    table.add_row("state / action", f"{_fmt(s['state'])} / {_fmt(s['action_deg_s'], '+.0f')} deg/s")
    neg = s["negative_rate"]
    table.add_row(
        "reward",
        f"mean {_fmt(s['mean_reward'], '+.3f')}, negative on "
        f"{'-' if neg is None else f'{100 * neg:.1f} %'} of the last {WINDOW_TICKS} ticks",
    )
    table.add_row("worst lateness", f"{_fmt(s['max_lateness_s'], '.4f')} s")
    events = ", ".join(f"{k} x{v}" for k, v in sorted(s["safety_events"].items()))
    table.add_row("safety events", events or "none")
    table.add_row("active policy", _fmt(s["policy_id"]))
    table.add_row(
        "telemetry",
        f"{s['telemetry_messages']} received, {s['missed_ticks']} missed, "
        f"{_fmt(s['telemetry_dropped_by_robot'])} dropped by the robot",
    )
    table.add_row("checkpoints", f"{s['checkpoints']} ({_fmt(s['checkpoint_bytes'])} bytes)")
    results = Table(title="deployments", show_lines=False)
    for col in ("status", "version", "reason"):
        results.add_column(col)
    for r in state.deploy_results[-8:]:
        st = str(r.get("status"))
        results.add_row(
            Text(st, style=RESULT_STYLE.get(st, "")), _fmt(r.get("version")), _fmt(r.get("reason"))
        )
    return Group(table, results)
