"""Robot state (eq. 1) and its propagation (eq. 2).

World frame (REP-103): x, y in m, heading θ in rad counter-clockwise from +x. Body frame:
x forward, y left, ω counter-clockwise (rad/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Pose2D:
    """World pose: x, y (m) and heading θ (rad, CCW from +x)."""

    x_m: float
    y_m: float
    heading_rad: float


@dataclass(frozen=True, slots=True)
class Twist2D:
    """Body twist: vx forward, vy left (m/s), ω CCW (rad/s)."""

    vx_m_s: float
    vy_m_s: float
    wz_rad_s: float


def propagate(pose: Pose2D, twist: Twist2D, dt_s: float) -> Pose2D:
    """Pose after holding the body twist constant for ``dt_s`` seconds (exact, not Euler).

    The paper's eq. 2 updates position as ``x += cos θ · (V^x Δt + ½ a Δt²)`` and
    ``y += sin θ · (…)``: it drops the lateral body speed V^y from the position update, which
    is wrong for a holonomic robot that moves sideways. This is the general update: the body
    velocity rotated by θ(t) and integrated in closed form along the arc. With ``vy = 0`` and
    ``ω → 0`` it reduces to eq. 2 with zero acceleration (``x += cos θ · V^x Δt``).
    """
    x, y, th = pose.x_m, pose.y_m, pose.heading_rad
    vx, vy, w = twist.vx_m_s, twist.vy_m_s, twist.wz_rad_s
    dth = w * dt_s
    if abs(dth) < 1e-9:
        # Series of sin(dθ)/dθ and (1 - cos dθ)/dθ keeps the small-ω case exact to O(dθ²).
        a = dt_s * (1.0 - dth * dth / 6.0)
        b = dt_s * (dth / 2.0)
    else:
        # 1 − cos dθ = 2 sin²(dθ/2): the left form loses every digit once dθ < 1e-8.
        half = math.sin(0.5 * dth)
        a = math.sin(dth) / w
        b = 2.0 * half * half / w
    dx_body = a * vx - b * vy
    dy_body = b * vx + a * vy
    c, s = math.cos(th), math.sin(th)
    return Pose2D(x + c * dx_body - s * dy_body, y + s * dx_body + c * dy_body, th + dth)


def propagate_many(
    x: FloatArray,
    y: FloatArray,
    th: FloatArray,
    vx: FloatArray,
    vy: FloatArray,
    w: FloatArray,
    dt_s: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Vectorised :func:`propagate` over arrays of states (for batch simulation)."""
    dth = w * dt_s
    small = np.abs(dth) < 1e-9
    safe_w = np.where(small, 1.0, w)
    a = np.where(small, dt_s * (1.0 - dth * dth / 6.0), np.sin(dth) / safe_w)
    half = np.sin(0.5 * dth)
    b = np.where(small, dt_s * dth / 2.0, 2.0 * half * half / safe_w)
    dxb = a * vx - b * vy
    dyb = b * vx + a * vy
    c, s = np.cos(th), np.sin(th)
    return x + c * dxb - s * dyb, y + s * dxb + c * dyb, th + dth


def world_to_body(
    vx_w: FloatArray, vy_w: FloatArray, heading_rad: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Rotate world-frame velocity into the body frame at the given heading."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    return c * vx_w + s * vy_w, -s * vx_w + c * vy_w


def body_to_world(
    vx_b: FloatArray, vy_b: FloatArray, heading_rad: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Rotate body-frame velocity into the world frame at the given heading."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    return c * vx_b - s * vy_b, s * vx_b + c * vy_b


def compose(a: Pose2D, b: Pose2D) -> Pose2D:
    """SE(2) composition a ∘ b: pose ``b``, given in the frame of ``a``, in the frame ``a`` is
    given in (heading wrapped to (-π, π])."""
    c, s = math.cos(a.heading_rad), math.sin(a.heading_rad)
    return Pose2D(
        a.x_m + c * b.x_m - s * b.y_m,
        a.y_m + s * b.x_m + c * b.y_m,
        wrap_angle(a.heading_rad + b.heading_rad),
    )


def inverse(a: Pose2D) -> Pose2D:
    """The SE(2) inverse a⁻¹, with a ∘ a⁻¹ = identity (heading wrapped to (-π, π])."""
    c, s = math.cos(a.heading_rad), math.sin(a.heading_rad)
    return Pose2D(-c * a.x_m - s * a.y_m, s * a.x_m - c * a.y_m, wrap_angle(-a.heading_rad))


def compose_points(a: Pose2D, x_m: FloatArray, y_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Points (m) given in the frame of ``a``, in the frame ``a`` is given in (the position
    part of :func:`compose`, for arrays)."""
    c, s = math.cos(a.heading_rad), math.sin(a.heading_rad)
    return a.x_m + c * x_m - s * y_m, a.y_m + s * x_m + c * y_m


def wrap_angle(angle_rad: float) -> float:
    """Angle wrapped to (-π, π]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def tracking_error(actual: Pose2D, target: Pose2D) -> tuple[float, float]:
    """Eq. 5 and 6: position error (m) and heading error (rad, wrapped) of ``actual`` vs ``target``."""
    e_xy = math.hypot(actual.x_m - target.x_m, actual.y_m - target.y_m)
    return e_xy, wrap_angle(actual.heading_rad - target.heading_rad)
