"""Rate limiter for a commanded body twist: each DOF may speed up at most at its acceleration
limit and slow down at most at its deceleration limit (the paper's two limits).

Used for jog (teleop) and for ramping down on abort. Pure: the caller owns the loop and passes
``dt_s`` each step (ruckig-style).
"""

from __future__ import annotations

import math

from planner.params import DofLimits, MotionParams
from planner.state import Twist2D


def _step_speed_vector(
    vx: float, vy: float, tx: float, ty: float, lim: DofLimits, dt: float
) -> tuple[float, float]:
    # The linear DOF is a vector: limit its magnitude to max_speed, then move the current
    # velocity toward the target by at most accel·dt (growing) or decel·dt (shrinking).
    mag = math.hypot(tx, ty)
    if mag > lim.max_speed:
        tx, ty = tx * lim.max_speed / mag, ty * lim.max_speed / mag
    dx, dy = tx - vx, ty - vy
    dist = math.hypot(dx, dy)
    if dist <= 1e-15:
        return tx, ty
    speeding_up = math.hypot(tx, ty) > math.hypot(vx, vy)
    rate = lim.accel if speeding_up else lim.decel
    step = rate * dt
    if dist <= step:
        return tx, ty
    return vx + dx * step / dist, vy + dy * step / dist


def _step_speed_scalar(w: float, target: float, lim: DofLimits, dt: float) -> float:
    target = max(-lim.max_speed, min(lim.max_speed, target))
    if abs(target) > abs(w) and (target * w >= 0.0):
        rate = lim.accel
    else:
        rate = lim.decel
    step = rate * dt
    if abs(target - w) <= step:
        return target
    return w + math.copysign(step, target - w)


def limit_twist(current: Twist2D, target: Twist2D, params: MotionParams, dt_s: float) -> Twist2D:
    """The twist after one step of ``dt_s`` s from ``current`` toward ``target`` under the limits."""
    vx, vy = _step_speed_vector(
        current.vx_m_s, current.vy_m_s, target.vx_m_s, target.vy_m_s, params.linear, dt_s
    )
    w = _step_speed_scalar(current.wz_rad_s, target.wz_rad_s, params.angular, dt_s)
    return Twist2D(vx, vy, w)
