"""Closed-loop execution on the virtual clock, and the logs the calibration estimates from.

``execute_closed_loop`` runs a plan through a :class:`LockstepLink` with
``omniball.planner.tracking.track_step`` closing the loop on the link's camera (30 Hz, delivered after
its latency, as a real overhead camera would). ``stream_schedule`` streams a fixed duty
schedule open loop (the identification probes of ``omniball.planner.calibrate_update``), and
``open_loop_log`` rebuilds what ``execute_open_loop`` sent. All three give a
:class:`StreamLog`: every setpoint and every camera pose of the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.drivers.pose_source import PoseSample, PoseSource
from omniball.drivers.protocol import ControllerState
from omniball.drivers.sim.lockstep import ExecutionResult, LockstepLink, measured_result
from omniball.planner.calibrate import RunLog
from omniball.planner.calibrate_update import CommandSchedule
from omniball.planner.errors import InvalidParameter
from omniball.planner.params import MotionParams
from omniball.planner.plan import Plan
from omniball.planner.state import Pose2D
from omniball.planner.tracking import TrackerState, TrackingGains, reference_at, track_step

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class StreamLog:
    """What a run sent and saw; times in s from the first setpoint. Setpoint k was held until
    setpoint k+1, with its duty (N, motors), the body twist it meant (m/s, m/s, rad/s) and
    whether the mixer saturated; every camera pose captured during the run, at capture time."""

    t_cmd_s: FloatArray
    duty: FloatArray
    cmd_vx_m_s: FloatArray
    cmd_vy_m_s: FloatArray
    cmd_wz_rad_s: FloatArray
    saturated: BoolArray
    t_meas_s: FloatArray
    meas_x_m: FloatArray
    meas_y_m: FloatArray
    meas_heading_rad: FloatArray

    def run_log(self) -> RunLog:
        """The log in the estimator's form (``omniball.planner.calibrate.RunLog``)."""
        return RunLog(
            self.t_cmd_s, self.duty, self.t_meas_s, self.meas_x_m, self.meas_y_m, self.meas_heading_rad
        )


@dataclass(frozen=True, slots=True)
class ClosedLoopResult:
    """The run measured as ``execute_open_loop`` measures it, its log, and how many control
    steps the mixer saturated or the limiter cut the command in."""

    execution: ExecutionResult
    log: StreamLog
    saturated_steps: int
    limited_steps: int


def _start(link: LockstepLink, pose: Pose2D) -> float:
    if link.hello().state is not ControllerState.ARMED:
        link.arm()
    link.robot.reset(pose)
    link.camera.drain()
    return link.now_s


def _check_dt(dt: float, link: LockstepLink) -> float:
    if not (isinstance(dt, int | float) and math.isfinite(dt) and 0.0 < dt < link.watchdog_ms / 1000.0):
        raise InvalidParameter("dt_s", dt, f"must be > 0 and below the {link.watchdog_ms} ms watchdog")
    return float(dt)


