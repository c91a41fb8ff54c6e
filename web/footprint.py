"""The robot's footprint along a planned path: where it is drawn and its outline (pure numpy).

The footprint is the planner's (:func:`~planner.arena.robot_radius_m`: the disc through the
farthest ball centre, the size the arena check uses), drawn at every waypoint and every
:data:`FOOTPRINT_EVERY_S` of the plan, with a tick from the centre to the rim along the
heading. Units: m, rad, s; world frame (REP-103).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from omniball.planner.waypoints import Waypoint

FloatArray = npt.NDArray[np.float64]

#: A footprint every this many seconds of the plan (plus one at each waypoint).
FOOTPRINT_EVERY_S = 0.5
#: Sides of the polygon drawn for the footprint disc.
OUTLINE_SIDES = 32
#: At most this many footprints are drawn (a long plan is sampled more sparsely).
MAX_FOOTPRINTS = 400


def footprint_poses(
    t_s: FloatArray,
    x_m: FloatArray,
    y_m: FloatArray,
    theta_rad: FloatArray,
    waypoints: Sequence[Waypoint],
    every_s: float = FOOTPRINT_EVERY_S,
) -> FloatArray:
    """(K, 3) poses (x m, y m, heading rad): the plan at t = 0, every_s, 2·every_s, … and its
    end, then each waypoint. Samples are the plan's own (the nearest at or after each time);
    never more than :data:`MAX_FOOTPRINTS` (every_s grows for a long plan)."""
    if not (math.isfinite(every_s) and every_s > 0.0):
        raise ValueError(f"every_s = {every_s!r}: must be > 0 and finite")
    t = np.asarray(t_s, dtype=np.float64)
    plan = np.zeros((0, 3))
    if t.size:
        duration = float(t[-1] - t[0])
        budget = max(1, MAX_FOOTPRINTS - len(waypoints) - 1)
        step = max(every_s, duration / budget)
        times = t[0] + np.arange(0.0, duration + 1e-9, step)
        idx = np.unique(np.append(np.searchsorted(t, times - 1e-9).clip(0, t.size - 1), t.size - 1))
        plan = np.column_stack([np.asarray(x_m)[idx], np.asarray(y_m)[idx], np.asarray(theta_rad)[idx]])
    wps = np.array([[w.x_m, w.y_m, w.heading_rad] for w in waypoints]).reshape(-1, 3)
    return np.vstack([plan, wps])


def footprint_segments(
    poses: FloatArray, radius_m: float, z_m: float = 0.004, sides: int = OUTLINE_SIDES
) -> FloatArray:
    """(K·(sides + 1), 2, 3) line segments: each pose's disc of ``radius_m`` as a ``sides``-gon
    and one heading tick from the centre to the rim."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        return np.zeros((0, 2, 3))
    a = np.linspace(0.0, 2.0 * math.pi, sides + 1)
    ring = np.column_stack([np.cos(a), np.sin(a)]) * radius_m  # (sides+1, 2)
    rim = p[:, None, :2] + ring[None, :, :]  # (K, sides+1, 2)
    edges = np.stack([rim[:, :-1], rim[:, 1:]], axis=2)  # (K, sides, 2, 2)
    tip = p[:, :2] + radius_m * np.column_stack([np.cos(p[:, 2]), np.sin(p[:, 2])])
    ticks = np.stack([p[:, :2], tip], axis=1)[:, None]  # (K, 1, 2, 2)
    flat = np.concatenate([edges, ticks], axis=1).reshape(-1, 2, 2)
    return np.concatenate([flat, np.full((*flat.shape[:2], 1), z_m)], axis=2)
