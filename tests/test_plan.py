"""Whole plans (paper Table II, eq. 3): waypoints → sampled pose, twist and duty.

Stop-mode plans are checked per DOF along each segment (no overshoot, speed and acceleration
limits by the sign of a·v, time sync); blend-mode plans end on the last waypoint at rest.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.planner.errors import InvalidParameter
from omniball.planner.fastmath import MAX_ABS, sincos
from omniball.planner.geometry import preset
from omniball.planner.params import ATOM_GEN2, DofLimits, MotionParams
from omniball.planner.plan import MAX_SAMPLES, Plan, WaypointMode, build_segments, plan_path
from omniball.planner.profile import ProfileArrays, ProfileCase, solve_min_time
from omniball.planner.sampler import breakpoints, piece_table, state_at
from omniball.planner.single_move import single_move
from omniball.planner.waypoints import Waypoint, waypoints_from_json

ROOT = Path(__file__).resolve().parent.parent
DIAMOND = preset("diamond-4")
TOL = 1e-9


def load_example(name: str) -> tuple[Waypoint, ...]:
    return waypoints_from_json(json.loads((ROOT / "examples" / name).read_text()))


def wrap_pi(a: float) -> float:
    """(-π, π], a half turn counter-clockwise (the planner's shortest-way rule)."""
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if abs(w + math.pi) <= 1e-15 and a > 0 else w


# --- strategies ---------------------------------------------------------------------------------

step = st.one_of(st.just(0.0), st.floats(-2.0, 2.0))
turn = st.one_of(st.just(0.0), st.floats(-math.pi, math.pi))
moves_st = st.lists(st.tuples(step, step, turn), min_size=1, max_size=5)
params_st = st.builds(
    MotionParams,
    linear=st.builds(DofLimits, st.floats(0.2, 3.0), st.floats(0.2, 3.0), st.floats(0.2, 3.0)),
    angular=st.builds(DofLimits, st.floats(0.5, 4.0), st.floats(0.5, 4.0), st.floats(0.5, 4.0)),
)


def make_waypoints(moves: list[tuple[float, float, float]], heading0: float = 0.3) -> list[Waypoint]:
    wps = [Waypoint(0.0, 0.0, heading0)]
    for dx, dy, dth in moves:
        last = wps[-1]
        wps.append(Waypoint(last.x_m + dx, last.y_m + dy, last.heading_rad + dth))
    return wps


# --- checks -------------------------------------------------------------------------------------


def check_ends_on_target(plan: Plan, wps: list[Waypoint] | tuple[Waypoint, ...]) -> None:
    last = wps[-1]
    assert abs(plan.samples.x_m[-1] - last.x_m) <= TOL
    assert abs(plan.samples.y_m[-1] - last.y_m) <= TOL
    assert abs(wrap_pi(float(plan.samples.heading_rad[-1]) - last.heading_rad)) <= TOL
    for rate in (
        plan.samples.vx_m_s,
        plan.samples.vy_m_s,
        plan.samples.wz_rad_s,
        plan.samples.vx_world_m_s,
        plan.samples.vy_world_m_s,
    ):
        assert rate[-1] == 0.0
    assert plan.samples.t_s[-1] == plan.duration_s


def check_stop_plan_per_dof(plan: Plan, wps: list[Waypoint], params: MotionParams) -> None:
    """Every sample against its own segment: the linear DOF along the segment's line and the
    angular DOF along its turn; motion monotone, never past the target, within the limits."""
    xy = np.array([[w.x_m, w.y_m] for w in wps], dtype=np.float64)
    heading = [wps[0].heading_rad]
    dth = []
    for a, b in itertools.pairwise(wps):
        dth.append(wrap_pi(b.heading_rad - a.heading_rad))
        heading.append(heading[-1] + dth[-1])
    d = np.diff(xy, axis=0)
    length = np.hypot(d[:, 0], d[:, 1])
    u = np.divide(d, length[:, None], out=np.zeros_like(d), where=length[:, None] > 0)
    k = plan.samples.segment_index
    rx, ry = plan.samples.x_m - xy[k, 0], plan.samples.y_m - xy[k, 1]
    ux, uy = u[k, 0], u[k, 1]
    along = rx * ux + ry * uy
    across = rx * uy - ry * ux
    v_along = plan.samples.vx_world_m_s * ux + plan.samples.vy_world_m_s * uy
    a_along = plan.samples.ax_world_m_s2 * ux + plan.samples.ay_world_m_s2 * uy
    moving = length[k] > 0
    assert np.all(np.abs(across[moving]) <= TOL)
    assert np.all(np.hypot(rx, ry)[~moving] <= TOL)
    # World velocity is along the line, and the body twist is that velocity rotated.
    assert np.all(np.abs(plan.samples.vx_world_m_s * uy - plan.samples.vy_world_m_s * ux)[moving] <= TOL)
    assert np.allclose(
        np.hypot(plan.samples.vx_m_s, plan.samples.vy_m_s),
        np.hypot(plan.samples.vx_world_m_s, plan.samples.vy_world_m_s),
        atol=1e-12,
    )

    sg = np.sign(np.array(dth))[k]
    rot = sg * (plan.samples.heading_rad - np.array(heading)[k])
    w_along = sg * plan.samples.wz_rad_s
    al_along = sg * plan.samples.alpha_rad_s2
    for pos, vel, acc, total, lim in (
        (along, v_along, a_along, length[k], params.linear),
        (rot, w_along, al_along, np.abs(np.array(dth))[k], params.angular),
    ):
        assert np.all(pos >= -1e-12)
        assert np.all(pos <= total + TOL)
        assert np.all(vel >= -1e-12)
        assert np.all(vel <= lim.max_speed + TOL)
        speeding = (acc * vel > 0.0) | ((vel <= 1e-12) & (acc > 0.0))
        slowing = acc * vel < 0.0
        assert np.all(acc[speeding] <= lim.accel + TOL)
        assert np.all(-acc[slowing] <= lim.decel + TOL)
        same = k[1:] == k[:-1]
        dt = np.diff(plan.samples.t_s)[same]
        dpos, dv = np.diff(pos)[same], np.diff(vel)[same]
        assert np.all(dpos >= -1e-12)
        assert np.all(dv <= lim.accel * dt + 1e-12)
        assert np.all(dv >= -lim.decel * dt - 1e-12)
        # Samples integrate: a step is the trapezoid of its speeds up to the kink error
        # (a⁺ + a⁻)·Δt²/4 when a phase boundary falls between the two samples.
        trap = 0.5 * (vel[1:] + vel[:-1])[same] * dt
        assert np.all(np.abs(dpos - trap) <= (lim.accel + lim.decel) * dt * dt / 4.0 + 1e-12)


def check_samples_integrate(plan: Plan, params: MotionParams) -> None:
    """Every step of the pose is the trapezoid of the sampled rates, up to the kink error: the
    plan never jumps, whatever overlaps (blend) or phase boundaries fall between two samples."""
    dt = np.diff(plan.samples.t_s)
    for pos, rate, lim in (
        (plan.samples.x_m, plan.samples.vx_world_m_s, params.linear),
        (plan.samples.y_m, plan.samples.vy_world_m_s, params.linear),
        (plan.samples.heading_rad, plan.samples.wz_rad_s, params.angular),
    ):
        # Up to a few overlapping segments, each contributing kinks of at most a⁺ + a⁻.
        bound = 4.0 * (lim.accel + lim.decel) * dt * dt + 1e-12
        assert np.all(np.abs(np.diff(pos) - 0.5 * (rate[1:] + rate[:-1]) * dt) <= bound)


def check_time_sync(plan: Plan, params: MotionParams) -> None:
    tab = plan.table
    lin, ang = tab.linear, tab.angular
    both = lin.moving & ang.moving
    assert np.allclose(lin.duration[both], tab.duration_s[both], rtol=1e-9, atol=1e-12)
    assert np.allclose(ang.duration[both], tab.duration_s[both], rtol=1e-9, atol=1e-12)
    for p, lim in ((lin, params.linear), (ang, params.angular)):
        fast = solve_min_time(p.distance, 0 * p.distance, 0 * p.distance, lim.max_speed, lim.accel, lim.decel)
        assert np.all(p.v_peak <= fast.v_peak + 1e-12)
        assert np.all(p.duration >= fast.duration - 1e-12)


# --- properties ---------------------------------------------------------------------------------


@settings(deadline=None)
@given(moves=moves_st, params=params_st, dt=st.sampled_from([0.01, 0.005]))
def test_stop_plan_limits_no_overshoot_and_on_target(
    moves: list[tuple[float, float, float]], params: MotionParams, dt: float
) -> None:
    wps = make_waypoints(moves)
    plan = plan_path(wps, params, DIAMOND, dt, WaypointMode.STOP)
    check_stop_plan_per_dof(plan, wps, params)
    check_time_sync(plan, params)
    check_ends_on_target(plan, wps)
    assert np.all(np.abs(plan.samples.duty) <= 1.0)
    # Stop mode: every segment follows the previous one's end, at rest.
    assert np.allclose(plan.table.start_s[1:], (plan.table.start_s + plan.table.duration_s)[:-1])


@settings(deadline=None)
@given(moves=moves_st, params=params_st)
def test_blend_plan_ends_on_target_at_rest_and_is_not_longer(
    moves: list[tuple[float, float, float]], params: MotionParams
) -> None:
    wps = make_waypoints(moves)
    blend = plan_path(wps, params, DIAMOND, 0.01, WaypointMode.BLEND)
    stop = plan_path(wps, params, DIAMOND, 0.01, WaypointMode.STOP)
    check_ends_on_target(blend, wps)
    check_samples_integrate(blend, params)
    assert blend.duration_s <= stop.duration_s + 1e-12
    assert blend.samples.distance_m[-1] == pytest.approx(stop.samples.distance_m[-1], abs=TOL)
    assert blend.samples.angle_rad[-1] == pytest.approx(stop.samples.angle_rad[-1], abs=TOL)
    assert np.all(np.abs(blend.samples.duty) <= 1.0)


@settings(deadline=None)
@given(moves=moves_st, mode=st.sampled_from(list(WaypointMode)), dt=st.sampled_from([0.01, 0.0031]))
def test_sampled_plan_equals_exact_evaluation(
    moves: list[tuple[float, float, float]], mode: WaypointMode, dt: float
) -> None:
    # The sampler expands piecewise quadratics; the exact evaluator sums every live segment's
    # profile at each time. They must agree at every sample.
    wps = make_waypoints(moves)
    plan = plan_path(wps, ATOM_GEN2, DIAMOND, dt, mode)
    # Blend mode stops at corners that would break a limit; rebuild with the same choice.
    stop_at = None if mode is WaypointMode.STOP else ~plan.table.blended
    path = build_segments(np.array([[w.x_m, w.y_m, w.heading_rad] for w in wps]), ATOM_GEN2, mode, stop_at)
    exact = state_at(path, np.asarray(plan.samples.t_s))
    for mine, theirs in (
        (plan.samples.x_m, exact.get("x")),
        (plan.samples.y_m, exact.get("y")),
        (plan.samples.heading_rad, exact.get("th")),
        (plan.samples.vx_world_m_s, exact.get("vx")),
        (plan.samples.vy_world_m_s, exact.get("vy")),
        (plan.samples.wz_rad_s, exact.get("w")),
        (plan.samples.distance_m, exact.get("dist")),
        (plan.samples.angle_rad, exact.get("ang")),
    ):
        assert np.allclose(mine, theirs, rtol=0.0, atol=1e-10)
    # Accelerations jump at phase boundaries: compare away from them (a sample exactly on one
    # may fall either side by an ulp of τ).
    b = breakpoints(path)
    near = np.abs(np.asarray(plan.samples.t_s)[:, None] - b[None, :]).min(axis=1) < 1e-9
    for mine, name in (
        (plan.samples.ax_world_m_s2, "ax"),
        (plan.samples.ay_world_m_s2, "ay"),
        (plan.samples.alpha_rad_s2, "al"),
    ):
        assert np.allclose(mine[~near], exact.get(name)[~near], rtol=0.0, atol=1e-12)
    c, s = np.cos(exact.get("th")), np.sin(exact.get("th"))
    assert np.allclose(plan.samples.vx_m_s, c * exact.get("vx") + s * exact.get("vy"), atol=1e-10)
    assert np.allclose(plan.samples.vy_m_s, c * exact.get("vy") - s * exact.get("vx"), atol=1e-10)


@pytest.mark.parametrize("mode", list(WaypointMode))
def test_long_plan_has_no_accumulated_rounding(mode: WaypointMode) -> None:
    # 400 random moves: the samples stay within 1e-12 of the exact evaluation at every sample
    # (4e-14 measured; integrating the pieces instead drifted to 1.4e-11 here, 5e-10 at 1000).
    rng = np.random.default_rng(3)
    steps = rng.uniform(-0.3, 0.3, (400, 3))
    wps = make_waypoints([(float(a), float(b), float(c)) for a, b, c in steps])
    plan = plan_path(wps, ATOM_GEN2, DIAMOND, 0.01, mode)
    stop_at = None if mode is WaypointMode.STOP else ~plan.table.blended
    path = build_segments(np.array([[w.x_m, w.y_m, w.heading_rad] for w in wps]), ATOM_GEN2, mode, stop_at)
    exact = state_at(path, np.asarray(plan.samples.t_s))
    for mine, name in ((plan.samples.x_m, "x"), (plan.samples.y_m, "y"), (plan.samples.vx_world_m_s, "vx")):
        assert float(np.abs(mine - exact.get(name)).max()) <= 1e-12, name


@settings(deadline=None)
@given(move=st.tuples(step, step, turn), params=params_st, heading0=st.floats(-math.pi, math.pi))
def test_single_move_fast_path_equals_the_general_one(
    move: tuple[float, float, float], params: MotionParams, heading0: float
) -> None:
    # A 2-waypoint plan is built in plain floats (no fixed numpy cost); the general path must
    # give the same segment bit for bit and the same piece table to rounding.
    wps = make_waypoints([move], heading0)
    wp = np.array([[w.x_m, w.y_m, w.heading_rad] for w in wps])
    general = build_segments(wp, params, WaypointMode.STOP)
    fast, starts, state = single_move(wp, params)
    for name in ("wp", "u", "turn", "length", "angle", "cum_len", "cum_ang", "starts", "ends", "durations"):
        mine, theirs = getattr(fast, name), getattr(general, name)
        assert mine.shape == theirs.shape and np.array_equal(mine, theirs), name
    for dof in ("lin", "ang"):
        for f in dataclasses.fields(ProfileArrays):
            mine, theirs = getattr(getattr(fast, dof), f.name), getattr(getattr(general, dof), f.name)
            assert mine.shape == theirs.shape and np.array_equal(mine, theirs), (dof, f.name)
    g_starts, g_state = piece_table(general)
    assert np.array_equal(starts, g_starts)
    scale = np.maximum(1.0, np.abs(g_state).max(axis=1, keepdims=True))
    assert np.all(np.abs(state - g_state) <= 1e-14 * scale)
    assert np.array_equal(state[:, -1], g_state[:, -1])  # the end is exact in both


@settings(deadline=None)
@given(xs=st.lists(st.floats(-MAX_ABS, MAX_ABS), min_size=1, max_size=300))
def test_fast_sincos_matches_numpy(xs: list[float]) -> None:
    x = np.array([*xs, 0.0, -0.0, math.pi / 2, -math.pi, 3 * math.pi / 4, 1e-300, MAX_ABS])
    s, c = np.empty_like(x), np.empty_like(x)
    sincos(x, s, c)
    # Within one ulp of 1 (1.1e-16) of libm, everywhere in the supported range.
    assert np.all(np.abs(s - np.sin(x)) <= 2.3e-16)
    assert np.all(np.abs(c - np.cos(x)) <= 2.3e-16)
    big = np.array([2 * MAX_ABS, -1e12])
    sincos(big, s[:2], c[:2])
    assert np.array_equal(s[:2], np.sin(big)) and np.array_equal(c[:2], np.cos(big))


# --- tables: the paper's experiments ------------------------------------------------------------


def test_3m_line() -> None:
    # Case I (hand arithmetic in test_profile.test_3m_line_is_case_one): total 4.10548 s;
    # 411 grid samples 0 … 4.10 s plus the exact end; peak 1.143 m/s → duty 1.143·0.625 = 0.714.
    plan = plan_path(load_example("line_3m.json"), ATOM_GEN2, DIAMOND, 0.01)
    assert plan.duration_s == pytest.approx(4.1055, abs=1e-4)
    assert plan.sample_count == 412
    (seg,) = plan.segments
    assert seg.linear.case is ProfileCase.TRAPEZOID and seg.angular.case is ProfileCase.NONE
    assert seg.linear.t1_s == pytest.approx(1.143 / 0.65)
    assert seg.linear.waypoint_radius == pytest.approx(0.6876, abs=1e-4)
    assert plan.max_abs_duty == pytest.approx(1.143 * 0.625, rel=1e-12)
    assert not plan.samples.saturated.any()
    # Pure forward motion: the side balls (left, right) turn, front and rear do not.
    assert np.all(plan.samples.duty[:, [0, 2]] == 0.0)
    assert plan.samples.x_m[-1] == 3.0 and plan.samples.y_m[-1] == 0.0


def test_rotate_90() -> None:
    # Case II: peak 73.126 °/s, total 2.46149 s (test_profile.test_90_degree_rotation_is_case_two).
    plan = plan_path(load_example("rotate_90.json"), ATOM_GEN2, DIAMOND, 0.01)
    (seg,) = plan.segments
    assert seg.angular.case is ProfileCase.TRIANGLE and seg.linear.case is ProfileCase.NONE
    assert math.degrees(seg.angular.peak) == pytest.approx(73.13, abs=5e-3)
    assert plan.duration_s == pytest.approx(2.4615, abs=1e-4)
    assert float(plan.samples.heading_rad[-1]) == pytest.approx(math.pi / 2, abs=1e-12)
    assert np.all(plan.samples.x_m == 0.0) and np.all(plan.samples.y_m == 0.0)
    # A pure yaw drives all four balls by the same duty: ω·r·gain (r = 0.25 m, 0.625 per m/s).
    for i in range(4):
        assert np.allclose(
            plan.samples.duty[:, i], plan.samples.wz_rad_s * 0.25 * 0.625, rtol=0.0, atol=1e-15
        )
    assert plan.max_abs_duty <= seg.angular.peak * 0.25 * 0.625


def test_l_path_stop_and_blend() -> None:
    # Stop: 3 m (4.10548 s) + 90° (2.46149 s) + 3 m (4.10548 s) = 10.67245 s.
    # Blend: the turn starts when the first line starts slowing, t1 + t2 = 1.75846 + 1.14386
    # = 2.90232 s; the second line when the turn starts slowing, 2.90232 + 1.66879 = 4.57112 s;
    # it ends 4.10548 s later at 8.67660 s — shorter by t3(line) + t3(turn) = 1.20316 + 0.79270.
    wps = load_example("l_path_3x3.json")
    stop = plan_path(wps, ATOM_GEN2, DIAMOND, 0.01, WaypointMode.STOP)
    blend = plan_path(wps, ATOM_GEN2, DIAMOND, 0.01, WaypointMode.BLEND)
    assert stop.duration_s == pytest.approx(10.6725, abs=1e-4)
    assert blend.duration_s == pytest.approx(8.6766, abs=1e-4)
    assert blend.table.start_s.tolist() == pytest.approx([0.0, 2.9023, 4.5711], abs=1e-4)
    assert stop.duration_s - blend.duration_s == pytest.approx(1.143 / 0.95 + 0.79270, abs=1e-4)
    assert [s.linear.case for s in stop.segments] == [ProfileCase.TRAPEZOID, ProfileCase.NONE] * 1 + [
        ProfileCase.TRAPEZOID
    ]
    assert stop.segments[1].angular.case is ProfileCase.TRIANGLE
    for plan in (stop, blend):
        check_ends_on_target(plan, wps)
        assert (plan.samples.x_m[-1], plan.samples.y_m[-1]) == pytest.approx((3.0, 3.0), abs=1e-12)
        assert float(plan.samples.heading_rad[-1]) == pytest.approx(math.pi / 2, abs=1e-12)
    check_stop_plan_per_dof(stop, list(wps), ATOM_GEN2)


def test_tiny_move_and_zero_move() -> None:
    tiny = plan_path([Waypoint(0, 0, 0), Waypoint(0.001, 0, 0)], ATOM_GEN2, DIAMOND, 0.01)
    assert tiny.duration_s == pytest.approx(0.071987, abs=1e-6)
    assert tiny.sample_count == 9 and tiny.samples.x_m[-1] == 0.001
    same = plan_path([Waypoint(1, 2, 0.5), Waypoint(1, 2, 0.5)], ATOM_GEN2, DIAMOND, 0.01)
    assert same.duration_s == 0.0 and same.sample_count == 1
    assert (same.samples.x_m[0], same.samples.y_m[0], same.samples.heading_rad[0]) == (1.0, 2.0, 0.5)
    assert same.segments[0].linear.case is ProfileCase.NONE


def test_blend_short_segment_inside_a_longer_deceleration() -> None:
    # 1 rad turn (decelerating for 0.79 s at the end), then a 2.5e-8 rad turn that starts and
    # ends inside that deceleration, then a repeated waypoint. The first turn must still be
    # completed smoothly, not dropped when the short one ends (a bug hypothesis found).
    wps = make_waypoints([(0.0, 0.0, 1.0), (0.0, 0.0, 2.5050760253406863e-08), (0.0, 0.0, 0.0)])
    plan = plan_path(wps, ATOM_GEN2, DIAMOND, 0.01, WaypointMode.BLEND)
    check_ends_on_target(plan, wps)
    check_samples_integrate(plan, ATOM_GEN2)
    assert np.all(np.diff(plan.samples.heading_rad) >= -1e-12)
    assert np.all(np.abs(plan.samples.wz_rad_s) <= ATOM_GEN2.angular.max_speed + 1e-9)
    # The exact evaluator at times none of which falls inside the short segment: the first
    # turn's remaining motion is still there (it used to stop looking at the short segment).
    path = build_segments(
        np.array([[w.x_m, w.y_m, w.heading_rad] for w in wps]), ATOM_GEN2, WaypointMode.BLEND
    )
    ts = np.array([1.34, 1.5, 1.9])
    assert np.all(ts > path.ends[1]) and np.all(ts < path.ends[0])
    exact = state_at(path, ts)
    assert np.all(exact.get("w") > 0.0)
    assert np.all(exact.get("th") < wps[-1].heading_rad - 1e-3)


def test_duplicate_waypoint_inside_path() -> None:
    wps = [Waypoint(0, 0, 0), Waypoint(1, 0, 0), Waypoint(1, 0, 0), Waypoint(1, 1, 0)]
    for mode in WaypointMode:
        plan = plan_path(wps, ATOM_GEN2, DIAMOND, 0.01, mode)
        check_ends_on_target(plan, wps)
    check_stop_plan_per_dof(plan_path(wps, ATOM_GEN2, DIAMOND, 0.01), wps, ATOM_GEN2)


def test_half_turn_goes_counter_clockwise() -> None:
    plan = plan_path([Waypoint(0, 0, 0), Waypoint(0, 0, math.pi)], ATOM_GEN2, DIAMOND, 0.01)
    assert np.all(plan.samples.wz_rad_s >= 0.0) and float(plan.samples.heading_rad[-1]) == pytest.approx(
        math.pi
    )


def test_plan_arrays_are_read_only() -> None:
    plan = plan_path(load_example("line_3m.json"), ATOM_GEN2, DIAMOND, 0.01)
    with pytest.raises(ValueError):
        plan.samples.x_m[0] = 1.0
    with pytest.raises(ValueError):
        plan.samples.duty[0, 0] = 1.0


# --- validation ---------------------------------------------------------------------------------

LINE = [Waypoint(0, 0, 0), Waypoint(1, 0, 0)]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"waypoints": LINE[:1]}, "waypoints"),
        ({"waypoints": [Waypoint(0, 0, 0), Waypoint(math.nan, 0, 0)]}, "waypoints[1].x_m"),
        ({"waypoints": [Waypoint(0, math.inf, 0), Waypoint(1, 0, 0)]}, "waypoints[0].y_m"),
        ({"waypoints": [Waypoint(0, 0, 0), Waypoint(1, 0, -math.inf)]}, "waypoints[1].heading_rad"),
        ({"dt_s": 0.0}, "dt_s"),
        ({"dt_s": -0.01}, "dt_s"),
        ({"dt_s": math.nan}, "dt_s"),
        ({"dt_s": 2.0}, "dt_s"),
        ({"dt_s": True}, "dt_s"),
        ({"mode": "drift"}, "mode"),
    ],
)
def test_plan_path_rejects_bad_input(kwargs: dict[str, object], field: str) -> None:
    args: dict[str, object] = {"waypoints": LINE, "params": ATOM_GEN2, "geometry": DIAMOND, **kwargs}
    with pytest.raises(InvalidParameter) as exc:
        plan_path(**args)  # type: ignore[arg-type]
    assert exc.value.field == field


