"""What ``nomad-learn monitor`` without ``--robot-id`` knows of the fleet, and how it draws it.

:class:`FleetState` folds every robot's ``status``, ``telemetry`` and ``deploy/result``
messages (``nomad/+/...``: plain MQTT wildcards, which any broker, clustered or not,
serves) into one row a robot; it does no I/O, so it is tested with plain payloads.
:func:`render_fleet` turns it into a rich table for the live view; :meth:`FleetState.rows`
is the same table as JSON.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from rich.table import Table
from rich.text import Text

from controller.fleet.monitor_view import RESULT_STYLE, STATUS_STYLE
from controller.fleet.mqtt_link import STATUS_LOST

#: The topics the fleet view subscribes to (one level for the robot id).
FLEET_TOPICS = ("nomad/+/status", "nomad/+/telemetry", "nomad/+/deploy/result")
#: The clean-run share is over this much wall time.
CLEAN_WINDOW_S = 60.0
#: The tick rate is over this much wall time.
RATE_WINDOW_S = 10.0


@dataclass
class RobotRow:
    """One robot as its topics show it."""

    robot_id: str
    status: str | None = None
    last: dict[str, Any] | None = None
    last_deploy: dict[str, Any] | None = None
    telemetry_count: int = 0
    last_seen: float | None = None
    # (arrival time, the tick had no negative reinforcement)
    _ticks: deque[tuple[float, bool]] = field(default_factory=deque)

    def telemetry(self, value: dict[str, Any], now: float) -> None:
        self.last = value
        self.telemetry_count += 1
        self.last_seen = now
        reward = value.get("reward")
        self._ticks.append((now, not (isinstance(reward, int | float) and reward < 0)))
        while self._ticks and now - self._ticks[0][0] > CLEAN_WINDOW_S:
            self._ticks.popleft()

    def summary(self, now: float) -> dict[str, Any]:
        last = self.last or {}
        recent = [t for t, _ in self._ticks if now - t <= RATE_WINDOW_S]
        rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 else None
        in_window = [clean for t, clean in self._ticks if now - t <= CLEAN_WINDOW_S]
        deploy = self.last_deploy or {}
        return {
            "robot_id": self.robot_id,
            "status": self.status,
            "lost": self.status == STATUS_LOST,
            "task": last.get("task"),
            "stage": last.get("stage"),
            "policy_id": last.get("policy_id"),
            "policy_version": last.get("policy_version"),
            "ticks_per_s": None if rate is None else round(rate, 3),
            "clean_share_1min": (round(sum(in_window) / len(in_window), 4) if in_window else None),
            "last_deploy_version": deploy.get("version"),
            "last_deploy_result": deploy.get("status"),
            "last_deploy_reason": deploy.get("reason"),
            "telemetry_messages": self.telemetry_count,
            "seconds_since_telemetry": (
                None if self.last_seen is None else round(now - self.last_seen, 1)
            ),
        }


@dataclass
class FleetState:
    """Every robot seen on the broker.

    Args:
        clock: wall-clock source in seconds (monotonic); injectable for tests.
    """

    clock: Any = time.monotonic
    robots: dict[str, RobotRow] = field(default_factory=dict)
    garbage: int = 0

    def on_message(self, topic: str, value: Any) -> None:
        """Fold one decoded message (``value`` None: an undecodable payload)."""
        parts = topic.split("/")
        if len(parts) < 3 or parts[0] != "nomad":
            return
        robot_id, sub = parts[1], "/".join(parts[2:])
        if sub not in ("status", "telemetry", "deploy/result"):
            return
        row = self.robots.get(robot_id)
        if row is None:
            row = self.robots[robot_id] = RobotRow(robot_id)
        if sub == "status" and isinstance(value, str):
            row.status = value
        elif sub == "telemetry" and isinstance(value, dict) and isinstance(value.get("tick"), int):
            row.telemetry(value, float(self.clock()))
        elif sub == "deploy/result" and isinstance(value, dict):
            row.last_deploy = value
        else:
            self.garbage += 1

    def rows(self) -> list[dict[str, Any]]:
        """One summary a robot, by robot id (``monitor --json``)."""
        now = float(self.clock())
        return [self.robots[r].summary(now) for r in sorted(self.robots)]


def _fmt(value: Any, spec: str = "") -> str:
    if value is None:
        return "-"
    return format(value, spec) if spec else str(value)


def render_fleet(state: FleetState) -> Table:
    """The fleet as a table, one row a robot."""
    table = Table(title=f"nomad-learn monitor: {len(state.robots)} robot(s)")
    for col in (
        "robot",
        "status",
        "task",
        "stage",
        "policy (version)",
        "ticks/s",
        "clean, 1 min",
        "last deployment",
    ):
        table.add_column(col)
    for row in state.rows():
        status = row["status"] or "unknown"
        clean = row["clean_share_1min"]
        result = row["last_deploy_result"]
        table.add_row(
            row["robot_id"],
            Text(status, style=STATUS_STYLE.get(status, "")),
            _fmt(row["task"]),
            _fmt(row["stage"]),
            f"{_fmt(row['policy_id'])} ({_fmt(row['policy_version'])})",
            _fmt(row["ticks_per_s"], ".2f"),
            "-" if clean is None else f"{100 * clean:.1f} %",
            Text(
                f"v{_fmt(row['last_deploy_version'])} {result}" if result else "-",
                style=RESULT_STYLE.get(str(result), ""),
            ),
        )
    return table
