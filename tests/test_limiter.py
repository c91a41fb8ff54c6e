"""The twist rate limiter used by jog and abort: speeding up ≤ accel, slowing down ≤ decel."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.planner.limiter import limit_twist
from omniball.planner.params import ATOM_GEN2, DofLimits, MotionParams
from omniball.planner.state import Twist2D

P = ATOM_GEN2
speeds = st.floats(-2.0, 2.0, allow_nan=False)
rates = st.floats(-5.0, 5.0, allow_nan=False)


@settings(deadline=None, max_examples=200)
@given(vx=speeds, vy=speeds, w=rates, tx=speeds, ty=speeds, tw=rates, dt=st.sampled_from([0.001, 0.01, 0.05]))
def test_one_step_respects_the_two_limits(
    vx: float, vy: float, w: float, tx: float, ty: float, tw: float, dt: float
) -> None:
    lin, ang = P.linear, P.angular
    cur = Twist2D(vx, vy, w)
    nxt = limit_twist(cur, Twist2D(tx, ty, tw), P, dt)
    tol = 1e-12
    # Speed may grow by at most accel·dt and shrink by at most decel·dt in one step; a step
    # that first slows then speeds up (through a turn or through zero) splits dt between the
    # two, so the velocity change is at most max(accel, decel)·dt.
    s0, s1 = math.hypot(vx, vy), math.hypot(nxt.vx_m_s, nxt.vy_m_s)
    assert s1 - s0 <= lin.accel * dt + tol
    assert s0 - s1 <= lin.decel * dt + tol
    assert math.hypot(nxt.vx_m_s - vx, nxt.vy_m_s - vy) <= max(lin.accel, lin.decel) * dt + tol
    if s0 <= lin.max_speed:
        assert s1 <= lin.max_speed + tol
    w0, w1 = abs(w), abs(nxt.wz_rad_s)
    assert w1 - w0 <= ang.accel * dt + tol
    assert w0 - w1 <= ang.decel * dt + tol
    assert abs(nxt.wz_rad_s - w) <= max(ang.accel, ang.decel) * dt + tol


def test_reversal_through_zero_slows_at_decel_then_speeds_at_accel() -> None:
    # 0.005 rad/s reversing to -1 rad/s with dt = 10 ms: 0.005/decel s to reach zero, the rest
    # of the step speeding up at accel (the case where one rate for the whole step was wrong).
    ang = P.angular
    nxt = limit_twist(Twist2D(0.0, 0.0, 0.005), Twist2D(0.0, 0.0, -1.0), P, 0.01)
    expected = -ang.accel * (0.01 - 0.005 / ang.decel)
    assert nxt.wz_rad_s == pytest.approx(expected, rel=1e-12)


def test_ramp_up_and_down_take_the_expected_times() -> None:
    # From rest to 0.5 m/s at 0.65 m/s² takes 0.769 s; back to rest at 0.95 m/s² takes 0.526 s.
    dt = 0.01
    cur = Twist2D(0.0, 0.0, 0.0)
    target = Twist2D(0.5, 0.0, 0.0)
    steps_up = 0
    while cur != target:
        cur = limit_twist(cur, target, P, dt)
        steps_up += 1
    assert steps_up == math.ceil(0.5 / 0.65 / dt)
    steps_down = 0
    while cur != Twist2D(0.0, 0.0, 0.0):
        cur = limit_twist(cur, Twist2D(0.0, 0.0, 0.0), P, dt)
        steps_down += 1
    assert steps_down == math.ceil(0.5 / 0.95 / dt)


def test_target_beyond_max_speed_is_clamped() -> None:
    slow = MotionParams(DofLimits(0.2, 10.0, 10.0), DofLimits(0.5, 10.0, 10.0))
    cur = Twist2D(0.0, 0.0, 0.0)
    for _ in range(100):
        cur = limit_twist(cur, Twist2D(3.0, 4.0, 9.0), slow, 0.01)
    assert math.hypot(cur.vx_m_s, cur.vy_m_s) == pytest.approx(0.2)
    assert cur.wz_rad_s == pytest.approx(0.5)


def test_reversing_rotation_slows_down_at_decel_first() -> None:
    cur = Twist2D(0.0, 0.0, 1.0)
    nxt = limit_twist(cur, Twist2D(0.0, 0.0, -1.0), P, 0.01)
    assert nxt.wz_rad_s == pytest.approx(1.0 - P.angular.decel * 0.01)
