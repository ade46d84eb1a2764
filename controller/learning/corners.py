"""A convergence window that must take both kinds of corner (ours; wall following's default).

Half the earlier default's runs converged going round `training`'s free-standing box: a
loop of convex corners only, so the window certified a policy that had never met a concave one
(docs/experiments/box-loop.md). With ``CycleSettings.window_corners_deg`` set, a greedy
window counts as converged only once it also holds a left turn and a right turn of at
least that many degrees, each within ``CORNER_TICKS`` ticks: for a right-wall follower a
concave corner and a convex one. A window that has its ticks without both goes on, and
is put at a random start every ``MOVE_EVERY_TICKS`` clean ticks after that (a robot
circling one obstacle would never meet the other kind), as a window segment is, for at
most ``CORNER_WAIT_TICKS`` clean ticks more: a room without a corner of one kind cannot
hold it, and its window converges then.

The turns are read from the odometry heading each tick, as a robot has it.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from controller.policy.file import PolicyFileError

#: The span a corner's turn is measured over: 30 ticks, 9 s, 1.4 m of travel.
CORNER_TICKS = 30
#: A window with its ticks but not both corners moves to a random start this often.
MOVE_EVERY_TICKS = 500
#: A window with its ticks goes on at most this many clean ticks more for the corner it
#: lacks; past them it converges without it. A room may have no corner of one kind (a
#: plain rectangle has no convex one, for a robot inside it), and a run there, on the twin
#: or on a robot, must still end.
CORNER_WAIT_TICKS = 2000


class CornerCertificate:
    """The corners a greedy window has taken so far.

    Args:
        corner_deg: the net turn within :data:`CORNER_TICKS` ticks that counts as a corner
            (0: off; every window is certified).
    """

    def __init__(self, corner_deg: float) -> None:
        self.corner_rad = math.radians(corner_deg)
        self._deltas: deque[float] = deque(maxlen=CORNER_TICKS)
        self._turned = 0.0
        self._heading: float | None = None
        self._window: float | None = None
        self.left = False
        self.right = False

    @property
    def enabled(self) -> bool:
        """The rule is on."""
        return self.corner_rad > 0.0

    @property
    def certified(self) -> bool:
        """The window has taken a left and a right corner (always, when off)."""
        return not self.enabled or (self.left and self.right)

    def step(self, window_start_s: float, heading: float) -> None:
        """One clean tick of the window that began at ``window_start_s``."""
        if not self.enabled:
            return
        if window_start_s != self._window:
            self._window = window_start_s
            self.left = self.right = False
            self.moved()
        if self._heading is not None:
            delta = math.remainder(heading - self._heading, math.tau)
            if len(self._deltas) == self._deltas.maxlen:
                self._turned -= self._deltas[0]
            self._deltas.append(delta)
            self._turned += delta
            self.left = self.left or self._turned >= self.corner_rad
            self.right = self.right or self._turned <= -self.corner_rad
        self._heading = heading

    def moved(self) -> None:
        """The robot was put somewhere else: the next heading starts a new span."""
        self._deltas.clear()
        self._turned = 0.0
        self._heading = None

    def state(self) -> dict[str, Any]:
        """What the next :meth:`step` reads (for an exact resume)."""
        return {
            "deltas": list(self._deltas),
            "turned": self._turned,
            "heading": self._heading,
            "window": self._window,
            "left": self.left,
            "right": self.right,
        }

    def restore(self, raw: object) -> None:
        """Put back what :meth:`state` gave.

        Raises:
            PolicyFileError: ``raw`` is not such a state.
        """
        if not isinstance(raw, dict):
            raise PolicyFileError("run_state.learner.corners: expected a map")
        try:
            deltas = [float(d) for d in raw["deltas"]]
            turned = float(raw["turned"])
            heading, window = raw["heading"], raw["window"]
            left, right = raw["left"], raw["right"]
        except (KeyError, TypeError, ValueError):
            raise PolicyFileError("run_state.learner.corners: malformed") from None
        if len(deltas) > CORNER_TICKS or not all(math.isfinite(d) for d in [*deltas, turned]):
            raise PolicyFileError("run_state.learner.corners: malformed turns")
        for value in (heading, window):
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise PolicyFileError("run_state.learner.corners: malformed heading or window")
        if not (isinstance(left, bool) and isinstance(right, bool)):
            raise PolicyFileError("run_state.learner.corners: malformed corner flags")
        self._deltas = deque(deltas, maxlen=CORNER_TICKS)
        # The running sum as it was, not summed again: a resumed run adds the same floats.
        self._turned = turned
        self._heading = None if heading is None else float(heading)
        self._window = None if window is None else float(window)
        self.left, self.right = left, right
