"""Runs on the virtual clock: host ↔ real protocol bytes ↔ firmware emulator ↔ simulated
robot, watched by the simulated camera (``omniball.drivers.sim.lockstep.LockstepLink``).

Every run is a run source (``omniball.server.control.sources.make_source``, the same the live
control loop steps) stepped once per period: the setpoint goes through the link, the link's
clock advances one period, the camera's frames are collected. With a ``RunRecorder`` each
period is recorded as the live loop records it. Time moves only when the run advances it, so
a run goes as fast as the Python allows and is exactly repeatable for a given seed.

``execute_open_loop`` streams a plan's duty and measures the result with the camera, the way
the paper's experiments were measured (§VI–VII); ``execute_closed_loop`` closes the loop on
the camera (``omniball.planner.tracking.track_step``, delivered after its latency, as a real
overhead camera would); ``stream_schedule`` streams a fixed duty schedule (the identification
probes of ``omniball.planner.calibrate_update``).
"""

from __future__ import annotations

import contextlib
import gc
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from omniball.drivers.pose_source import PoseSample, PoseSource
from omniball.drivers.protocol import ControllerState
from omniball.drivers.sim.lockstep import LockstepLink
from omniball.planner.errors import InvalidParameter
from omniball.planner.params import ATOM_GEN2, MotionParams
from omniball.planner.plan import Plan
from omniball.planner.run_errors import final_error, settled_pose
from omniball.planner.state import Pose2D
from omniball.planner.tracking import TrackingGains
from omniball.server.control.recorder import RunRecorder
from omniball.server.control.sources import (
    PlanRun,
    RunSpec,
    ScheduleRun,
    SourceStep,
    Tracking,
    make_source,
)
from omniball.server.lab.stream_log import StreamLog

if TYPE_CHECKING:  # the calibration probes' maths, imported by a calibration only
    from omniball.planner.calibrate_update import CommandSchedule

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class VirtualRun:
    """One run streamed on the virtual clock: its log, when it ended (s from the first
    setpoint), the setpoints it sent and in how many steps the limiter cut the command."""

    log: StreamLog
    t_end_s: float
    setpoints_sent: int
    limited_steps: int


def check_dt(dt: float, link: LockstepLink) -> float:
    """``dt`` (s) if it is > 0 and below the controller's watchdog, else InvalidParameter."""
    if not (isinstance(dt, int | float) and math.isfinite(dt) and 0.0 < dt < link.watchdog_ms / 1000.0):
        raise InvalidParameter("dt_s", dt, f"must be > 0 and below the {link.watchdog_ms} ms watchdog")
    return float(dt)


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
            raise InvalidParameter(name, value, "must be > 0 and finite")


def _check_motors(what: str, value: object, count: int, link: LockstepLink) -> None:
    n = link.robot.motor_count
    if count != n:
        raise InvalidParameter(what, value, f"has {count} motors, the robot {n}")


def _start(link: LockstepLink, pose: Pose2D) -> float:
    """HELLO, ARM unless armed, the robot put at ``pose``; the start time (s)."""
    if link.hello().state is not ControllerState.ARMED:
        link.arm()
    link.robot.reset(pose)
    link.camera.drain()
    return link.now_s


def stream(
    spec: RunSpec,
    link: LockstepLink,
    *,
    dt_s: float,
    start_pose: Pose2D,
    feedback: PoseSource | None = None,
    recorder: RunRecorder | None = None,
) -> VirtualRun:
    """Run ``spec`` from rest at ``start_pose``: every ``dt_s`` one ``step`` of its source on
    the newest pose of ``feedback`` (default the link's camera; stamps on the link's clock),
    sent through the link, then ``dt_s`` of virtual time; the source's run then its hold
    (``hold_s``), then DISARM. ``recorder`` gets one row per step, with the camera frame
    captured during it (the newest, if several)."""
    source = make_source(spec, link.robot.motor_count)
    steps = max(1, math.ceil(source.duration_s / dt_s - 1e-9)) + math.ceil(source.hold_s / dt_s - 1e-9)
    t0 = _start(link, start_pose)
    sent0 = link.setpoints_sent
    latest = (link.camera if feedback is None else feedback).latest
    step, send, advance, drain = source.step, link.send_duty, link.advance, link.camera.drain
    record, status = (None, None) if recorder is None else (recorder.record, link.status)
    frames: list[PoseSample] = []
    sent: list[SourceStep] = []
    append = sent.append
    with gc_paused():
        for k in range(steps):
            t = k * dt_s
            out = step(t, dt_s, latest(), t0)
            send(out.duty)
            advance(dt_s)
            new = drain()
            append(out)
            pose = None
            if new:
                frames += new
                # Only a frame captured after the start counts: one at t0 may predate the reset.
                pose = new[-1] if new[-1].t_s > t0 else None
            if record is not None and status is not None:
                record(t, out.planned, out.command, out.duty, pose, status(), t0)
    link.disarm()
    tm, mx, my, mth = _meas(frames, t0)
    tw = np.array([(o.command.vx_m_s, o.command.vy_m_s, o.command.wz_rad_s) for o in sent])
    log = StreamLog(
        np.arange(steps, dtype=np.float64) * dt_s, np.array([o.duty for o in sent]), tw[:, 0], tw[:, 1],
        tw[:, 2], np.array([o.saturated for o in sent], dtype=np.bool_), tm, mx, my, mth,
    )  # fmt: skip
    limited = sum(o.limited for o in sent)
    return VirtualRun(log, link.now_s - t0, link.setpoints_sent - sent0, limited)


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """The cyclic garbage collector off while a run streams (as it was, after): every tick
    keeps a few small objects until the run ends (its step, the recorder's row), and the
    collector's passes over them cost 10-20 % of a virtual run's CPU (20 runs of lpath, with
    and without, in one session). A run makes no reference cycles to wait for; any garbage
    is collected once the collector is back on."""
    if not gc.isenabled():
        yield
        return
    gc.disable()
    try:
        yield
    finally:
        gc.enable()


