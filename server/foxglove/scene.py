"""The ``/scene`` update: the robot footprint and its balls (frame ``base_link``, following the
measured pose), a ghost footprint at the plan's pose (frame ``planned``), the planned path as a
line strip, the waypoints as arrows with their index, and the arena boundary (frame
``world``). Sizes in m; the footprint's radius is the farthest ball centre (as the arena check
uses it) plus half a ball."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CylinderPrimitive,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Vector3,
)
from omniball.server.foxglove.channels import (
    BASE_LINK,
    PLANNED,
    WORLD,
    PoseXY,
    heading_quaternion,
    pose_of,
    timestamp,
)

#: The most points the path's line strip gets (a long run's plan is decimated to this).
MAX_PATH_POINTS = 2000
BALL_DIAMETER_M = 0.06
_FOOTPRINT_HEIGHT_M = 0.02
_ROBOT = Color(r=0.15, g=0.45, b=0.95, a=0.6)
_GHOST = Color(r=0.95, g=0.6, b=0.1, a=0.3)
_BALL = Color(r=0.2, g=0.2, b=0.2, a=1.0)
_PATH = Color(r=0.95, g=0.6, b=0.1, a=1.0)
_WAYPOINT = Color(r=0.1, g=0.7, b=0.3, a=1.0)
_ARENA = Color(r=0.8, g=0.1, b=0.1, a=1.0)
_IDENTITY = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(w=1.0))


@dataclass(frozen=True, slots=True)
class SceneSpec:
    """What the scene shows. ``balls``: ball centres (m, body frame); ``path_xy``: (n, 2) planned
    positions (m, world), may be empty; ``arena_half_size_m``: the arena square's half side."""

    balls: tuple[tuple[float, float], ...]
    waypoints: tuple[PoseXY, ...]
    path_xy: npt.NDArray[np.float64]
    arena_half_size_m: float


def footprint_radius_m(balls: Sequence[tuple[float, float]]) -> float:
    return max((math.hypot(x, y) for x, y in balls), default=0.2) + 0.5 * BALL_DIAMETER_M


def _robot(ts: object, frame: str, spec: SceneSpec, ghost: bool) -> SceneEntity:
    r = footprint_radius_m(spec.balls)
    disc = CylinderPrimitive(
        pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.5 * _FOOTPRINT_HEIGHT_M), orientation=Quaternion(w=1.0)),
        size=Vector3(x=2 * r, y=2 * r, z=_FOOTPRINT_HEIGHT_M),
        bottom_scale=1.0,
        top_scale=1.0,
        color=_GHOST if ghost else _ROBOT,
    )
    heading = ArrowPrimitive(
        pose=Pose(position=Vector3(x=0.0, y=0.0, z=_FOOTPRINT_HEIGHT_M), orientation=Quaternion(w=1.0)),
        shaft_length=0.7 * r,
        shaft_diameter=0.02,
        head_length=0.3 * r,
        head_diameter=0.06,
        color=_GHOST if ghost else _ROBOT,
    )
    balls = (
        []
        if ghost
        else [
            SpherePrimitive(
                pose=Pose(position=Vector3(x=x, y=y, z=0.5 * BALL_DIAMETER_M), orientation=Quaternion(w=1.0)),
                size=Vector3(x=BALL_DIAMETER_M, y=BALL_DIAMETER_M, z=BALL_DIAMETER_M),
                color=_BALL,
            )
            for x, y in spec.balls
        ]
    )
    return SceneEntity(
        timestamp=ts,  # type: ignore[arg-type]
        frame_id=frame,
        id="planned_robot" if ghost else "robot",
        frame_locked=True,
        cylinders=[disc],
        arrows=[heading],
        spheres=balls,
    )


def _decimated(path_xy: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    n = len(path_xy)
    if n <= MAX_PATH_POINTS:
        return path_xy
    idx = np.unique(np.linspace(0, n - 1, MAX_PATH_POINTS).round().astype(np.int64))
    return path_xy[idx]


def _line(points: Sequence[tuple[float, float]], kind: LinePrimitiveLineType, color: Color) -> LinePrimitive:
    return LinePrimitive(
        type=kind,
        pose=_IDENTITY,
        thickness=0.02,
        scale_invariant=False,
        points=[Point3(x=float(x), y=float(y), z=0.005) for x, y in points],
        color=color,
    )


def _waypoints(wps: Sequence[PoseXY]) -> tuple[list[ArrowPrimitive], list[TextPrimitive]]:
    arrows = [
        ArrowPrimitive(
            pose=pose_of(w, 0.01),
            shaft_length=0.15,
            shaft_diameter=0.02,
            head_length=0.08,
            head_diameter=0.06,
            color=_WAYPOINT,
        )
        for w in wps
    ]
    texts = [
        TextPrimitive(
            pose=Pose(position=Vector3(x=w.x_m, y=w.y_m, z=0.15), orientation=heading_quaternion(0.0)),
            billboard=True,
            font_size=14.0,
            scale_invariant=True,
            color=_WAYPOINT,
            text=str(i),
        )
        for i, w in enumerate(wps)
    ]
    return arrows, texts


def scene_update(ns: int, spec: SceneSpec, *, planned: bool = True) -> SceneUpdate:
    """The whole scene at log time ``ns`` (UNIX ns); each update replaces the entities by id.
    ``planned`` False (no plan now): the ghost footprint is deleted instead."""
    ts = timestamp(ns)
    h = spec.arena_half_size_m
    corners = [(-h, -h), (h, -h), (h, h), (-h, h)]
    arrows, texts = _waypoints(spec.waypoints)
    path = _decimated(spec.path_xy)
    entities = [
        _robot(ts, BASE_LINK, spec, ghost=False),
        _robot(ts, PLANNED, spec, ghost=True),
        SceneEntity(
            timestamp=ts,
            frame_id=WORLD,
            id="arena",
            lines=[_line(corners, LinePrimitiveLineType.LineLoop, _ARENA)],
        ),
        SceneEntity(timestamp=ts, frame_id=WORLD, id="waypoints", arrows=arrows, texts=texts),
        SceneEntity(
            timestamp=ts,
            frame_id=WORLD,
            id="path",
            lines=[_line([(p[0], p[1]) for p in path], LinePrimitiveLineType.LineStrip, _PATH)]
            if len(path) >= 2
            else [],
        ),
    ]
    if planned:
        return SceneUpdate(entities=entities)
    ghost = SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.MatchingId, id="planned_robot")
    return SceneUpdate(deletions=[ghost], entities=[e for i, e in enumerate(entities) if i != 1])


def balls_of(geometry_json: object) -> tuple[tuple[float, float], ...]:
    """Ball centres (m) from a stored geometry (``DriveGeometry.to_json()``); () if unreadable."""
    if not isinstance(geometry_json, dict):
        return ()
    out: list[tuple[float, float]] = []
    for b in geometry_json.get("balls", []):
        try:
            out.append((float(b["px_m"]), float(b["py_m"])))
        except (KeyError, TypeError, ValueError):
            continue
    return tuple(out)


def waypoints_of(data: object) -> tuple[PoseXY, ...]:
    """Waypoints from a run's ``meta["waypoints"]`` (``{x_m, y_m, heading_deg}`` each)."""
    if not isinstance(data, list):
        return ()
    out: list[PoseXY] = []
    for w in data:
        try:
            out.append(PoseXY(float(w["x_m"]), float(w["y_m"]), math.radians(float(w["heading_deg"]))))
        except (KeyError, TypeError, ValueError):
            continue
    return tuple(out)
