"""The Foxglove messages of a tick, built from what the tick saw (no I/O).

Planar poses become 3D ones on the floor (z = 0, a turn about +z); the sonar ring is a
:class:`LaserScan` in the body frame; the map's walls and door posts, the robot's
footprint, its closed bumpers and the right-wall estimate with its band are scene
entities.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from foxglove.messages import (
    Color,
    CylinderPrimitive,
    FrameTransform,
    LaserScan,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from controller.observe.topics import BASE_FRAME, MAP_FRAME
from drivers.base import (
    BUMPER_SPACING_DEG,
    N_SONARS,
    ROBOT_RADIUS_M,
    SONAR_RING_RADIUS_M,
    SONAR_SPACING_DEG,
)
from drivers.base import Pose as PlanarPose
from sim.maps import MapSpec

WALL_COLOUR = Color(r=0.85, g=0.85, b=0.9, a=1.0)
DOOR_COLOUR = Color(r=1.0, g=0.6, b=0.1, a=1.0)
BODY_COLOUR = Color(r=0.2, g=0.5, b=1.0, a=0.6)
HEADING_COLOUR = Color(r=1.0, g=1.0, b=1.0, a=1.0)
BUMPER_COLOUR = Color(r=1.0, g=0.1, b=0.1, a=1.0)
ESTIMATE_COLOUR = Color(r=1.0, g=0.9, b=0.1, a=1.0)
BAND_COLOUR = Color(r=0.2, g=0.9, b=0.3, a=0.8)

WALL_HEIGHT_M = 0.3
BODY_HEIGHT_M = 0.3
# How far along the robot the band and the right-wall estimate are drawn, ahead and
# behind: a short stretch beside the body, where the right sonars look.
BESIDE_M = 0.4

#: The sonar angles (radians, counter-clockwise from the front) of a scan.
SCAN_END_RAD = math.radians(SONAR_SPACING_DEG * (N_SONARS - 1))


def stamp(ns: int) -> Timestamp:
    """A message timestamp from nanoseconds."""
    sec, nsec = divmod(ns, 1_000_000_000)
    return Timestamp(sec, nsec)


def turn(heading_rad: float) -> Quaternion:
    """The rotation of a heading: a turn about +z."""
    half = 0.5 * heading_rad
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def pose3d(pose: PlanarPose) -> Pose:
    """A planar pose on the floor."""
    return Pose(position=Vector3(x=pose.x, y=pose.y, z=0.0), orientation=turn(pose.heading))


def transform(ns: int, child: str, pose: PlanarPose) -> FrameTransform:
    """``map -> child`` at ``pose``."""
    return FrameTransform(
        timestamp=stamp(ns),
        parent_frame_id=MAP_FRAME,
        child_frame_id=child,
        translation=Vector3(x=pose.x, y=pose.y, z=0.0),
        rotation=turn(pose.heading),
    )


def sonar_scan(ns: int, sonar_m: npt.NDArray[np.float64]) -> LaserScan:
    """The 16 sonar ranges as the robot reports them, measured from the robot's centre.

    The transducers sit on the rim, so each range is the reported one plus the ring's
    radius: a scan has one origin, and the centre is the body frame's.
    """
    ranges = (np.asarray(sonar_m, dtype=np.float64) + SONAR_RING_RADIUS_M).tolist()
    return LaserScan(
        timestamp=stamp(ns),
        frame_id=BASE_FRAME,
        start_angle=0.0,
        end_angle=SCAN_END_RAD,
        ranges=ranges,
    )


def _point(x: float, y: float, z: float = 0.0) -> Point3:
    return Point3(x=x, y=y, z=z)


def map_scene(map_spec: MapSpec) -> SceneUpdate:
    """The map's walls (and door posts, where it has a door), in the map frame."""
    points: list[Point3] = []
    for x1, y1, x2, y2 in map_spec.walls.tolist():
        points += [_point(x1, y1), _point(x2, y2)]
    walls = LinePrimitive(
        type=LinePrimitiveLineType.LineList,
        thickness=0.03,
        points=points,
        color=WALL_COLOUR,
    )
    posts: list[CylinderPrimitive] = []
    if map_spec.door is not None:
        for x, y in (map_spec.door.a, map_spec.door.b):
            posts.append(
                CylinderPrimitive(
                    pose=Pose(position=Vector3(x=x, y=y, z=WALL_HEIGHT_M / 2)),
                    size=Vector3(x=0.08, y=0.08, z=WALL_HEIGHT_M),
                    bottom_scale=1.0,
                    top_scale=1.0,
                    color=DOOR_COLOUR,
                )
            )
    entity = SceneEntity(
        timestamp=stamp(0),
        frame_id=MAP_FRAME,
        id=f"map/{map_spec.name}",
        lines=[walls],
        cylinders=posts,
    )
    return SceneUpdate(entities=[entity])


def _beside(y: float, colour: Color, thickness: float) -> LinePrimitive:
    """A segment parallel to the robot's heading, ``y`` to its left (negative: right)."""
    return LinePrimitive(
        type=LinePrimitiveLineType.LineStrip,
        thickness=thickness,
        points=[_point(-BESIDE_M, y, 0.01), _point(BESIDE_M, y, 0.01)],
        color=colour,
    )


def robot_scene(
    ns: int,
    closed_bumpers: Sequence[int],
    right_wall_m: float | None,
    band_m: tuple[float, float] | None,
) -> SceneUpdate:
    """The robot in its body frame: footprint, heading, closed bumpers, right-wall band.

    Args:
        ns: the tick's time.
        closed_bumpers: the switches closed this tick (switch k at k x 18 deg).
        right_wall_m: the right-wall distance estimated from the sonars (wall
            following), from the robot's centre.
        band_m: the band that distance must stay in (wall following).
    """
    body = CylinderPrimitive(
        pose=Pose(position=Vector3(x=0.0, y=0.0, z=BODY_HEIGHT_M / 2)),
        size=Vector3(x=2 * ROBOT_RADIUS_M, y=2 * ROBOT_RADIUS_M, z=BODY_HEIGHT_M),
        bottom_scale=1.0,
        top_scale=1.0,
        color=BODY_COLOUR,
    )
    lines = [
        LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            thickness=0.03,
            points=[_point(0.0, 0.0, BODY_HEIGHT_M), _point(ROBOT_RADIUS_M, 0.0, BODY_HEIGHT_M)],
            color=HEADING_COLOUR,
        )
    ]
    if band_m is not None:
        lines += [_beside(-band_m[0], BAND_COLOUR, 0.01), _beside(-band_m[1], BAND_COLOUR, 0.01)]
    if right_wall_m is not None:
        lines.append(_beside(-right_wall_m, ESTIMATE_COLOUR, 0.03))
    bumpers = []
    for k in closed_bumpers:
        angle = math.radians(k * BUMPER_SPACING_DEG)
        bumpers.append(
            SpherePrimitive(
                pose=Pose(
                    position=Vector3(
                        x=ROBOT_RADIUS_M * math.cos(angle),
                        y=ROBOT_RADIUS_M * math.sin(angle),
                        z=0.05,
                    )
                ),
                size=Vector3(x=0.06, y=0.06, z=0.06),
                color=BUMPER_COLOUR,
            )
        )
    entity = SceneEntity(
        timestamp=stamp(ns),
        frame_id=BASE_FRAME,
        id="robot",
        frame_locked=True,
        cylinders=[body],
        lines=lines,
        spheres=bumpers,
    )
    return SceneUpdate(entities=[entity])
