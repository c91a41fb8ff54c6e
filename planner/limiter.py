"""Rate limiter for a commanded body twist: each DOF may speed up at most at its acceleration
limit and slow down at most at its deceleration limit (the paper's two limits).

Used for jog (teleop) and for ramping down on abort. Pure: the caller owns the loop and passes
``dt_s`` each step (ruckig-style).
"""

from __future__ import annotations

import math

from omniball.planner.params import DofLimits, MotionParams
from omniball.planner.state import Twist2D


def _step_speed_vector(
    vx: float, vy: float, tx: float, ty: float, lim: DofLimits, dt: float
) -> tuple[float, float]:
    # The linear DOF is a vector: limit the target's magnitude to max_speed, then move the
    # velocity straight toward it. Along that line the speed first falls (while the velocity
    # nears the point of the line closest to zero), at most at decel, then grows, at most at
    # accel; a step that crosses the turning point uses each rate for its own part.
    mag = math.hypot(tx, ty)
    if mag > lim.max_speed:
        tx, ty = tx * lim.max_speed / mag, ty * lim.max_speed / mag
    dx, dy = tx - vx, ty - vy
    dist = math.hypot(dx, dy)
    if dist <= 1e-15:
        return tx, ty
    ux, uy = dx / dist, dy / dist
    turn = min(max(-(vx * ux + vy * uy), 0.0), dist)  # distance to the slowest point
    slow = min(turn, lim.decel * dt)
    travel = slow
    if slow >= turn:
        travel += lim.accel * (dt - slow / lim.decel)
    if travel >= dist:
        return tx, ty
    return vx + ux * travel, vy + uy * travel


def _step_speed_scalar(w: float, target: float, lim: DofLimits, dt: float) -> float:
    # Toward zero at decel, away from zero at accel; a step through zero uses both in turn.
    target = max(-lim.max_speed, min(lim.max_speed, target))
    if target == w:
        return w
    direction = math.copysign(1.0, target - w)
    toward_zero = min(abs(w), abs(target - w)) if w * direction < 0.0 else 0.0
    slow = min(toward_zero, lim.decel * dt)
    travel = slow
    if slow >= toward_zero:
        travel += lim.accel * (dt - slow / lim.decel)
    if travel >= abs(target - w):
        return target
    return w + direction * travel


def limit_twist(current: Twist2D, target: Twist2D, params: MotionParams, dt_s: float) -> Twist2D:
    """The twist after one step of ``dt_s`` s from ``current`` toward ``target`` under the limits."""
    vx, vy = _step_speed_vector(
        current.vx_m_s, current.vy_m_s, target.vx_m_s, target.vy_m_s, params.linear, dt_s
    )
    w = _step_speed_scalar(current.wz_rad_s, target.wz_rad_s, params.angular, dt_s)
    return Twist2D(vx, vy, w)
