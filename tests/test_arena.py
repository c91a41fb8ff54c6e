"""omniball.planner.arena: the path checks and the velocity bound law at the walls (Hypothesis)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.planner.arena import Arena, OutsideArena, bound_twist, robot_radius_m
from omniball.planner.geometry import preset
from omniball.planner.params import ATOM_GEN2
from omniball.planner.plan import WaypointMode, plan_path
from omniball.planner.state import Pose2D, Twist2D, propagate
from omniball.planner.waypoints import Waypoint

ARENA = Arena(10.0)
R = 0.25
LIM = ARENA.centre_limit_m(R)
DECEL = ATOM_GEN2.linear.decel
DT = 0.01


def test_robot_radius_is_the_farthest_ball() -> None:
    assert robot_radius_m(preset("diamond-4")) == pytest.approx(0.25)
    assert robot_radius_m(preset("triangle-3")) == pytest.approx(0.22)


def test_arena_refuses_a_non_positive_size() -> None:
    with pytest.raises(ValueError, match="arena_half_size_m"):
        Arena(0.0)
    with pytest.raises(ValueError, match="arena_half_size_m"):
        Arena(math.nan)


def test_first_outside_is_vectorised_and_counts_nan_and_the_radius() -> None:
    x = np.array([0.0, 9.75, 9.76, 20.0])
    y = np.zeros(4)
    assert ARENA.first_outside(x, y, R) == 2
    assert ARENA.first_outside(x[:2], y[:2], R) is None
    assert ARENA.first_outside(np.array([0.0, math.nan]), np.zeros(2), R) == 1
    assert ARENA.first_outside(np.array([0.0]), np.array([-9.8]), R) == 0


def test_the_first_waypoint_outside_is_named() -> None:
    wps = [Waypoint(0, 0, 0), Waypoint(3, 0, 0), Waypoint(100, 0, 0), Waypoint(200, 0, 0)]
    with pytest.raises(OutsideArena) as info:
        ARENA.check_waypoints(wps, R)
    assert info.value.field == "waypoints[2]"
    assert str(info.value) == (
        "waypoint 2 (100.00, 0.00) m is outside the arena (±10 m less the robot's 0.25 m radius)"
    )


def test_a_plan_is_checked_sample_by_sample_and_names_the_lead_in_pose() -> None:
    g = preset("diamond-4")
    plan = plan_path([Waypoint(0, 0, 0), Waypoint(9.75, 0, 0)], ATOM_GEN2, g, DT)
    ARENA.check_plan(plan)  # on the boundary is inside
    small = Arena(5.0)
    with pytest.raises(OutsideArena, match=r"^waypoint 1 \(9\.75, 0\.00\) m is outside the arena \(±5 m"):
        small.check_plan(plan)
    with pytest.raises(OutsideArena, match=r"^the robot's measured pose \(0\.00, 0\.00\) m is outside"):
        Arena(0.2).check_plan(plan, lead_in=True)
    # Samples alone: the first one past 4.75 m is named with its time.
    with pytest.raises(OutsideArena) as info:
        small.check_samples(plan.samples.t_s, plan.samples.x_m, plan.samples.y_m, R, "the run")
    value = info.value.value
    assert isinstance(value, tuple)
    t, x = float(value[0]), float(value[1])
    k = int(np.argmax(plan.samples.x_m > 4.75 + 1e-9))
    assert (t, x) == (plan.samples.t_s[k], plan.samples.x_m[k])
    assert str(info.value).startswith(f"the run: sample at t = {t:.2f} s ({x:.2f}, 0.00) m is outside")


def test_a_blended_corner_is_checked_on_its_samples() -> None:
    g = preset("diamond-4")
    wps = [Waypoint(0, 0, 0), Waypoint(9.0, 0, 0), Waypoint(9.0, 3.0, 0)]
    plan = plan_path(wps, ATOM_GEN2, g, DT, WaypointMode.BLEND)
    lim = max(float(np.abs(plan.samples.x_m).max()), float(np.abs(plan.samples.y_m).max()))
    Arena(lim + R).check_plan(plan)
    with pytest.raises(OutsideArena):
        Arena(lim + R - 1e-3).check_plan(plan)


# -- the bound law -------------------------------------------------------------------------------

coord = st.floats(-LIM, LIM, allow_nan=False)
heading = st.floats(-math.pi, math.pi, allow_nan=False)
speed = st.floats(-2.0, 2.0, allow_nan=False)
yaw = st.floats(-3.0, 3.0, allow_nan=False)


def _world(pose: Pose2D, t: Twist2D) -> tuple[float, float]:
    c, s = math.cos(pose.heading_rad), math.sin(pose.heading_rad)
    return c * t.vx_m_s - s * t.vy_m_s, s * t.vx_m_s + c * t.vy_m_s


@settings(max_examples=300)
@given(coord, coord, heading, speed, speed, yaw, st.sampled_from([0.0, DT]))
def test_the_bound_never_increases_speed_and_keeps_the_yaw_rate(
    x: float, y: float, th: float, vx: float, vy: float, wz: float, dt: float
) -> None:
    t = Twist2D(vx, vy, wz)
    b = bound_twist(Pose2D(x, y, th), t, ARENA, R, DECEL, dt)
    assert math.hypot(b.vx_m_s, b.vy_m_s) <= math.hypot(vx, vy) + 1e-12
    assert b.wz_rad_s == wz


@settings(max_examples=300)
@given(st.sampled_from(["+x", "-x", "+y", "-y"]), coord, heading, speed, speed)
def test_at_the_boundary_the_bound_never_points_outward(
    wall: str, along: float, th: float, vx: float, vy: float
) -> None:
    sign = 1.0 if wall[0] == "+" else -1.0
    pose = Pose2D(sign * LIM, along, th) if wall[1] == "x" else Pose2D(along, sign * LIM, th)
    b = bound_twist(pose, Twist2D(vx, vy, 0.0), ARENA, R, DECEL)
    wx, wy = _world(pose, b)
    outward = sign * (wx if wall[1] == "x" else wy)
    assert outward <= 1e-12


def test_motion_away_from_or_along_a_wall_is_untouched() -> None:
    pose = Pose2D(LIM - 0.01, 0.0, 0.0)
    for t in (Twist2D(-1.0, 0.0, 0.0), Twist2D(0.0, 1.0, 0.5), Twist2D(0.0, -1.0, 0.0)):
        assert bound_twist(pose, t, ARENA, R, DECEL, DT) is t
    far = Pose2D(0.0, 0.0, 1.0)
    t = Twist2D(1.0, 0.3, 0.0)
    assert bound_twist(far, t, ARENA, R, DECEL, DT) is t  # 9.75 m of room: nothing to do
    toward = bound_twist(pose, Twist2D(1.0, 0.0, 0.0), ARENA, R, DECEL, DT)
    assert 0.0 < toward.vx_m_s < 0.14  # √(2·0.95·0.01) ≈ 0.138 m/s


@settings(max_examples=60, deadline=None)
@given(
    coord, coord, heading, st.floats(0.0, 2 * math.pi), st.floats(0.0, 2.0), yaw, st.sampled_from([0.0, 0.2])
)
def test_from_any_start_inside_it_stops_within_the_boundary_at_the_decel_limit(
    x: float, y: float, th: float, direction: float, v: float, wz: float, reaction: float
) -> None:
    """Hold a target twist (any direction, up to 2 m/s, any yaw rate) through the bound each
    period: the robot (state.propagate) never leaves the boundary."""
    pose = Pose2D(x, y, th)
    body = Twist2D(v * math.cos(direction), v * math.sin(direction), wz)
    for _ in range(1500):
        cmd = bound_twist(pose, body, ARENA, R, DECEL, DT, reaction)
        assert math.hypot(cmd.vx_m_s, cmd.vy_m_s) <= v + 1e-12
        pose = propagate(pose, cmd, DT)
        assert abs(pose.x_m) <= LIM + 1e-9 and abs(pose.y_m) <= LIM + 1e-9, pose


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 2 * LIM), st.floats(0.0, 3.0), st.sampled_from([0.0, 0.2]))
def test_straight_at_a_wall_the_bound_decelerates_at_most_at_decel(
    room: float, v0: float, reaction: float
) -> None:
    pose = Pose2D(LIM - room, 0.0, 0.0)
    target = Twist2D(v0, 0.0, 0.0)
    prev = bound_twist(pose, target, ARENA, R, DECEL, DT, reaction).vx_m_s
    for _ in range(int(30.0 / DT)):
        cmd = bound_twist(pose, target, ARENA, R, DECEL, DT, reaction)
        assert prev - cmd.vx_m_s <= 2.0 * DECEL * DT + 1e-12
        if cmd.vx_m_s > DECEL * DT:
            assert prev - cmd.vx_m_s <= DECEL * DT + 1e-9
        prev = cmd.vx_m_s
        pose = propagate(pose, cmd, DT)
        assert pose.x_m <= LIM + 1e-12
    if v0 >= 0.5:
        assert pose.x_m >= LIM - 1e-3  # it got there, and stopped on the boundary


# -- the plan caps ---------------------------------------------------------------------------------


def test_plan_caps_refuse_from_the_closed_form_duration_before_sampling() -> None:
    import dataclasses
    import tracemalloc

    from omniball.planner.errors import InvalidParameter

    tiny = dataclasses.replace(ATOM_GEN2, linear=dataclasses.replace(ATOM_GEN2.linear, accel=1e-9))
    line = [Waypoint(0, 0, 0), Waypoint(3, 0, 0)]
    g = preset("diamond-4")
    tracemalloc.start()
    try:
        with pytest.raises(InvalidParameter) as info:
            plan_path(line, tiny, g, DT, max_duration_s=300.0)
        assert info.value.field == "duration_s"
        assert "the plan lasts 77459.7 s, longer than 300 s" in str(info.value)
        with pytest.raises(InvalidParameter) as info:
            plan_path(line, ATOM_GEN2, g, 0.001, max_samples=1000)  # 4.1 s at 1 ms: 4107 samples
        assert info.value.field == "dt_s" and "more than 1000 samples" in str(info.value)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000  # bytes: no sample array was allocated (7.7 M samples would be GBs)
    ok = plan_path(line, ATOM_GEN2, g, 0.001, max_samples=5000, max_duration_s=4.2)
    assert ok.sample_count <= 5000
