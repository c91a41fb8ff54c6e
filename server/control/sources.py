"""What the control loop streams during a run: a plan open loop (as in the paper), a plan
closed loop on the measured pose, or a fixed duty schedule (the calibration probes).

A run is described by a frozen, picklable *spec* (:class:`PlanRun`, :class:`ScheduleRun`),
which crosses the pipe to the control process; the loop turns it into a stateful source with
:func:`make_source` and calls ``step`` once per period. Times are seconds since the run began.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np
from omniball.drivers.pose_source import PoseSample
from omniball.planner.arena import (
    DECEL_HEADROOM,
    POSE_MARGIN_M,
    REACTION_S,
    Arena,
    bound_twist,
    robot_radius_m,
)
from omniball.planner.geometry import DriveGeometry, mix
from omniball.planner.params import MotionParams
from omniball.planner.plan import Plan
from omniball.planner.state import Pose2D, Twist2D, compose
from omniball.planner.tracking import TrackerState, TrackingGains, reference_at, track_step

if TYPE_CHECKING:  # the calibration probes' maths, imported by a calibration only
    from omniball.planner.calibrate_update import CommandSchedule

OPEN_LOOP_HOLD_S = 0.6
"""Zero duty after an open-loop plan before the run ends (the robot coasts to rest)."""
CLOSED_LOOP_HOLD_S = 1.5
"""After a closed-loop plan, the last waypoint is held under control this long."""
_ZERO = Twist2D(0.0, 0.0, 0.0)
_ORIGIN = Pose2D(0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class Tracking:
    """Closed-loop settings of a run: PI gains, the limits the command obeys (accel, decel,
    max speed) and latency of the pose source beyond its capture stamps (s).
    ``compensate_latency=False`` feeds the measured pose back as if it were current (for
    comparison; ``omniball.planner.tracking.track_step``)."""

    gains: TrackingGains
    limits: MotionParams
    latency_s: float = 0.0
    compensate_latency: bool = True


@dataclass(frozen=True, slots=True)
class PlanRun:
    """Stream ``plan``; open loop when ``tracking`` is None. ``hold_s`` (default by loop
    kind) follows the plan before the run ends."""

    plan: Plan
    tracking: Tracking | None = None
    hold_s: float | None = None

    @property
    def duration_s(self) -> float:
        return self.plan.duration_s


@dataclass(frozen=True, slots=True)
class ScheduleRun:
    """Stream ``schedule.duty`` open loop, each row held ``schedule.dt_s``; ``params`` bound the
    ramp to rest if the run is aborted; zero duty for ``hold_s`` at the end. The schedule's
    ideal poses are relative to ``origin`` (the world pose where it starts)."""

    schedule: CommandSchedule
    params: MotionParams
    hold_s: float = 0.5
    origin: Pose2D = _ORIGIN

    @property
    def duration_s(self) -> float:
        return float(self.schedule.duty.shape[0] * self.schedule.dt_s)


RunSpec = PlanRun | ScheduleRun


class SourceStep(NamedTuple):
    """One period's command: body twist (m/s, m/s, rad/s), duty per motor, the planned pose;
    whether the mixer saturated and (closed loop) whether the limiter cut the command.

    A named tuple, not a frozen dataclass: one is built every tick of every run, on the live
    loop and on the virtual clock, and a tuple is built several times faster."""

    command: Twist2D
    duty: tuple[float, ...]
    planned: Pose2D | None
    saturated: bool = False
    limited: bool = False


class RunSource(Protocol):
    duration_s: float
    hold_s: float
    params: MotionParams
    plan: Plan | None

    def step(self, elapsed_s: float, dt_s: float, sample: PoseSample | None, t0_s: float) -> SourceStep: ...


class SpecMismatch(ValueError):
    """A run spec does not fit the robot (its motor count)."""


def make_source(spec: RunSpec, motor_count: int, arena: Arena | None = None) -> RunSource:
    """The stateful source the loop steps for ``spec``, on a robot with ``motor_count`` motors.
    A closed-loop plan mixes with the plan's own geometry (its calibrated ball gains); its
    command is bounded at the walls of ``arena`` (if given). Open-loop plans and schedules
    were checked against the arena whole before they started."""
    n = spec.schedule.duty.shape[1] if isinstance(spec, ScheduleRun) else spec.plan.geometry.motor_count
    if n != motor_count:
        raise SpecMismatch(f"the run drives {n} motors, the robot has {motor_count}")
    if isinstance(spec, ScheduleRun):
        return _ScheduleSource(spec)
    if spec.tracking is None:
        return _OpenLoopPlan(spec)
    return _TrackedPlan(spec, spec.tracking, spec.plan.geometry, arena)


class _OpenLoopPlan:
    """The plan's duty and twist at the end of each period. The samples are held as Python
    lists: a list index is several times cheaper than a numpy scalar one, per tick."""

    def __init__(self, spec: PlanRun) -> None:
        plan = spec.plan
        self.plan: Plan | None = plan
        self.duration_s = plan.duration_s
        self.hold_s = OPEN_LOOP_HOLD_S if spec.hold_s is None else spec.hold_s
        self.params = plan.params
        smp = plan.samples
        self._dt = plan.dt_s
        self._t: list[float] = smp.t_s.tolist()
        self._last = len(self._t) - 1
        self._pose = list(zip(smp.x_m.tolist(), smp.y_m.tolist(), smp.heading_rad.tolist(), strict=True))
        self._twist = list(zip(smp.vx_m_s.tolist(), smp.vy_m_s.tolist(), smp.wz_rad_s.tolist(), strict=True))
        self._duty: list[list[float]] = smp.duty.tolist()
        self._sat: list[bool] = smp.saturated.tolist()
        self._zero = (0.0,) * plan.geometry.motor_count
        self._rest: Pose2D | None = None  # the last sample's pose, held after the plan

    def step(self, elapsed_s: float, dt_s: float, sample: PoseSample | None, t0_s: float) -> SourceStep:
        last, dt, end = self._last, self._dt, self.duration_s
        k = int(elapsed_s / dt + 1e-9)
        if k < last:
            planned = Pose2D(*self._pose[k])
        else:  # the hold: one pose for every tick of it
            if self._rest is None:
                self._rest = Pose2D(*self._pose[last])
            planned = self._rest
        if elapsed_s >= end:
            return SourceStep(_ZERO, self._zero, planned)
        # The drive ramps toward a commanded speed at its acceleration limit, so it is told
        # the plan's state at the END of this period: interpolated between samples j and j1.
        lead = elapsed_s + dt_s if elapsed_s + dt_s < end else end
        j = j1 = 0
        f = 0.0
        if last > 0:
            j = int(lead / dt)
            j = j if j < last - 1 else last - 1
            j1, t = j + 1, self._t
            span = t[j1] - t[j]
            if span > 0:
                f = (lead - t[j]) / span
                f = 0.0 if f < 0.0 else 1.0 if f > 1.0 else f
        d0, d1 = self._duty[j], self._duty[j1]
        duty = tuple([a + (b - a) * f for a, b in zip(d0, d1, strict=True)])
        (vx0, vy0, wz0), (vx1, vy1, wz1) = self._twist[j], self._twist[j1]
        twist = Twist2D(vx0 + (vx1 - vx0) * f, vy0 + (vy1 - vy0) * f, wz0 + (wz1 - wz0) * f)
        sat = self._sat
        # Saturated if either neighbour is (an interpolation between them is > 0).
        saturated = sat[j] if f <= 0.0 else sat[j1] if f >= 1.0 else sat[j] or sat[j1]
        return SourceStep(twist, duty, planned, saturated)


class _TrackedPlan:
    """Feedforward plus PI feedback (``omniball.planner.tracking.track_step``) until the plan's end,
    then the last waypoint held under control for ``hold_s``, then zero. With ``arena`` the
    command is bounded at its walls (``omniball.planner.arena.bound_twist``) on the latency-compensated
    measured pose (the reference pose without one), and re-mixed."""

    def __init__(
        self, spec: PlanRun, tracking: Tracking, geometry: DriveGeometry, arena: Arena | None = None
    ) -> None:
        self._arena = arena
        self.plan: Plan | None = spec.plan
        self._p = spec.plan
        self._t = tracking
        self._geometry = geometry
        self.duration_s = spec.plan.duration_s
        self.hold_s = CLOSED_LOOP_HOLD_S if spec.hold_s is None else spec.hold_s
        self.params = tracking.limits
        self._state = TrackerState()

    def step(self, elapsed_s: float, dt_s: float, sample: PoseSample | None, t0_s: float) -> SourceStep:
        plan = self._p
        ref = reference_at(plan, elapsed_s)
        planned = Pose2D(ref.x_m, ref.y_m, ref.heading_rad)
        if elapsed_s >= plan.duration_s + self.hold_s:
            return SourceStep(_ZERO, (0.0,) * self._geometry.motor_count, planned)
        # Only a frame captured after the start counts: an older one, or one captured at the
        # start itself (on the virtual clock, before the robot was put at the start), predates it.
        fresh = sample is not None and sample.t_s > t0_s
        self._state, out = track_step(
            self._state,
            now_s=elapsed_s,
            dt_s=dt_s,
            reference=ref,
            feedforward=reference_at(plan, elapsed_s + dt_s),
            measured=sample.pose if fresh and sample is not None else None,
            measured_t_s=sample.t_s - t0_s if fresh and sample is not None else 0.0,
            gains=self._t.gains,
            limits=self._t.limits,
            geometry=self._geometry,
            latency_s=self._t.latency_s,
            compensate_latency=self._t.compensate_latency,
        )
        if self._arena is None:
            return SourceStep(out.twist, out.duty, planned, out.saturated, out.limited)
        pose = out.predicted or planned
        r = robot_radius_m(self._geometry) + POSE_MARGIN_M
        decel = DECEL_HEADROOM * self._t.limits.linear.decel
        cmd = bound_twist(pose, out.twist, self._arena, r, decel, dt_s, REACTION_S)
        if cmd is out.twist:
            return SourceStep(out.twist, out.duty, planned, out.saturated, out.limited)
        # The tracker's next step (its limiter, its latency compensation) starts from what was sent.
        hist = self._state.history
        sent = (elapsed_s, cmd.vx_m_s, cmd.vy_m_s, cmd.wz_rad_s)
        self._state = replace(self._state, command=cmd, history=(*hist[:-1], sent))
        m = mix(self._geometry, np.array([cmd.vx_m_s]), np.array([cmd.vy_m_s]), np.array([cmd.wz_rad_s]))
        return SourceStep(cmd, tuple(float(d) for d in m.duty[0]), planned, bool(m.saturated[0]), True)


class _ScheduleSource:
    def __init__(self, spec: ScheduleRun) -> None:
        self.plan: Plan | None = None
        self._s = spec.schedule
        self.duration_s = spec.duration_s
        self.hold_s = spec.hold_s
        self.params = spec.params
        self._origin = spec.origin

    def step(self, elapsed_s: float, dt_s: float, sample: PoseSample | None, t0_s: float) -> SourceStep:
        s = self._s
        rows = s.duty.shape[0]
        k = math.floor(elapsed_s / s.dt_s + 1e-9)
        x = float(np.interp(elapsed_s, s.t_s, s.x_m))
        y = float(np.interp(elapsed_s, s.t_s, s.y_m))
        planned = compose(self._origin, Pose2D(x, y, float(np.interp(elapsed_s, s.t_s, s.heading_rad))))
        if k >= rows:
            return SourceStep(_ZERO, (0.0,) * s.duty.shape[1], planned)
        cmd = Twist2D(float(s.vx_m_s[k]), float(s.vy_m_s[k]), float(s.wz_rad_s[k]))
        duty = tuple(float(d) for d in s.duty[k])
        return SourceStep(cmd, duty, planned, max(abs(d) for d in duty) >= 1.0 - 1e-12)