def test_plan_path_refuses_too_many_samples() -> None:
    # Slow limits: 1e4 m at 1e-3 m/s takes 1e7 s → 1e11 samples at 0.1 ms.
    slow = MotionParams(DofLimits(1e-3, 1.0, 1.0), ATOM_GEN2.angular)
    with pytest.raises(InvalidParameter) as exc:
        plan_path([Waypoint(0, 0, 0), Waypoint(1e4, 0, 0)], slow, DIAMOND, 1e-4)
    assert exc.value.field == "dt_s" and str(MAX_SAMPLES) in exc.value.rule
    # Limits so small that the duration overflows to infinity: refused the same way.
    tiny = MotionParams(DofLimits(5e-324, 1.0, 1.0), ATOM_GEN2.angular)
    with pytest.raises(InvalidParameter):
        plan_path([Waypoint(0, 0, 0), Waypoint(1e4, 0, 0)], tiny, DIAMOND, 0.01)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({}, "waypoints"),
        ({"waypoints": "abc"}, "waypoints"),
        ({"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}]}, "waypoints"),
        (
            {"waypoints": [{"x_m": 0, "y_m": 0}, {"x_m": 1, "y_m": 0, "heading_deg": 0}]},
            "waypoints[0].heading_deg",
        ),
        ({"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}, 7]}, "waypoints[1]"),
        ({"waypoints": [{"x_m": 0, "y_m": True, "heading_deg": 0}] * 2}, "waypoints[0].y_m"),
        (
            {"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}, {"x_m": 1e5, "y_m": 0, "heading_deg": 0}]},
            "waypoints[1].x_m",
        ),
    ],
)
def test_waypoints_from_json_names_field(data: object, field: str) -> None:
    with pytest.raises(InvalidParameter) as exc:
        waypoints_from_json(data)
    assert exc.value.field == field


def test_waypoints_json_is_degrees() -> None:
    (a, b) = waypoints_from_json(
        [{"x_m": 1, "y_m": 2, "heading_deg": 90}, {"x_m": 0, "y_m": 0, "heading_deg": -45}]
    )
    assert a == Waypoint(1.0, 2.0, math.pi / 2)
    assert b.heading_rad == pytest.approx(-math.pi / 4)
    assert a.to_json() == {"x_m": 1.0, "y_m": 2.0, "heading_deg": 90.0}


@settings(deadline=None)
@given(moves=moves_st, params=params_st)
def test_blend_plan_stays_within_every_limit(
    moves: list[tuple[float, float, float]], params: MotionParams
) -> None:
    # Overlapping segments add accelerations; corners where the sum would exceed a limit must
    # become stops. Checked on the sampled arrays, independently of the planner's own check.
    wps = make_waypoints(moves)
    plan = plan_path(wps, params, DIAMOND, 0.005, WaypointMode.BLEND)
    lin, ang = params.linear, params.angular
    assert np.all(
        np.hypot(plan.samples.vx_world_m_s, plan.samples.vy_world_m_s) <= lin.max_speed * (1 + 1e-9) + 1e-9
    )
    assert np.all(np.abs(plan.samples.wz_rad_s) <= ang.max_speed * (1 + 1e-9) + 1e-9)
    assert np.all(
        np.hypot(plan.samples.ax_world_m_s2, plan.samples.ay_world_m_s2)
        <= max(lin.accel, lin.decel) * (1 + 1e-9) + 1e-9
    )
    assert np.all(np.abs(plan.samples.alpha_rad_s2) <= max(ang.accel, ang.decel) * (1 + 1e-9) + 1e-9)
    dt = np.diff(plan.samples.t_s)
    dv = np.hypot(np.diff(plan.samples.vx_world_m_s), np.diff(plan.samples.vy_world_m_s))
    assert np.all(dv <= max(lin.accel, lin.decel) * dt * (1 + 1e-9) + 1e-9)
    check_ends_on_target(plan, wps)


def test_blend_stops_at_a_right_angle_and_blends_collinear_waypoints() -> None:
    # At 90° the decel of one leg plus the accel of the next is sqrt(0.65² + 0.95²) = 1.15 m/s²,
    # over both limits: the corner must be a stop. Collinear legs add 0.95 - 0.65 < 0.65: blend.
    corner = plan_path(make_waypoints([(3.0, 0.0, 0.0), (0.0, 3.0, 0.0)]), ATOM_GEN2, DIAMOND, 0.01, "blend")
    assert corner.table.blended.tolist() == [False, False]
    line = plan_path(make_waypoints([(1.0, 0.0, 0.0)] * 3), ATOM_GEN2, DIAMOND, 0.01, WaypointMode.BLEND)
    assert line.table.blended.tolist() == [True, True, False]
    stop = plan_path(make_waypoints([(1.0, 0.0, 0.0)] * 3), ATOM_GEN2, DIAMOND, 0.01, WaypointMode.STOP)
    assert line.duration_s < stop.duration_s - 1.0