def _meas(samples: list[PoseSample], t0: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    # Strictly after the start: a frame captured at t0 itself may predate the reset.
    kept = [s for s in samples if s.t_s > t0]
    if not kept:
        raise InvalidParameter("camera.rate_hz", None, "no camera sample arrived during the run")
    return (
        np.array([s.t_s - t0 for s in kept]),
        np.array([s.pose.x_m for s in kept]),
        np.array([s.pose.y_m for s in kept]),
        np.array([s.pose.heading_rad for s in kept]),
    )


def stream_schedule(
    schedule: CommandSchedule, link: LockstepLink, *, start_pose: Pose2D | None = None
) -> StreamLog:
    """Send ``schedule.duty`` open loop, one setpoint every ``schedule.dt_s``, then DISARM."""
    dt = _check_dt(schedule.dt_s, link)
    if schedule.duty.shape[1] != link.robot.motor_count:
        raise InvalidParameter("schedule.duty", schedule.duty.shape, f"needs {link.robot.motor_count} motors")
    t0 = _start(link, start_pose or Pose2D(0.0, 0.0, 0.0))
    samples: list[PoseSample] = []
    for row in schedule.duty.tolist():
        link.send_duty(row)
        link.advance(dt)
        samples += link.camera.drain()
    link.disarm()
    t, x, y, th = _meas(samples, t0)
    sat = np.abs(schedule.duty).max(axis=1) >= 1.0 - 1e-12
    return StreamLog(
        schedule.t_s, schedule.duty, schedule.vx_m_s, schedule.vy_m_s, schedule.wz_rad_s, sat, t, x, y, th
    )


def open_loop_log(
    plan: Plan, result: ExecutionResult, *, dt_s: float | None = None, rest_s: float = 1.0
) -> StreamLog:
    """The setpoints ``execute_open_loop(plan, …, dt_s, rest_s)`` sent (the plan's duty at the
    end of each interval, then zeros for ``rest_s``) with the poses it measured."""
    dt = plan.dt_s if dt_s is None else dt_s
    steps = max(1, math.ceil(plan.duration_s / dt - 1e-9))
    rest = max(1, math.ceil(rest_s / dt - 1e-9))
    lead = np.minimum((np.arange(steps) + 1.0) * dt, plan.duration_s)
    n = plan.geometry.motor_count
    duty = np.zeros((steps + rest, n))
    t_s = plan.samples.t_s
    duty[:steps] = np.column_stack([np.interp(lead, t_s, plan.samples.duty[:, i]) for i in range(n)])
    tw = np.zeros((steps + rest, 3))
    tw[:steps] = np.column_stack(
        [
            np.interp(lead, plan.samples.t_s, a)
            for a in (plan.samples.vx_m_s, plan.samples.vy_m_s, plan.samples.wz_rad_s)
        ]
    )
    sat = np.zeros(steps + rest, dtype=np.bool_)
    sat[:steps] = np.interp(lead, plan.samples.t_s, plan.samples.saturated.astype(np.float64)) > 0.0
    t = np.arange(steps + rest, dtype=np.float64) * dt
    return StreamLog(
        t, duty, tw[:, 0], tw[:, 1], tw[:, 2], sat,
        result.t_s, result.measured_x_m, result.measured_y_m, result.measured_heading_rad,
    )  # fmt: skip


def execute_closed_loop(
    plan: Plan,
    link: LockstepLink,
    *,
    gains: TrackingGains | None = None,
    limits: MotionParams | None = None,
    dt_s: float | None = None,
    rest_s: float = 1.5,
    settle_window_s: float = 0.5,
    latency_s: float = 0.0,
    compensate_latency: bool = True,
    pose_source: PoseSource | None = None,
) -> ClosedLoopResult:
    """Run ``plan`` closed loop: every ``dt_s`` (default ``plan.dt_s``) one ``track_step`` on
    the newest camera pose, then ``rest_s`` s holding the last waypoint under control, DISARM.

    ``limits`` (default ``plan.params``) bound the commanded twist's accel, decel and speed;
    ``latency_s`` is latency beyond the camera's capture stamps; ``compensate_latency=False``
    feeds the measured pose back as if it were current (for comparison). The feedback reads
    ``pose_source`` (default the link's camera; stamps on the link's clock); the final errors
    always use the link's camera. The final errors use the mean
    camera pose of the last ``settle_window_s`` of the hold, as ``execute_open_loop`` does.
    """
    dt = _check_dt(plan.dt_s if dt_s is None else dt_s, link)
    if plan.geometry.motor_count != link.robot.motor_count:
        raise InvalidParameter("plan.geometry", plan.geometry.name, f"needs {link.robot.motor_count} motors")
    for name, value in (("rest_s", rest_s), ("settle_window_s", settle_window_s)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
            raise InvalidParameter(name, value, "must be > 0 and finite")
    g = gains or TrackingGains()
    source = link.camera if pose_source is None else pose_source
    lim = limits or plan.params
    t0 = _start(link, plan.samples.pose(0))
    sent0 = link.setpoints_sent
    steps = max(1, math.ceil(plan.duration_s / dt - 1e-9)) + max(1, math.ceil(rest_s / dt - 1e-9))
    state = TrackerState()
    samples: list[PoseSample] = []
    duty_rows: list[tuple[float, ...]] = []
    twists: list[tuple[float, float, float]] = []
    sat: list[bool] = []
    limited = 0
    for k in range(steps):
        t = k * dt
        newest = source.latest()
        fresh = newest is not None and newest.t_s > t0
        state, out = track_step(
            state,
            now_s=t,
            dt_s=dt,
            reference=reference_at(plan, t),
            feedforward=reference_at(plan, t + dt),
            measured=newest.pose if fresh and newest is not None else None,
            measured_t_s=newest.t_s - t0 if fresh and newest is not None else 0.0,
            gains=g,
            limits=lim,
            geometry=plan.geometry,
            latency_s=latency_s,
            compensate_latency=compensate_latency,
        )
        link.send_duty(out.duty)
        link.advance(dt)
        samples += link.camera.drain()
        duty_rows.append(out.duty)
        twists.append((out.twist.vx_m_s, out.twist.vy_m_s, out.twist.wz_rad_s))
        sat.append(out.saturated)
        limited += out.limited
    link.disarm()
    t_end = link.now_s - t0
    tm, mx, my, mth = _meas(samples, t0)
    tw = np.array(twists)
    log = StreamLog(
        np.arange(steps, dtype=np.float64) * dt, np.array(duty_rows), tw[:, 0], tw[:, 1], tw[:, 2],
        np.array(sat, dtype=np.bool_), tm, mx, my, mth,
    )  # fmt: skip
    result = measured_result(
        plan,
        log.t_meas_s,
        log.meas_x_m,
        log.meas_y_m,
        log.meas_heading_rad,
        t_end,
        link,
        link.setpoints_sent - sent0,
        settle_window_s,
    )
    return ClosedLoopResult(result, log, int(np.sum(log.saturated)), limited)
