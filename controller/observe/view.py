"""The sink that shows a tick: its record, and what the loop's brain and score say, as
Foxglove messages on the session's channels.

It runs after each tick on the loop's thread and does as little as it can there: it
builds the messages a channel has a taker for (a connected client subscribed to it, or
the recording) and hands them to the SDK, which encodes and sends them off the tick.
"""

from __future__ import annotations

import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove import Channel, Schema
from foxglove.channels import (
    FrameTransformChannel,
    LaserScanChannel,
    PoseInFrameChannel,
    PosesInFrameChannel,
    SceneUpdateChannel,
)
from foxglove.messages import Pose, PoseInFrame, PosesInFrame, SceneUpdate

from controller.learning.base import LearnerBase
from controller.names import Task
from controller.observe import topics
from controller.observe.scene import (
    map_scene,
    pose3d,
    robot_scene,
    sonar_scan,
    stamp,
    transform,
)
from controller.runtime.brain import LearnerBrain
from controller.runtime.loop import ControlLoop, TickRecord
from controller.runtime.step import Event
from controller.tasks import TaskSettings, right_wall_distance_m
from sim.maps import MapSpec

#: The trajectory keeps one pose every this many ticks...
TRAIL_EVERY_TICKS = 5
#: ...and this many of them: the last 10 robot-minutes, a bounded message per tick.
TRAIL_POSES = 400

# The JSON schemas of the two channels of our own, so that Foxglove knows the fields.
_NUMBER_OR_NULL: dict[str, Any] = {"type": ["number", "null"]}
TICK_SCHEMA: dict[str, Any] = {
    "title": topics.TICK.schema,
    "type": "object",
    "properties": {
        "tick": {"type": "integer"},
        "robot_time_s": {"type": "number"},
        "state": {"type": ["integer", "null"]},
        "action_deg_s": _NUMBER_OR_NULL,
        "reward": _NUMBER_OR_NULL,
        "streak": {"type": ["integer", "null"]},
        "stage": {"type": "string"},
        "events": {"type": "array", "items": {"type": "string"}},
        "guard": {"type": ["string", "null"], "enum": ["bend", "turn_in_place", None]},
        "back_off": {"type": "boolean"},
        "overrun": {"type": "boolean"},
        "bumpers_closed": {"type": "array", "items": {"type": "integer"}},
        "right_wall_m": _NUMBER_OR_NULL,
        "lateness_ms": {"type": "number"},
        "overruns": {"type": "integer"},
        "policy_id": {"type": "string"},
    },
}
PROGRESS_SCHEMA: dict[str, Any] = {
    "title": topics.PROGRESS.schema,
    "type": "object",
    "properties": {
        "robot_time_s": {"type": "number"},
        "learning": {"type": "boolean"},
        "clean_run": {"type": "integer"},
        "stage": {"type": ["string", "null"]},
        "population": {"type": ["integer", "null"]},
        "generation": {"type": ["integer", "null"]},
        "local_problems": {"type": ["integer", "null"]},
        "solved_problems": {"type": ["integer", "null"]},
        "converged": {"type": ["boolean", "null"]},
        "failures": {"type": ["integer", "null"]},
    },
}

_BACK_OFF = {Event.BACKOFF_START, Event.BACK_OFF, Event.BACKOFF_FREE}


def _json_channel(topic: str, schema: dict[str, Any], context: Any) -> Channel:
    return Channel(
        topic,
        schema=Schema(name=schema["title"], encoding="jsonschema", data=_dumps(schema)),
        message_encoding="json",
        context=context,
    )


def _dumps(value: Any) -> bytes:
    return json.dumps(value).encode()


@dataclass(frozen=True)
class Channels:
    """The channels of one session (one SDK context), made once."""

    map: SceneUpdateChannel
    robot: SceneUpdateChannel
    pose: PoseInFrameChannel
    trajectory: PosesInFrameChannel
    tf: FrameTransformChannel
    tf_odometry: FrameTransformChannel | None
    sonar: LaserScanChannel
    tick: Channel
    progress: Channel

    @classmethod
    def open(cls, context: Any, *, ground_truth: bool) -> Channels:
        """Make every channel in ``context`` (advertised to clients from now on)."""
        return cls(
            map=SceneUpdateChannel(topics.MAP.topic, context=context),
            robot=SceneUpdateChannel(topics.ROBOT.topic, context=context),
            pose=PoseInFrameChannel(topics.POSE.topic, context=context),
            trajectory=PosesInFrameChannel(topics.TRAJECTORY.topic, context=context),
            tf=FrameTransformChannel(topics.TF.topic, context=context),
            tf_odometry=(
                FrameTransformChannel(topics.TF_ODOMETRY.topic, context=context)
                if ground_truth
                else None
            ),
            sonar=LaserScanChannel(topics.SONAR.topic, context=context),
            tick=_json_channel(topics.TICK.topic, TICK_SCHEMA, context),
            progress=_json_channel(topics.PROGRESS.topic, PROGRESS_SCHEMA, context),
        )


