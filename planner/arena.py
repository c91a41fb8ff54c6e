"""The arena: a square of ±``half_size_m`` around the world origin that the robot never leaves.

The robot's footprint is a disc of :func:`robot_radius_m` around its centre, so its centre
must stay within ±(half_size_m − radius) on both axes. Two rules use that:

* **Before a run** (:meth:`Arena.check_waypoints`, :meth:`Arena.check_samples`,
  :meth:`Arena.check_plan`): every waypoint and every sample of the planned path is inside,
  else :class:`OutsideArena` names the first one outside.
* **While moving** (:func:`bound_twist`): the commanded world-frame velocity toward each wall
  is at most what the deceleration limit can stop in the room left, so the command goes to
  zero at the boundary; motion away from or along a wall is untouched. The control loop
  passes the decel limit times :data:`DECEL_HEADROOM`, the radius plus :data:`POSE_MARGIN_M`
  and a reaction time of :data:`REACTION_S`.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import require_positive_finite
from omniball.planner.state import Pose2D, Twist2D
from omniball.planner.waypoints import Waypoint

if TYPE_CHECKING:
    from omniball.planner.plan import Plan

FloatArray = npt.NDArray[np.float64]

#: Sampled paths may round a hair past a waypoint on the boundary (m).
TOLERANCE_M = 1e-9
DECEL_HEADROOM = 0.7
"""The control loop bounds at this fraction of the decel limit: a drive that brakes 10 %
weaker and runs 10 % faster than its model still stops inside (1.1² / 0.9 = 1.34 < 1 / 0.7).
The simulated atom robot brakes 8 % weaker and its ball gains are up to 7 % off; at the full
limit it passed the wall by 3 cm from 0.5 m/s."""
POSE_MARGIN_M = 0.015
"""The control loop keeps this far (m) off the boundary: the measured pose it bounds on is
noisy (the camera's σ is 5 mm; this is 3σ), and a reading short of the wall lets the robot
creep on. Without it the simulated robot settled 5 mm past the boundary."""
REACTION_S = 0.2
"""The control loop bounds as if each command stayed in force this long (s) before a slower
one acts: the controller's setpoint watchdog (200 ms; a longer silence zeroes the motors), so
a stalled loop on a loaded host cannot carry the robot past the wall. At a load average of 39
on 2 cores (in-process loop) the simulated robot passed the wall by 5 cm without it, and
3 cm with 0.1 s."""


class OutsideArena(InvalidParameter):
    """A waypoint, a pose or a sample is outside the arena. ``field`` is ``waypoints[i]`` for
    a waypoint, ``waypoints`` for a sample of the path, ``pose`` for the measured pose; the
    message is one line naming it, e.g. ``waypoint 2 (100.00, 0.00) m is outside the arena
    (±10 m less the robot's 0.25 m radius)``."""

    def __init__(self, field: str, value: object, rule: str, message: str) -> None:
        super().__init__(field, value, rule)
        self.args = (message,)


def robot_radius_m(geometry: DriveGeometry) -> float:
    """Radius (m) of the robot's footprint: the farthest ball centre from the robot's centre.
    (A :class:`~planner.geometry.Ball` has no radius of its own, so none is added.)"""
    return max(math.hypot(b.px_m, b.py_m) for b in geometry.balls)


@dataclass(frozen=True, slots=True)
class Arena:
    """The square ±``half_size_m`` (m) on x and y around the world origin."""

    half_size_m: float

    def __post_init__(self) -> None:
        require_positive_finite("arena_half_size_m", self.half_size_m)

    def centre_limit_m(self, radius_m: float) -> float:
        """How far (m) from the origin, on each axis, the centre of a robot of ``radius_m`` may go."""
        return self.half_size_m - radius_m

    def describe(self, radius_m: float) -> str:
        return f"the arena (±{self.half_size_m:g} m less the robot's {radius_m:.2f} m radius)"

    def first_outside(self, x_m: FloatArray, y_m: FloatArray, radius_m: float) -> int | None:
        """Index of the first point (x, y) whose robot footprint is outside (NaN counts as
        outside), or None if all are inside."""
        lim = self.centre_limit_m(radius_m) + TOLERANCE_M
        x, y = np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
        inside = (np.abs(x) <= lim) & (np.abs(y) <= lim)
        if bool(inside.all()):
            return None
        return int(np.argmin(inside))

    def check_waypoints(
        self, waypoints: Sequence[Waypoint], radius_m: float, *, first_index: int = 0
    ) -> None:
        """Raise :class:`OutsideArena` for the first waypoint outside; waypoint ``k`` is
        named ``waypoints[k + first_index]`` (the caller's numbering)."""
        x = np.array([w.x_m for w in waypoints], dtype=np.float64)
        y = np.array([w.y_m for w in waypoints], dtype=np.float64)
        i = self.first_outside(x, y, radius_m)
        if i is None:
            return
        k = i + first_index
        xy = (float(x[i]), float(y[i]))
        where = self.describe(radius_m)
        raise OutsideArena(
            f"waypoints[{k}]", xy, f"is outside {where}",
            f"waypoint {k} ({xy[0]:.2f}, {xy[1]:.2f}) m is outside {where}",
        )  # fmt: skip

    def check_pose(self, pose: Pose2D, radius_m: float, what: str = "the robot's measured pose") -> None:
        """Raise :class:`OutsideArena` (field ``pose``) if ``pose`` is outside."""
        if self.first_outside(np.array([pose.x_m]), np.array([pose.y_m]), radius_m) is None:
            return
        where = self.describe(radius_m)
        raise OutsideArena(
            "pose", (pose.x_m, pose.y_m), f"is outside {where}",
            f"{what} ({pose.x_m:.2f}, {pose.y_m:.2f}) m is outside {where}; jog it back first",
        )  # fmt: skip

    def check_samples(
        self, t_s: FloatArray, x_m: FloatArray, y_m: FloatArray, radius_m: float, what: str = ""
    ) -> None:
        """Raise :class:`OutsideArena` (field ``waypoints``) for the first sample outside;
        ``what`` (e.g. ``the linear probe``) prefixes the message."""
        i = self.first_outside(x_m, y_m, radius_m)
        if i is None:
            return
        t, x, y = float(t_s[i]), float(x_m[i]), float(y_m[i])
        where = self.describe(radius_m)
        prefix = f"{what}: " if what else ""
        raise OutsideArena(
            "waypoints", (t, x, y), f"the path is outside {where}",
            f"{prefix}sample at t = {t:.2f} s ({x:.2f}, {y:.2f}) m is outside {where}",
        )  # fmt: skip

    def check_plan(self, plan: Plan, *, lead_in: bool = False, what: str = "") -> None:
        """The whole plan inside (robot radius from ``plan.geometry``): its waypoints, then
        every sample. With ``lead_in`` the plan's first waypoint is the measured pose (named
        so) and the others are numbered from 0, as the caller gave them."""
        r = robot_radius_m(plan.geometry)
        wps = list(plan.waypoints)
        if lead_in and wps:
            self.check_pose(Pose2D(wps[0].x_m, wps[0].y_m, wps[0].heading_rad), r)
            wps = wps[1:]
        try:
            self.check_waypoints(wps, r)
        except OutsideArena as exc:
            if what:
                exc.args = (f"{what}: {exc.args[0]}",)
            raise
        self.check_samples(plan.samples.t_s, plan.samples.x_m, plan.samples.y_m, r, what)


def _room_speed(room_m: float, decel_m_s2: float, dt_s: float, reaction_s: float) -> float:
    """The fastest speed (m/s) toward a wall ``room_m`` away that still stops in time when it
    is held for a reaction time T and then decelerates at ``decel_m_s2``: v·T + v²/(2·a) = d
    (√(2·a·d) when T = 0). For a loop of period ``dt_s`` T is at least dt/2, the exact
    discrete form (v² + a·dt·v = 2·a·d: along the stopping path the bound drops by exactly
    a·dt per period, and by at most that for a longer T), and v never exceeds d/dt, so one
    period cannot cross the wall."""
    if room_m <= 0.0:
        return 0.0
    a = decel_m_s2
    t = max(0.5 * dt_s, reaction_s, 0.0)
    v = a * (math.sqrt(t * t + 2.0 * room_m / a) - t) if t > 0.0 else math.sqrt(2.0 * a * room_m)
    return min(v, room_m / dt_s) if dt_s > 0.0 else v


def _bound_axis(v: float, pos: float, lim: float, decel: float, dt: float, reaction: float) -> float:
    hi = _room_speed(lim - pos, decel, dt, reaction)
    lo = -_room_speed(lim + pos, decel, dt, reaction)
    return hi if v > hi else (lo if v < lo else v)


def bound_twist(
    pose: Pose2D,
    twist: Twist2D,
    arena: Arena,
    radius_m: float,
    decel_m_s2: float,
    dt_s: float = 0.0,
    reaction_s: float = 0.0,
) -> Twist2D:
    """``twist`` (body frame) with its world-frame velocity toward each wall limited so the
    robot at ``pose`` can stop at ``decel_m_s2`` before its footprint reaches the wall (zero
    at the boundary, see :func:`_room_speed`); then back to the body frame. Motion away from
    or along a wall, and the yaw rate, are untouched; the speed never grows. With ``dt_s`` > 0
    the world frame is taken at the heading of mid-period (the twist is held for ``dt_s``, as
    :func:`omniball.planner.state.propagate` integrates it), which makes the bound exact per period.
    ``reaction_s``: how long a command may stay in force before a slower one takes effect."""
    th = pose.heading_rad + 0.5 * twist.wz_rad_s * max(dt_s, 0.0)
    c, s = math.cos(th), math.sin(th)
    vx, vy = twist.vx_m_s, twist.vy_m_s
    wx, wy = c * vx - s * vy, s * vx + c * vy
    lim = arena.centre_limit_m(radius_m)
    bx = _bound_axis(wx, pose.x_m, lim, decel_m_s2, dt_s, reaction_s)
    by = _bound_axis(wy, pose.y_m, lim, decel_m_s2, dt_s, reaction_s)
    if bx == wx and by == wy:
        return twist
    return Twist2D(c * bx + s * by, -s * bx + c * by, twist.wz_rad_s)
