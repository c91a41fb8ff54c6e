"""What the control loop streams per run (server.control.sources) and the pose algebra and log
analysis of the live executor: pure, no hardware."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from omniball.drivers.pose_source import PoseSample
from omniball.planner.calibrate import Dof
from omniball.planner.calibrate_update import probe_schedule
from omniball.planner.geometry import preset
from omniball.planner.params import ATOM_GEN2
from omniball.planner.plan import WaypointMode, plan_path
from omniball.planner.state import Pose2D, Twist2D, compose, inverse, wrap_angle
from omniball.planner.tracking import TrackingGains
from omniball.planner.waypoints import Waypoint
from omniball.server.control.sources import (
    CLOSED_LOOP_HOLD_S,
    OPEN_LOOP_HOLD_S,
    PlanRun,
    ScheduleRun,
    SpecMismatch,
    Tracking,
    make_source,
)
from omniball.server.lab.executors import ExecutorError
from omniball.server.lab.live_executor import final_pose
from omniball.server.lab.stream_log import StreamLog

GEO = preset("diamond-4")
LINE = plan_path((Waypoint(0.0, 0.0, 0.0), Waypoint(1.0, 0.0, 0.0)), ATOM_GEN2, GEO, 0.01, WaypointMode.STOP)
DT = 0.01


def test_open_loop_source_commands_the_plan_at_the_end_of_each_period() -> None:
    src = make_source(PlanRun(LINE), 4)
    assert src.hold_s == OPEN_LOOP_HOLD_S and src.duration_s == LINE.duration_s
    for k in (0, 7, 50, 120):
        step = src.step(k * DT, DT, None, 0.0)
        j = k + 1  # the plan sample at the end of the period (plan dt = loop dt)
        assert step.duty == pytest.approx(tuple(LINE.samples.duty[j]))
        assert step.command.vx_m_s == pytest.approx(float(LINE.samples.vx_m_s[j]))
        assert step.planned == LINE.samples.pose(k)
    end = src.step(LINE.duration_s + 0.05, DT, None, 0.0)
    assert end.duty == (0.0,) * 4 and end.command == Twist2D(0.0, 0.0, 0.0)


def test_schedule_source_holds_each_row_for_its_period_and_places_it_at_the_origin() -> None:
    sched = probe_schedule(Dof.LINEAR, ATOM_GEN2, GEO)
    origin = Pose2D(1.0, 2.0, math.pi / 2)
    src = make_source(ScheduleRun(sched, ATOM_GEN2, origin=origin), 4)
    assert src.duration_s == pytest.approx(sched.duty.shape[0] * sched.dt_s)
    for t in (0.0, 0.011, 0.019, 0.02, 3.333, src.duration_s - 0.001):
        k = math.floor(t / sched.dt_s + 1e-9)
        step = src.step(t, DT, None, 0.0)
        assert step.duty == tuple(sched.duty[k])
        assert step.command.vx_m_s == float(sched.vx_m_s[k])
    # Straight ahead in the schedule's frame is +y in the world for an origin heading of 90°.
    t = 5.0
    ahead = float(np.interp(t, sched.t_s, sched.x_m))
    planned = src.step(t, DT, None, 0.0).planned
    assert planned is not None
    assert (planned.x_m, planned.y_m) == pytest.approx((1.0, 2.0 + ahead))
    assert planned.heading_rad == pytest.approx(math.pi / 2)
    assert src.step(src.duration_s + 0.01, DT, None, 0.0).duty == (0.0,) * 4


def test_a_spec_for_another_motor_count_is_refused() -> None:
    with pytest.raises(SpecMismatch, match="4 motors, the robot has 3"):
        make_source(PlanRun(LINE), 3)


def _tracked() -> PlanRun:
    return PlanRun(LINE, Tracking(TrackingGains(), ATOM_GEN2))


def test_closed_loop_source_feeds_back_only_frames_of_this_run() -> None:
    t0 = 100.0
    far = PoseSample(t0 - 0.01, Pose2D(0.5, 0.3, 0.2))  # captured before the run began
    blind, stale = make_source(_tracked(), 4), make_source(_tracked(), 4)
    for k in range(30):
        a = blind.step(k * DT, DT, None, t0)
        b = stale.step(k * DT, DT, far, t0)
        assert a == b
    # The same kind of frame stamped inside the run is fed back: a robot 10 cm ahead of the
    # reference is told to go slower than the feedforward alone would have it.
    fed, ff = make_source(_tracked(), 4), make_source(_tracked(), 4)
    for k in range(30):
        ahead = PoseSample(t0 + k * DT, Pose2D(float(LINE.samples.x_m[k]) + 0.1, 0.0, 0.0))
        mine, blind_k = fed.step(k * DT, DT, ahead, t0), ff.step(k * DT, DT, None, t0)
    assert mine.command.vx_m_s < blind_k.command.vx_m_s - 0.05


def test_closed_loop_source_obeys_the_accel_limit_and_holds_after_the_plan() -> None:
    src = make_source(_tracked(), 4)
    assert src.hold_s == CLOSED_LOOP_HOLD_S
    behind = PoseSample(0.001, Pose2D(-1.0, 0.0, 0.0))
    prev = 0.0
    for k in range(50):
        v = src.step(k * DT, DT, behind, 0.0).command.vx_m_s
        assert v - prev <= ATOM_GEN2.linear.accel * DT + 1e-9
        prev = v
    # During the hold the feedback still acts on a pose error; after it, zero.
    t_hold = LINE.duration_s + 0.5
    end = Pose2D(float(LINE.samples.x_m[-1]) - 0.05, 0.0, 0.0)
    hold = src.step(t_hold, DT, PoseSample(t_hold - 0.01, end), 0.0)
    assert hold.command.vx_m_s > 0.0
    after = src.step(LINE.duration_s + CLOSED_LOOP_HOLD_S + 0.01, DT, None, 0.0)
    assert after.duty == (0.0,) * 4


poses = st.builds(
    Pose2D,
    st.floats(-50, 50),
    st.floats(-50, 50),
    st.floats(-math.pi, math.pi),
)


def _close(a: Pose2D, b: Pose2D) -> bool:
    return (
        math.isclose(a.x_m, b.x_m, abs_tol=1e-9)
        and math.isclose(a.y_m, b.y_m, abs_tol=1e-9)
        and abs(wrap_angle(a.heading_rad - b.heading_rad)) < 1e-9
    )


@given(poses, poses)
def test_compose_and_inverse_are_a_group(a: Pose2D, b: Pose2D) -> None:
    assert _close(compose(a, inverse(a)), Pose2D(0.0, 0.0, 0.0))
    assert _close(compose(inverse(a), compose(a, b)), b)


def test_compose_known_value() -> None:
    out = compose(Pose2D(1.0, 2.0, math.pi / 2), Pose2D(3.0, 0.0, 0.1))
    assert (out.x_m, out.y_m, out.heading_rad) == pytest.approx((1.0, 5.0, math.pi / 2 + 0.1))


def _log(t_meas: np.ndarray, x: np.ndarray, th: np.ndarray, t_end: float) -> StreamLog:  # type: ignore[type-arg]
    t_cmd = np.arange(0.0, t_end + 1e-9, 0.01)
    z = np.zeros_like(t_cmd)
    return StreamLog(
        t_cmd, np.zeros((t_cmd.shape[0], 4)), z, z, z, z.astype(bool), t_meas, x, np.zeros_like(x), th
    )


def test_final_pose_is_the_mean_of_the_last_window_with_a_circular_heading() -> None:
    t = np.arange(0.0, 3.0, 1 / 30)
    x = np.where(t < 2.4, 0.0, 1.0)
    th = np.where(t < 2.4, 0.0, np.where(np.arange(t.shape[0]) % 2 == 0, math.pi - 0.01, -math.pi + 0.01))
    pose = final_pose(_log(t, x, th, 2.95), window_s=0.5)
    assert pose.x_m == 1.0
    assert abs(wrap_angle(pose.heading_rad - math.pi)) < 1e-9  # not 0, the arithmetic mean
    with pytest.raises(ExecutorError, match="no measured pose"):
        final_pose(_log(np.array([]), np.array([]), np.array([]), 1.0))
