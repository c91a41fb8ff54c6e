"""State propagation (paper eq. 2) and the residuals (eq. 5, 6)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.planner.state import (
    Pose2D,
    Twist2D,
    body_to_world,
    compose,
    compose_points,
    inverse,
    propagate,
    propagate_many,
    tracking_error,
    world_to_body,
    wrap_angle,
)

pose_st = st.builds(Pose2D, st.floats(-10.0, 10.0), st.floats(-10.0, 10.0), st.floats(-math.pi, math.pi))
twist_st = st.builds(Twist2D, st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-3.0, 3.0))


def eq2_position(pose: Pose2D, twist: Twist2D, dt: float) -> tuple[float, float, float]:
    """The paper's eq. 2 with zero acceleration, literally: x += cos θ·V^x Δt, y += sin θ·V^x Δt,
    θ += ω Δt. V^y does not appear."""
    return (
        pose.x_m + math.cos(pose.heading_rad) * twist.vx_m_s * dt,
        pose.y_m + math.sin(pose.heading_rad) * twist.vx_m_s * dt,
        pose.heading_rad + twist.wz_rad_s * dt,
    )


def euler(pose: Pose2D, twist: Twist2D, dt: float, steps: int) -> tuple[float, float, float]:
    """Fine forward-Euler integration of the body twist rotated by the current heading."""
    h = dt / steps
    th = pose.heading_rad + twist.wz_rad_s * h * np.arange(steps)
    vx_w, vy_w = body_to_world(np.full(steps, twist.vx_m_s), np.full(steps, twist.vy_m_s), th)
    return (
        pose.x_m + float(np.sum(vx_w)) * h,
        pose.y_m + float(np.sum(vy_w)) * h,
        pose.heading_rad + twist.wz_rad_s * dt,
    )


@settings(deadline=None)
@given(pose=pose_st, twist=twist_st, dt=st.floats(0.001, 2.0))
def test_propagate_is_exact_for_constant_twist(pose: Pose2D, twist: Twist2D, dt: float) -> None:
    exact = propagate(pose, twist, dt)
    steps = 20_000
    x, y, th = euler(pose, twist, dt, steps)
    x2, y2, _ = euler(pose, twist, dt, steps // 2)
    speed = math.hypot(twist.vx_m_s, twist.vy_m_s)
    turn = abs(twist.wz_rad_s) * dt
    # Euler's error is about ½·|v|·|ω|·dt²/steps (the heading lags by half a step) ...
    bound1 = speed * turn * dt / steps + 1e-12
    assert abs(exact.x_m - x) <= bound1
    assert abs(exact.y_m - y) <= bound1
    assert exact.heading_rad == pytest.approx(th, abs=1e-15)
    # ... and first order, so Richardson extrapolation 2·E(N) − E(N/2) is second order:
    # it must meet the closed form far more tightly.
    bound2 = speed * turn * turn * dt / steps**2 + 1e-12
    assert abs(exact.x_m - (2 * x - x2)) <= bound2
    assert abs(exact.y_m - (2 * y - y2)) <= bound2


@settings(deadline=None)
@given(pose=pose_st, vx=st.floats(-2.0, 2.0), dt=st.floats(0.0, 2.0))
def test_reduces_to_eq2_without_lateral_speed_or_turn(pose: Pose2D, vx: float, dt: float) -> None:
    twist = Twist2D(vx, 0.0, 0.0)
    p = propagate(pose, twist, dt)
    x, y, th = eq2_position(pose, twist, dt)
    assert p.x_m == pytest.approx(x, abs=1e-14)
    assert p.y_m == pytest.approx(y, abs=1e-14)
    assert p.heading_rad == th


@settings(deadline=None)
@given(pose=pose_st, twist=twist_st, dt=st.floats(0.0, 2.0))
def test_two_half_steps_equal_one_step(pose: Pose2D, twist: Twist2D, dt: float) -> None:
    one = propagate(pose, twist, dt)
    two = propagate(propagate(pose, twist, dt / 2.0), twist, dt / 2.0)
    assert two.x_m == pytest.approx(one.x_m, abs=1e-12)
    assert two.y_m == pytest.approx(one.y_m, abs=1e-12)
    assert two.heading_rad == pytest.approx(one.heading_rad, abs=1e-14)


@settings(deadline=None)
@given(pose=pose_st, vy=st.floats(-2.0, 2.0).filter(lambda v: abs(v) > 1e-3), dt=st.floats(0.01, 2.0))
def test_sideways_move_follows_left_normal_which_eq2_drops(pose: Pose2D, vy: float, dt: float) -> None:
    p = propagate(pose, Twist2D(0.0, vy, 0.0), dt)
    th = pose.heading_rad
    # Body +y is the heading's left normal (−sin θ, cos θ) in the world (REP-103).
    assert p.x_m - pose.x_m == pytest.approx(-math.sin(th) * vy * dt, abs=1e-12)
    assert p.y_m - pose.y_m == pytest.approx(math.cos(th) * vy * dt, abs=1e-12)
    assert math.hypot(p.x_m - pose.x_m, p.y_m - pose.y_m) == pytest.approx(abs(vy) * dt, rel=1e-12)
    # Eq. 2 as printed has no V^y term: it would leave the robot where it was.
    x, y, _ = eq2_position(pose, Twist2D(0.0, vy, 0.0), dt)
    assert (x, y) == (pose.x_m, pose.y_m)


@pytest.mark.parametrize("w", [1e-12, 5e-9, 2e-8, 1e-7, 1e-5, 1e-3])
def test_small_turn_rates_keep_their_digits(w: float) -> None:
    # A forward move with a tiny turn drifts left by v·(1 − cos ωt)/ω ≈ v·ω·t²/2. The naive
    # (1 − cos)/ω form returns 0 here once ω·t < 1.5e-8 (cos rounds to 1).
    p = propagate(Pose2D(0.0, 0.0, 0.0), Twist2D(1.0, 0.0, w), 1.0)
    drift = 2.0 * math.sin(w / 2.0) ** 2 / w  # = (1 − cos w)/w, without cancellation
    assert p.y_m == pytest.approx(drift, rel=1e-12)
    assert p.y_m == pytest.approx(w / 2.0 - w**3 / 24.0, rel=1e-9)


@settings(deadline=None)
@given(poses=st.lists(st.tuples(pose_st, twist_st), min_size=1, max_size=20), dt=st.floats(0.0, 1.0))
def test_propagate_many_matches_propagate(poses: list[tuple[Pose2D, Twist2D]], dt: float) -> None:
    arr = np.array([[p.x_m, p.y_m, p.heading_rad, t.vx_m_s, t.vy_m_s, t.wz_rad_s] for p, t in poses])
    x, y, th = propagate_many(*(arr[:, i] for i in range(6)), dt)  # type: ignore[misc]
    for i, (p, t) in enumerate(poses):
        one = propagate(p, t, dt)
        assert (x[i], y[i], th[i]) == pytest.approx((one.x_m, one.y_m, one.heading_rad), abs=1e-12)


@settings(deadline=None)
@given(vx=st.floats(-2, 2), vy=st.floats(-2, 2), th=st.floats(-10, 10))
def test_body_world_rotation_round_trip(vx: float, vy: float, th: float) -> None:
    wx, wy = body_to_world(np.array(vx), np.array(vy), np.array(th))
    bx, by = world_to_body(wx, wy, np.array(th))
    assert (float(bx), float(by)) == pytest.approx((vx, vy), abs=1e-12)
    assert math.hypot(float(wx), float(wy)) == pytest.approx(math.hypot(vx, vy), abs=1e-12)
    # Heading 90°: body forward is world +y.
    fx, fy = body_to_world(np.array(1.0), np.array(0.0), np.array(math.pi / 2))
    assert (float(fx), float(fy)) == pytest.approx((0.0, 1.0), abs=1e-15)


@pytest.mark.parametrize(
    ("angle", "wrapped"),
    [
        (0.0, 0.0),
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (2 * math.pi, 0.0),
        (-0.5, -0.5),
        (7.0, 7.0 - 2 * math.pi),
    ],
)
def test_wrap_angle(angle: float, wrapped: float) -> None:
    assert wrap_angle(angle) == pytest.approx(wrapped, abs=1e-12)


def test_tracking_error_eq5_eq6() -> None:
    # Eq. 5: E_xy = sqrt((x − WPx)² + (y − WPy)²) = sqrt(0.3² + 0.4²) = 0.5 m.
    # Eq. 6: E_θ = θ − WPθ, wrapped: 350° − 10° = 340° → −20°.
    e_xy, e_th = tracking_error(Pose2D(3.3, 0.4, math.radians(350)), Pose2D(3.0, 0.0, math.radians(10)))
    assert e_xy == pytest.approx(0.5)
    assert math.degrees(e_th) == pytest.approx(-20.0)


@settings(deadline=None)
@given(a=pose_st, pts=st.lists(st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)), min_size=1, max_size=9))
def test_compose_points_is_compose_for_each_point(a: Pose2D, pts: list[tuple[float, float]]) -> None:
    xs, ys = compose_points(a, np.array([p[0] for p in pts]), np.array([p[1] for p in pts]))
    for (x, y), cx, cy in zip(pts, xs, ys, strict=True):
        c = compose(a, Pose2D(x, y, 0.0))
        assert (float(cx), float(cy)) == (c.x_m, c.y_m)


def test_compose_inverse_known_values() -> None:
    # A quarter turn at (1, 2): the point 1 m ahead of it is (1, 3); its inverse maps (1, 2) home.
    a = Pose2D(1.0, 2.0, math.pi / 2)
    ahead = compose(a, Pose2D(1.0, 0.0, 0.0))
    assert (ahead.x_m, ahead.y_m, ahead.heading_rad) == pytest.approx((1.0, 3.0, math.pi / 2), abs=1e-15)
    inv = inverse(a)
    assert (inv.x_m, inv.y_m, inv.heading_rad) == pytest.approx((-2.0, 1.0, -math.pi / 2), abs=1e-15)
    home = compose(inv, Pose2D(1.0, 2.0, math.pi / 2))
    assert (home.x_m, home.y_m, home.heading_rad) == pytest.approx((0.0, 0.0, 0.0), abs=1e-15)