def _meas(samples: list[PoseSample], t0: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    # Strictly after the start: a frame captured at t0 itself may predate the reset.
    kept = [s for s in samples if s.t_s > t0]
    if not kept:
        raise InvalidParameter("camera.rate_hz", None, "no camera sample arrived during the run")
    out = (
        np.array([s.t_s - t0 for s in kept]),
        np.array([s.pose.x_m for s in kept]),
        np.array([s.pose.y_m for s in kept]),
        np.array([s.pose.heading_rad for s in kept]),
    )
    for a in out:
        a.setflags(write=False)
    return out


@dataclass(frozen=True, slots=True)
class ExecutionResult:
    """Outcome of one plan run, measured by the camera against the plan.

    Errors follow eq. 5 (position, m) and eq. 6 (heading, signed, wrapped, deg). ``final_*``
    use the mean of the camera samples captured in the last ``settle_window_s`` of the rest
    after the motion; ``true_final_*`` use the simulator's true pose (no camera). RMS and max
    compare each camera sample with the plan at the sample's capture time. Arrays have one
    element per camera sample: ``t_s`` is the capture time from the first setpoint (s).
    ``log`` is every setpoint the run sent and every frame it saw."""

    duration_s: float
    final_position_error_m: float
    final_heading_error_deg: float
    rms_position_error_m: float
    max_position_error_m: float
    true_final_position_error_m: float
    true_final_heading_error_deg: float
    final_pose: Pose2D
    true_final_pose: Pose2D
    setpoints_sent: int
    telemetry_frames: int
    t_s: FloatArray
    measured_x_m: FloatArray
    measured_y_m: FloatArray
    measured_heading_rad: FloatArray
    planned_x_m: FloatArray
    planned_y_m: FloatArray
    planned_heading_rad: FloatArray
    position_error_m: FloatArray
    heading_error_rad: FloatArray
    log: StreamLog

    def summary(self) -> dict[str, float]:
        """``{"duration_s", "final_position_error_m", "final_heading_error_deg",
        "rms_position_error_m", "max_position_error_m"}``."""
        return {
            "duration_s": self.duration_s,
            "final_position_error_m": self.final_position_error_m,
            "final_heading_error_deg": self.final_heading_error_deg,
            "rms_position_error_m": self.rms_position_error_m,
            "max_position_error_m": self.max_position_error_m,
        }


@dataclass(frozen=True, slots=True)
class ClosedLoopResult:
    """The run measured as ``execute_open_loop`` measures it, its log, and how many control
    steps the mixer saturated or the limiter cut the command in."""

    execution: ExecutionResult
    log: StreamLog
    saturated_steps: int
    limited_steps: int


def measured_result(
    plan: Plan, run: VirtualRun, link: LockstepLink, settle_window_s: float
) -> ExecutionResult:
    """Metrics of ``run``'s camera samples against ``plan``: eq. 5 and 6 on the mean pose of
    the last ``settle_window_s`` (``omniball.planner.run_errors``), and RMS/max position error
    at the capture times."""
    log = run.log
    t, mx, my, mth = log.t_meas_s, log.meas_x_m, log.meas_y_m, log.meas_heading_rad
    smp = plan.samples
    px, py = np.interp(t, smp.t_s, smp.x_m), np.interp(t, smp.t_s, smp.y_m)
    pth = np.interp(t, smp.t_s, smp.heading_rad)
    pos_err = np.hypot(mx - px, my - py)
    head_err: FloatArray = np.mod(mth - pth + np.pi, 2.0 * np.pi) - np.pi
    goal = smp.pose(-1)
    final = settled_pose(t, mx, my, mth, end_s=run.t_end_s, window_s=settle_window_s)
    if final is None:  # no frame in the window: the last one
        final = Pose2D(float(mx[-1]), float(my[-1]), float(mth[-1]))
    e = final_error(final, goal)
    true_final = link.robot.true_pose()
    te = final_error(true_final, goal)
    for a in (px, py, pth, pos_err, head_err):
        a.setflags(write=False)
    return ExecutionResult(
        plan.duration_s, e.position_m, e.heading_deg, float(np.sqrt(np.mean(pos_err * pos_err))),
        float(pos_err.max()), te.position_m, te.heading_deg, final, true_final, run.setpoints_sent,
        link.telemetry_frames, t, mx, my, mth, px, py, pth, pos_err, head_err, log,
    )  # fmt: skip


def execute_open_loop(
    plan: Plan,
    link: LockstepLink,
    *,
    dt_s: float | None = None,
    rest_s: float = 1.0,
    settle_window_s: float = 0.5,
    recorder: RunRecorder | None = None,
) -> ExecutionResult:
    """Stream the plan's duty open loop through ``link`` and measure the run with its camera.

    HELLO, ARM (unless already armed), put the robot at the plan's start pose, then every
    ``dt_s`` (default ``plan.dt_s``) send one setpoint and advance ``dt_s``: the open-loop
    source's, the plan's duty at the *end* of the interval (the robot ramps towards a
    commanded speed at its acceleration limit; the duty of its start would lag the plan by one
    sample, 1.1 cm at full speed). Then zero duty for ``rest_s`` seconds, and DISARM.
    """
    _check_motors("plan.geometry", plan.geometry.name, plan.geometry.motor_count, link)
    dt = check_dt(plan.dt_s if dt_s is None else dt_s, link)
    _check_positive(rest_s=rest_s, settle_window_s=settle_window_s)
    spec = PlanRun(plan, None, rest_s)
    run = stream(spec, link, dt_s=dt, start_pose=plan.samples.pose(0), recorder=recorder)
    return measured_result(plan, run, link, settle_window_s)


def open_loop_log(plan: Plan, result: ExecutionResult) -> StreamLog:
    """The setpoints ``execute_open_loop(plan, …)`` sent, with the poses it measured."""
    if result.duration_s != plan.duration_s:
        raise InvalidParameter("result.duration_s", result.duration_s, f"is not the plan's {plan.duration_s}")
    return result.log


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
    recorder: RunRecorder | None = None,
) -> ClosedLoopResult:
    """Run ``plan`` closed loop: every ``dt_s`` (default ``plan.dt_s``) one step of the
    tracking source on the newest camera pose, then ``rest_s`` s holding the last waypoint
    under control, DISARM.

    ``limits`` (default ``plan.params``) bound the commanded twist's accel, decel and speed;
    ``latency_s`` is latency beyond the camera's capture stamps; ``compensate_latency=False``
    feeds the measured pose back as if it were current (for comparison). The feedback reads
    ``pose_source`` (default the link's camera; stamps on the link's clock); the final errors
    always use the link's camera, the mean pose of the last ``settle_window_s`` of the hold.
    """
    dt = check_dt(plan.dt_s if dt_s is None else dt_s, link)
    _check_motors("plan.geometry", plan.geometry.name, plan.geometry.motor_count, link)
    _check_positive(rest_s=rest_s, settle_window_s=settle_window_s)
    tracking = Tracking(gains or TrackingGains(), limits or plan.params, latency_s, compensate_latency)
    run = stream(
        PlanRun(plan, tracking, rest_s), link, dt_s=dt, start_pose=plan.samples.pose(0),
        feedback=pose_source, recorder=recorder,
    )  # fmt: skip
    result = measured_result(plan, run, link, settle_window_s)
    return ClosedLoopResult(result, run.log, int(np.sum(run.log.saturated)), run.limited_steps)


def stream_schedule(
    schedule: CommandSchedule,
    link: LockstepLink,
    *,
    start_pose: Pose2D | None = None,
    recorder: RunRecorder | None = None,
) -> StreamLog:
    """Send ``schedule.duty`` open loop, one setpoint every ``schedule.dt_s``, then DISARM."""
    dt = check_dt(schedule.dt_s, link)
    _check_motors("schedule.duty", schedule.duty.shape, schedule.duty.shape[1], link)
    origin = start_pose or Pose2D(0.0, 0.0, 0.0)
    # The spec's params bound the ramp to rest after an abort, which a virtual run never has.
    spec = ScheduleRun(schedule, ATOM_GEN2, hold_s=0.0, origin=origin)
    return stream(spec, link, dt_s=dt, start_pose=origin, recorder=recorder).log
