"""A small recording body for tests of the loop's own behaviour (timing and safety)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from controller.perception.model import Perception
from controller.policy.file import PolicyFile, policy_to_bytes
from drivers.base import LINEAR_SPEED_M_S, Capabilities, Driver, Observation, Pose

# Turn rates of the small test policies: 60 deg/s circles on the spot without meeting a wall.
TEST_ACTIONS = (-60.0, -30.0, 0.0, 30.0, 60.0)


def perception_model(n_states: int = 12, seed: int = 1) -> Perception:
    """A small one-layer perception model (real parameters, real hash)."""
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.05, 1.0, size=(n_states, 4))
    return Perception(
        {
            "layers": 1,
            "sonars": [0, 14, 12, 10],
            "states": {"dtype": "<f8", "shape": [n_states, 4], "data": w.tobytes()},
            "min_m": 0.15,
            "max_m": 3.0,
        }
    )


def turning_policy(
    model: Perception,
    turn_deg_s: float,
    actions: tuple[float, ...] = TEST_ACTIONS,
    task: str = "wall-following",
) -> bytes:
    """A valid policy file that turns at ``turn_deg_s`` in every state."""
    pf = PolicyFile.constant(
        model, task, actions, actions.index(turn_deg_s), {"method": "test", "seed": 0}
    )
    return policy_to_bytes(pf)


class RecordingDriver(Driver):
    """Records every command (a float turn, or None for stop) and every placement.

    ``speeds`` holds each command's linear speed alongside (0.0 for a stop).

    ``on_observe(tick)`` runs inside each ``observe`` (tests use it to advance a fake
    clock, close a bumper, or raise); ``bumped_at`` closes a bumper on those ticks.
    """

    capabilities = Capabilities(place=True, ground_truth=False)

    def __init__(
        self,
        *,
        bumped_at: set[int] | None = None,
        on_observe: Callable[[int], None] | None = None,
    ) -> None:
        self.commands: list[float | None] = []
        self.speeds: list[float] = []
        self.placed: list[Pose] = []
        self.events: list[str] = []
        self.observed = 0
        self.bumped_at = bumped_at or set()
        self.on_observe = on_observe
        self.pose = Pose(0.0, 0.0, 0.0)

    async def connect(self) -> None:
        self.events.append("connect")

    async def observe(self) -> Observation:
        tick = self.observed
        self.observed += 1
        if self.on_observe is not None:
            self.on_observe(tick)
        bumpers = np.zeros(20, dtype=bool)
        if tick in self.bumped_at:
            bumpers[0] = True
        return Observation(np.full(16, 2.0), bumpers, self.pose, tick * 0.3)

    async def command(self, turn_deg_s: float, *, speed_m_s: float = LINEAR_SPEED_M_S) -> None:
        self.commands.append(float(turn_deg_s))
        self.speeds.append(float(speed_m_s))

    async def stop(self) -> None:
        self.commands.append(None)
        self.speeds.append(0.0)
        self.events.append("stop")

    async def close(self) -> None:
        self.events.append("close")

    async def place(self, pose: Pose) -> None:
        self.placed.append(pose)
        self.pose = pose


class ConstantPolicy:
    """Always turns at the same rate."""

    policy_id = "const"
    last_state: int | None = None

    def __init__(self, turn_deg_s: float = 10.0) -> None:
        self.turn_deg_s = turn_deg_s
        self.seen = 0

    def decide(self, obs: Observation) -> float:
        self.seen += 1
        return self.turn_deg_s