class TickView:
    """A sink that publishes each tick of ``loop`` on ``channels``.

    Args:
        channels: the session's channels.
        loop: the loop watched: its brain (a learner's progress), its step's score (a
            policy's failure streak and clean run) and its counters are read each tick.
        map_spec: the map drawn under the robot.
        task: the task driven (wall following draws the right-wall estimate and band).
        robot_time: stamp messages with robot time (the twin) rather than the wall clock.
        flush: called after each tick (the recording's periodic flush), if given.
    """

    def __init__(
        self,
        channels: Channels,
        loop: ControlLoop,
        map_spec: MapSpec,
        task: str,
        *,
        robot_time: bool,
        flush: Callable[[], None] | None = None,
    ) -> None:
        self.channels = channels
        self.loop = loop
        self.robot_time = robot_time
        self.flush = flush
        self.band_m = TaskSettings().band_m if task == Task.WALL_FOLLOWING else None
        # The map never changes: one message, logged again each tick so that a client
        # connecting late, or a recording opened anywhere, has it.
        self._map: SceneUpdate = map_scene(map_spec)
        self._trail: deque[Pose] = deque(maxlen=TRAIL_POSES)
        self._period_ns = round(loop.period_s * 1e9)

    def __call__(self, record: TickRecord) -> None:
        """Sink entry point: publish the tick."""
        c = self.channels
        ns = record.tick * self._period_ns if self.robot_time else time.time_ns()
        pose = record.pose
        if c.map.has_sinks():
            c.map.log(self._map, log_time=ns)
        wants_robot = c.robot.has_sinks()
        wants_tick = c.tick.has_sinks()
        right_wall: float | None = None
        closed: list[int] = []
        if wants_robot or wants_tick:
            if self.band_m is not None:
                right_wall = right_wall_distance_m(record.sonar_m)
            if record.bumpers is not None and record.bumped:
                closed = np.flatnonzero(record.bumpers).tolist()
        if wants_robot:
            c.robot.log(robot_scene(ns, closed, right_wall, self.band_m), log_time=ns)
        if pose is not None:
            here = pose3d(pose)
            if record.tick % TRAIL_EVERY_TICKS == 0:
                self._trail.append(here)
            if c.pose.has_sinks():
                c.pose.log(
                    PoseInFrame(timestamp=stamp(ns), frame_id=topics.MAP_FRAME, pose=here),
                    log_time=ns,
                )
            if c.trajectory.has_sinks():
                c.trajectory.log(
                    PosesInFrame(
                        timestamp=stamp(ns), frame_id=topics.MAP_FRAME, poses=[*self._trail, here]
                    ),
                    log_time=ns,
                )
            # On the twin the observed pose is the true one (its odometry is exact), so
            # both frames come from it; on a robot the body frame is odometry's.
            if c.tf.has_sinks():
                c.tf.log(transform(ns, topics.BASE_FRAME, pose), log_time=ns)
            if c.tf_odometry is not None and c.tf_odometry.has_sinks():
                c.tf_odometry.log(transform(ns, topics.ODOMETRY_FRAME, pose), log_time=ns)
        if c.sonar.has_sinks():
            c.sonar.log(sonar_scan(ns, record.sonar_m), log_time=ns)
        if wants_tick:
            c.tick.log(self._tick(record, closed, right_wall), log_time=ns)
        if c.progress.has_sinks():
            c.progress.log(self._progress(record), log_time=ns)
        if self.flush is not None:
            self.flush()

    def _streak(self) -> int | None:
        """Consecutive negative reinforcements: the learner's, or the policy's score's."""
        learner = self._learner()
        if learner is not None:
            return int(learner.monitor.streak)
        score = self.loop.step.score
        return None if score is None else int(score.monitor.streak)

    def _learner(self) -> LearnerBase | None:
        brain = self.loop.brain
        if isinstance(brain, LearnerBrain) and isinstance(brain.learner, LearnerBase):
            return brain.learner
        return None

    def _tick(
        self, record: TickRecord, closed: list[int], right_wall: float | None
    ) -> dict[str, Any]:
        events = record.events
        guard = (
            "turn_in_place"
            if Event.GUARD_STOP in events
            else "bend"
            if Event.GUARD_TURN in events
            else None
        )
        return {
            "tick": record.tick,
            "robot_time_s": record.robot_time_s,
            "state": record.state,
            "action_deg_s": record.action_deg_s,
            "reward": record.reward,
            "streak": self._streak(),
            "stage": record.stage,
            "events": [str(e) for e in events],
            "guard": guard,
            "back_off": any(e in _BACK_OFF for e in events),
            "overrun": Event.OVERRUN_STOP in events,
            "bumpers_closed": closed,
            "right_wall_m": right_wall,
            "lateness_ms": record.lateness_s * 1000.0,
            "overruns": self.loop.stats.overruns,
            "policy_id": record.policy_id,
        }

    def _progress(self, record: TickRecord) -> dict[str, Any]:
        learner = self._learner()
        if learner is not None:
            s = learner.status
            return {
                "robot_time_s": s.robot_time_s,
                "learning": True,
                "clean_run": s.clean_run,
                "stage": s.stage,
                "population": s.population,
                "generation": s.generation,
                "local_problems": learner.local_problems,
                "solved_problems": learner.solved_problems,
                "converged": bool(s.converged),
                "failures": None,
            }
        score = self.loop.step.score
        return {
            "robot_time_s": record.robot_time_s,
            "learning": False,
            "clean_run": 0 if score is None else score.clean_run,
            "stage": record.stage,
            "population": None,
            "generation": None,
            "local_problems": None,
            "solved_problems": None,
            "converged": None,
            "failures": None if score is None else score.failures,
        }
