"""Closed-loop tracking: the PI law with feedforward (``omniball.planner.tracking``) and its execution on
the simulated robot (``omniball.server.lab.virtual_clock``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.drivers.sim.lockstep import LockstepLink
from omniball.drivers.sim.truth import CameraSpec, TruthParams, truth_preset
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import preset
from omniball.planner.params import ATOM_GEN2, DofLimits, MotionParams
from omniball.planner.plan import plan_path
from omniball.planner.state import Pose2D, Twist2D, propagate
from omniball.planner.tracking import (
    MAX_INTEGRAL_M_S,
    Reference,
    TrackerState,
    TrackingGains,
    TrackingOutput,
    predict_pose,
    reference_at,
    track_step,
)
from omniball.server.lab.experiments import EXPERIMENTS
from omniball.server.lab.robot_model import CLOSED_LOOP_HEADROOM, derated
from omniball.server.lab.virtual_clock import ClosedLoopResult, execute_closed_loop

GEO = preset("diamond-4")
REST = Reference(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_gains_json_round_trip_and_validation() -> None:
    g = TrackingGains(1.5, 0.25, 3.0, 0.5)
    assert TrackingGains.from_json(g.to_json()) == g
    assert set(g.to_json()) == {"kp_lin_1_s", "ki_lin_1_s2", "kp_ang_1_s", "ki_ang_1_s2"}
    with pytest.raises(InvalidParameter, match=r"tracking\.kd_lin"):
        TrackingGains.from_json({**g.to_json(), "kd_lin": 1.0})
    with pytest.raises(InvalidParameter, match=r"tracking\.ki_ang_1_s2.*required"):
        TrackingGains.from_json({"kp_lin_1_s": 1.0, "ki_lin_1_s2": 0.0, "kp_ang_1_s": 1.0})
    with pytest.raises(InvalidParameter, match=r"tracking\.kp_lin_1_s"):
        TrackingGains(kp_lin_1_s=-1.0)
    with pytest.raises(InvalidParameter, match=r"tracking\.kp_ang_1_s"):
        TrackingGains(kp_ang_1_s=math.nan)


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
    st.floats(-2.0, 2.0),
    st.floats(0.0, 0.3),
    st.floats(-3.0, 3.0),
)
def test_prediction_carries_the_pose_forward_with_the_commands(
    vx: float, vy: float, wz: float, age: float, heading: float
) -> None:
    # A steady command for the last 0.5 s: the pose measured ``age`` ago moves on by exactly it.
    history = tuple((t, vx, vy, wz) for t in np.arange(0.0, 0.5, 0.01).tolist())
    measured = Pose2D(1.0, -2.0, heading)
    got = predict_pose(measured, 0.5 - age, history, 0.5)
    want = propagate(measured, Twist2D(vx, vy, wz), age)
    assert got.x_m == pytest.approx(want.x_m, abs=1e-9)
    assert got.y_m == pytest.approx(want.y_m, abs=1e-9)
    assert got.heading_rad == pytest.approx(want.heading_rad, abs=1e-9)
    # A source stamping late by 50 ms: the same as a measurement 50 ms older.
    late = predict_pose(measured, 0.5 - age + 0.05, history, 0.5, latency_s=0.05)
    assert late.x_m == pytest.approx(got.x_m, abs=1e-9)


def _step(
    state: TrackerState,
    ref: Reference,
    measured: Pose2D,
    gains: TrackingGains,
    limits: MotionParams = ATOM_GEN2,
) -> tuple[TrackerState, TrackingOutput]:
    return track_step(
        state, now_s=1.0, dt_s=0.01, reference=ref, feedforward=ref, measured=measured, measured_t_s=1.0,
        gains=gains, limits=limits, geometry=GEO,
    )  # fmt: skip


def test_the_world_error_is_fed_back_in_the_body_frame() -> None:
    # The robot faces +y and is 10 cm short of the reference along +y: straight ahead for it.
    state = TrackerState(command=Twist2D(0.0, 0.0, 0.0))
    ref = Reference(0.0, 0.1, math.pi / 2, 0.0, 0.0, 0.0)
    _, out = _step(state, ref, Pose2D(0.0, 0.0, math.pi / 2), TrackingGains(2.0, 0.0, 2.0, 0.0))
    assert out.error_body == pytest.approx((0.1, 0.0, 0.0), abs=1e-12)
    twist = out.twist
    assert twist.vx_m_s > 0.0 and abs(twist.vy_m_s) < 1e-12 and abs(twist.wz_rad_s) < 1e-12
    # ... limited to one step of acceleration from rest.
    assert twist.vx_m_s == pytest.approx(ATOM_GEN2.linear.accel * 0.01)


def test_on_track_the_command_is_the_feedforward() -> None:
    ff = Reference(1.0, 2.0, 0.3, 0.5 * math.cos(0.3), 0.5 * math.sin(0.3), 0.2)
    state = TrackerState(command=Twist2D(0.5, 0.0, 0.2))
    _, out = _step(state, ff, Pose2D(1.0, 2.0, 0.3), TrackingGains())
    assert (out.twist.vx_m_s, out.twist.vy_m_s, out.twist.wz_rad_s) == pytest.approx(
        (0.5, 0.0, 0.2), abs=1e-12
    )


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-2.0, 2.0),
    st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0),
)  # fmt: skip
def test_the_command_respects_accel_and_decel(
    vx: float, vy: float, wz: float, ex: float, ey: float, eth: float
) -> None:
    lim = ATOM_GEN2
    state = TrackerState(command=Twist2D(vx, vy, wz))
    _, out = _step(
        state, Reference(ex, ey, eth, 0.0, 0.0, 0.0), Pose2D(0.0, 0.0, 0.0), TrackingGains(4, 1, 4, 1)
    )
    tw = out.twist
    dv = math.hypot(tw.vx_m_s - vx, tw.vy_m_s - vy)
    assert dv <= max(lim.linear.accel, lim.linear.decel) * 0.01 + 1e-9
    assert abs(tw.wz_rad_s - wz) <= max(lim.angular.accel, lim.angular.decel) * 0.01 + 1e-9
    assert math.hypot(tw.vx_m_s, tw.vy_m_s) <= max(lim.linear.max_speed, math.hypot(vx, vy)) + 1e-9
    assert all(abs(d) <= 1.0 for d in out.duty)


def test_anti_windup_holds_the_integral_while_the_command_is_cut() -> None:
    slow = MotionParams(DofLimits(0.05, 0.65, 0.95), ATOM_GEN2.angular)
    gains = TrackingGains(1.0, 1.0, 1.0, 1.0)
    state = TrackerState(command=Twist2D(0.05, 0.0, 0.0))
    far = Reference(5.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for _ in range(500):  # 5 s of a 5 m error the robot can only approach at 5 cm/s
        state, out = _step(state, far, Pose2D(0.0, 0.0, 0.0), gains, slow)
        assert out.limited
    assert state.integral_x == 0.0
    # Without the cut, the same error integrates (up to the clamp).
    free = TrackerState(command=Twist2D(0.01, 0.0, 0.0))
    for _ in range(100):
        free, _ = _step(free, Reference(0.01, 0.0, 0.0, 0.0, 0.0, 0.0), Pose2D(0.0, 0.0, 0.0), gains)
    assert free.integral_x == pytest.approx(0.01, rel=1e-6)
    assert gains.ki_lin_1_s2 * free.integral_x <= MAX_INTEGRAL_M_S


def test_a_stale_measurement_is_not_fed_back() -> None:
    state = TrackerState(command=Twist2D(0.0, 0.0, 0.0), integral_x=0.02)
    ref = Reference(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    state2, out = track_step(
        state, now_s=5.0, dt_s=0.01, reference=ref, feedforward=REST, measured=Pose2D(0.0, 0.0, 0.0),
        measured_t_s=1.0, gains=TrackingGains(), limits=ATOM_GEN2, geometry=GEO,
    )  # fmt: skip
    assert out.predicted is None and state2.integral_x == 0.02
    assert out.twist.vx_m_s == pytest.approx(min(0.5 * 0.02, ATOM_GEN2.linear.accel * 0.01))


def test_reference_after_the_end_is_the_last_waypoint_at_rest() -> None:
    plan = plan_path(EXPERIMENTS["line3m"], ATOM_GEN2, GEO, 0.01)
    end = reference_at(plan, plan.duration_s + 1.0)
    assert (end.x_m, end.y_m, end.vx_world_m_s) == (3.0, 0.0, 0.0)
    mid = reference_at(plan, 2.0)
    assert mid.x_m == pytest.approx(float(np.interp(2.0, plan.samples.t_s, plan.samples.x_m)))
    assert mid.vx_world_m_s == pytest.approx(ATOM_GEN2.linear.max_speed)


def _closed(name: str, truth: TruthParams, seed: int, *, compensate: bool = True) -> ClosedLoopResult:
    plan = plan_path(EXPERIMENTS[name], derated(ATOM_GEN2, CLOSED_LOOP_HEADROOM), GEO, 0.01)
    return execute_closed_loop(
        plan,
        LockstepLink(truth, seed=seed),
        limits=ATOM_GEN2,
        compensate_latency=compensate,
    )


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_closed_loop_reaches_2_cm_and_1_degree_with_factory_parameters(name: str) -> None:
    # The atom robot (gains 7 % off, slower accel, deadbands, 3 % slip, camera 50 ms late)
    # while the planner still assumes the paper's values: feedback makes up for all of it.
    for seed in (0, 1):
        res = _closed(name, truth_preset("atom"), seed)
        ex = res.execution
        assert ex.final_position_error_m <= 0.02
        assert abs(ex.final_heading_error_deg) <= 1.0
        assert ex.true_final_position_error_m <= 0.02


def test_latency_compensation_keeps_a_late_camera_from_oscillating() -> None:
    # 150 ms from capture to delivery: fed back as current, the loop rings in the final hold;
    # carried forward with the commands, it settles.
    late = dataclasses.replace(truth_preset("atom"), camera=CameraSpec(30.0, 0.15, 0.005, 0.5))
    results = {c: _closed("line3m", late, 3, compensate=c) for c in (True, False)}
    ringing = {}
    for c, res in results.items():
        log = res.log
        hold = log.t_cmd_s > res.execution.duration_s + 0.2
        ringing[c] = float(np.sqrt(np.mean(log.cmd_vx_m_s[hold] ** 2)))
    assert results[True].execution.final_position_error_m <= 0.02
    assert ringing[True] < 0.03
    assert ringing[False] > 3 * ringing[True]
