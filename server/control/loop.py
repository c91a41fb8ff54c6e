"""The control loop: one thread at a fixed rate with absolute-deadline scheduling.

Each tick it picks the command source (plan samples, jog limiter, abort ramp, or zero), sends
the duty to the driver, reads the measured pose and telemetry, and records one sample row for
the active run. E-stop is applied from the caller's thread at once (zero duty + ESTOP command)
and then held by the loop, so it takes effect within one period whatever the loop is doing.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from omniball.drivers.motor_driver import LinkState, MotorDriver
from omniball.drivers.pose_source import PoseSample, PoseSource
from omniball.drivers.protocol import ControllerState, Fault
from omniball.planner.arena import (
    DECEL_HEADROOM,
    POSE_MARGIN_M,
    REACTION_S,
    Arena,
    bound_twist,
    robot_radius_m,
)
from omniball.planner.geometry import DriveGeometry, mix
from omniball.planner.limiter import limit_twist
from omniball.planner.params import DofLimits, MotionParams
from omniball.planner.state import Pose2D, Twist2D, propagate
from omniball.server.control.recorder import RunRecorder
from omniball.server.control.sources import RunSource, RunSpec, make_source


class LoopMode(StrEnum):
    IDLE = "idle"
    RUN = "run"
    JOG = "jog"
    ABORTING = "aborting"


class EndStatus(StrEnum):
    COMPLETED = "completed"
    ABORTED = "aborted"
    ESTOPPED = "estopped"
    FAULTED = "faulted"


class LoopBusy(Exception):
    """A run or jog is active, or the robot is e-stopped."""


@dataclass(frozen=True, slots=True)
class LoopSnapshot:
    """What the loop is doing now. Times in s, poses in m and rad, duty in [-1, 1]."""

    mode: LoopMode
    estopped: bool
    run_id: int | None
    run_kind: str | None
    elapsed_s: float
    planned_s: float
    planned_pose: Pose2D | None
    measured_pose: Pose2D | None
    command: Twist2D
    duty: tuple[float, ...]
    tick: int
    last_fault: str | None


FinishCallback = Callable[[int, EndStatus, dict[str, float], RunRecorder, str | None], None]
"""``(run_id, status, metrics, recorder, reason)``; ``reason`` says why a run ended faulted or
e-stopped (None otherwise)."""

JOG_DEADMAN_S = 0.2
"""Jog input older than this (from its receive stamp) stops the robot: the command steps to zero,
on the first tick after, so at most 0.21 s after the last message was received at 100 Hz: inside
the 0.25 s promised from the last message sent, leaving 40 ms for delivery (the page sends at
20 Hz, so four lost messages in a row stop it). It steps to zero as an e-stop's zero duty does
but without latching, so the robot stops at the deceleration its drive gives with zero duty (the
hardest stop there is), not at the ordinary decel ramp."""
#: Telemetry stale for longer than this (the firmware watchdog) counts as link loss mid-run;
#: a shorter gap (3 missed periods is "stale") is tolerated on a loaded host.
LINK_LOSS_S = 0.2
JOG_IDLE_END_S = 2.0
MAX_POSE_AGE_S = 0.3
"""The arena bound carries a measured pose forward by its age, up to this (s)."""
SETTLE_S = 0.6
"""After an abort or e-stop, the run ends this long after the command reached zero (s)."""


class ControlLoop:
    """Owns the duty stream to ``driver``. Thread-safe; every public method may be called from
    any thread. ``on_finish`` runs on a separate bookkeeping thread, never on the loop."""

    def __init__(
        self,
        driver: MotorDriver,
        pose_source: PoseSource,
        geometry: DriveGeometry,
        jog_limits: MotionParams,
        on_finish: FinishCallback,
        *,
        rate_hz: float = 100.0,
        clock: Callable[[], float] = time.monotonic,
        arena: Arena | None = None,
    ) -> None:
        self._driver = driver
        #: Jog and closed-loop commands are bounded at its walls (None: unbounded, for tests).
        self._arena = arena
        self._pose = pose_source
        self._geometry = geometry
        #: The robot's radius plus the pose margin (m): kept with the geometry, not per tick.
        self._arena_radius_m = robot_radius_m(geometry) + POSE_MARGIN_M
        self._jog_limits = jog_limits
        self._on_finish = on_finish
        self._period = 1.0 / rate_hz
        self._clock = clock
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._mode = LoopMode.IDLE
        self._estopped = False
        self._run_id: int | None = None
        self._run_kind: str | None = None
        self._source: RunSource | None = None
        self._params: MotionParams = jog_limits
        self._t0 = 0.0
        self._end_at: float | None = None
        self._end_status = EndStatus.COMPLETED
        self._cmd = Twist2D(0.0, 0.0, 0.0)
        self._jog_target = Twist2D(0.0, 0.0, 0.0)
        self._jog_last_msg = -math.inf
        self._jog_zero_since: float | None = None
        self._duty: tuple[float, ...] = (0.0,) * geometry.motor_count
        self._planned_pose: Pose2D | None = None
        self._integrated_at: float | None = None
        self._last_estimate: Pose2D | None = None
        self._measured: Pose2D | None = None
        self._recorder: RunRecorder | None = None
        self._tick = 0
        self._last_fault: str | None = None
        self._stale_since: float | None = None
        self._period_errors: list[float] = []
        self._jog_probe = False
        self._jog_writes: list[float] = []
        self._finisher = _Finisher()

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run_loop, name="omniball-control", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._lock:
            if self._run_id is not None:
                self._finish(EndStatus.ABORTED)
        self._finisher.close()
        with contextlib.suppress(Exception):
            self._driver.stop()

    def set_geometry(self, geometry: DriveGeometry) -> None:
        with self._lock:
            if self._mode is not LoopMode.IDLE:
                raise LoopBusy("cannot change the geometry while the robot is moving")
            self._geometry = geometry
            self._arena_radius_m = robot_radius_m(geometry) + POSE_MARGIN_M
            self._duty = (0.0,) * geometry.motor_count

    def jog_write_times_s(self) -> list[float]:
        """Clock times (s) at which a jog from rest first wrote a non-zero setpoint."""
        with self._lock:
            return list(self._jog_writes)

    def period_errors_s(self) -> list[float]:
        """Absolute period errors of the recent ticks (s), for benchmarks."""
        with self._lock:
            return list(self._period_errors)

    # -- commands ----------------------------------------------------------------------------

    def start_run(self, spec: RunSpec, run_id: int, recorder: RunRecorder, kind: str = "plan") -> None:
        """Stream ``spec`` (an open- or closed-loop plan, or a duty schedule) as run ``run_id``."""
        with self._lock:
            self._require_free()
            source = make_source(spec, self._geometry.motor_count, self._arena)
            self._source = source
            self._params = source.params
            self._begin(run_id, kind, recorder, LoopMode.RUN)

    def start_jog(self, run_id: int, recorder: RunRecorder, params: MotionParams) -> None:
        with self._lock:
            self._require_free()
            self._source = None
            self._params = params
            self._jog_zero_since = None
            self._begin(run_id, "jog", recorder, LoopMode.JOG)
            self._planned_pose = self._measured

    def jog(self, vx: float, vy: float, wz: float, received_s: float | None = None) -> bool:
        """Set the normalised jog input (each in [-1, 1]). False if no jog session is active.

        ``received_s`` is when the message reached the server (``time.monotonic()``, the same
        clock in every process on Linux); the dead-man counts from it, so a message that waited
        in a queue does not extend it. None: now. A stamp in the future counts as now."""
        lim = self._jog_limits
        n = math.hypot(vx, vy)
        if n > 1.0:
            vx, vy = vx / n, vy / n
        wz = max(-1.0, min(1.0, wz))
        with self._lock:
            if self._mode is not LoopMode.JOG:
                return False
            was_zero = self._jog_target == Twist2D(0.0, 0.0, 0.0)
            self._jog_target = Twist2D(
                vx * lim.linear.max_speed, vy * lim.linear.max_speed, wz * lim.angular.max_speed
            )
            now = self._clock()
            self._jog_last_msg = now if received_s is None else min(received_s, now)
            if was_zero and self._jog_target != Twist2D(0.0, 0.0, 0.0):
                self._jog_probe = True
            return True

    def jog_release(self) -> None:
        """The jog socket closed: stop now, as the dead-man does."""
        with self._lock:
            self._jog_target = Twist2D(0.0, 0.0, 0.0)
            self._jog_last_msg = -math.inf

    def abort(self) -> bool:
        with self._lock:
            if self._mode in (LoopMode.RUN, LoopMode.JOG):
                self._mode = LoopMode.ABORTING
                self._end_status = EndStatus.ABORTED
                return True
            return False

    def estop(self) -> None:
        """Zero duty and latched ESTOP now, from the caller's thread: :meth:`latch_estop`, then
        the controller's ESTOP command (which waits for its ACK, retrying on a bad link)."""
        self.latch_estop()
        self._driver.estop()

    def latch_estop(self) -> None:
        """The half of the e-stop that never waits: latch it, zero the duty and the command,
        write a zero setpoint, and let the active run settle. The loop holds zero from here on."""
        with self._lock:
            self._estopped = True
            self._duty = (0.0,) * self._geometry.motor_count
            self._last_fault = "e-stop pressed"
            # Before the ESTOP command's round trip, so the loop's next tick finds the run
            # already settling instead of ending it on the e-stop tick.
            self._settle_after_estop(self._clock())
        self._driver.stop()

    def _settle_after_estop(self, now: float) -> None:
        """Zero the command and end the active run as e-stopped once the robot has come to rest:
        the time the command would take to ramp to zero at the decel limits, plus SETTLE_S, so
        the record (and its final error) covers the stop and the resting robot."""
        cmd, self._cmd = self._cmd, Twist2D(0.0, 0.0, 0.0)
        if self._run_id is None or (self._end_status is EndStatus.ESTOPPED and self._end_at is not None):
            return
        lim = self._params
        stop_s = max(
            math.hypot(cmd.vx_m_s, cmd.vy_m_s) / lim.linear.decel, abs(cmd.wz_rad_s) / lim.angular.decel
        )
        self._end_status = EndStatus.ESTOPPED
        self._mode = LoopMode.ABORTING
        self._end_at = now + stop_s + SETTLE_S

    def clear_estop(self) -> None:
        """Clear the controller's latched fault or e-stop; the status message goes with it."""
        self._driver.clear_fault()
        with self._lock:
            self._estopped = False
            self._last_fault = None

    def snapshot(self) -> LoopSnapshot:
        with self._lock:
            now = self._clock()
            elapsed = now - self._t0 if self._run_id is not None else 0.0
            return LoopSnapshot(
                mode=self._mode,
                estopped=self._estopped,
                run_id=self._run_id,
                run_kind=self._run_kind,
                elapsed_s=elapsed,
                planned_s=self._source.duration_s if self._source is not None else 0.0,
                planned_pose=self._planned_pose if self._run_id is not None else None,
                measured_pose=self._measured,
                command=self._cmd,
                duty=self._duty,
                tick=self._tick,
                last_fault=self._last_fault,
            )

    # -- internals ---------------------------------------------------------------------------

    def _require_free(self) -> None:
        if self._estopped:
            raise LoopBusy("the robot is e-stopped; clear the e-stop first")
        if self._run_id is not None:
            raise LoopBusy(f"run {self._run_id} ({self._run_kind}) is in progress")

    def _begin(self, run_id: int, kind: str, recorder: RunRecorder, mode: LoopMode) -> None:
        self._run_id, self._run_kind, self._recorder = run_id, kind, recorder
        self._mode = mode
        self._t0 = self._clock()
        self._end_at = None
        self._end_status = EndStatus.COMPLETED
        self._cmd = Twist2D(0.0, 0.0, 0.0)
        self._last_fault = None

    def _run_loop(self) -> None:
        next_t = self._clock()
        while not self._stop.is_set():
            next_t += self._period
            delay = next_t - self._clock()
            if delay > 0:
                time.sleep(delay)
            now = self._clock()
            lateness = now - next_t
            if lateness > 5 * self._period:
                next_t = now  # fell far behind (suspend, debugger): resync rather than burst
            try:
                self._step(now, lateness)
            except Exception as exc:
                with self._lock:
                    self._last_fault = f"control loop error: {exc}"
                    if self._run_id is not None:
                        self._finish(EndStatus.FAULTED)
                with contextlib.suppress(Exception):
                    self._driver.stop()

    def _step(self, now: float, lateness: float) -> None:
        with self._lock:
            self._tick += 1
            errs = self._period_errors
            errs.append(abs(lateness))
            if len(errs) > 20000:
                del errs[:10000]
        # The pose is read before the command is computed: a closed-loop run feeds it back.
        sample = self._pose.latest()
        with self._lock:
            self._measured = sample.pose if sample is not None else None
            duty = self._compute_duty(now, sample)
            self._duty = duty
        if self._estopped:
            self._driver.stop()
        else:
            self._driver.send_duty(duty)
            if self._jog_probe and any(d != 0.0 for d in duty):
                # Latency probe for the benchmark: when a jog from rest first reaches the wire.
                self._jog_probe = False
                self._jog_writes.append(self._clock())
                del self._jog_writes[:-1000]
        status = self._driver.status()
        with self._lock:
            if self._run_id is None or self._recorder is None:
                return
            self._recorder.record(
                now - self._t0, self._planned_pose, self._cmd, duty, sample, status, self._t0
            )
            faults = status.telemetry.faults if status.telemetry is not None else None
            self._check_link(now, status.link, status.state, faults)
            if self._end_at is not None and now >= self._end_at:
                self._finish(self._end_status)

    def _check_link(
        self, now: float, link: LinkState, state: ControllerState | None, faults: Fault | None = None
    ) -> None:
        if link is LinkState.STALE:
            if self._stale_since is None:
                self._stale_since = now
        else:
            self._stale_since = None
        if self._end_at is not None and self._end_status is not EndStatus.COMPLETED:
            return  # already ending for a reason of its own
        stale_too_long = self._stale_since is not None and now - self._stale_since > LINK_LOSS_S
        if self._estopped or state is ControllerState.ESTOP:
            self._last_fault = "e-stop pressed" if self._estopped else "controller reports ESTOP"
            self._settle_after_estop(now)
        elif link is LinkState.DISCONNECTED or stale_too_long or state is ControllerState.FAULT:
            flags = f" (faults {faults.name})" if faults else ""
            quiet = now - self._stale_since if self._stale_since is not None else None
            stale = f", no telemetry for {quiet:.2f} s" if quiet is not None else ""
            ctrl = state.name if state else "unknown"
            self._last_fault = f"link {link.value}{stale}, controller {ctrl}{flags}"
            self._end_status, self._end_at = EndStatus.FAULTED, now
            self._duty = (0.0,) * self._geometry.motor_count

    def _compute_duty(self, now: float, sample: PoseSample | None) -> tuple[float, ...]:
        zero = (0.0,) * self._geometry.motor_count
        if self._estopped or self._run_id is None:
            self._cmd = Twist2D(0.0, 0.0, 0.0)
            return zero
        dt = self._period
        if self._mode is LoopMode.RUN and self._source is not None:
            src = self._source
            elapsed = now - self._t0
            step = src.step(elapsed, dt, sample, self._t0)
            self._planned_pose = step.planned
            self._cmd = step.command
            if elapsed >= src.duration_s and self._end_at is None:
                self._end_at = self._t0 + src.duration_s + src.hold_s
            return step.duty
        if self._mode is LoopMode.JOG:
            quiet = now - self._jog_last_msg > JOG_DEADMAN_S
            if quiet:
                # The operator's input is gone: stop as hard as an e-stop (see JOG_DEADMAN_S).
                self._cmd = Twist2D(0.0, 0.0, 0.0)
            else:
                self._cmd = limit_twist(self._cmd, self._jog_target, self._jog_params(), dt)
            self._cmd = self._arena_bound(self._cmd, sample, now)
            self._integrate_planned(dt)
            moving = any(abs(c) > 1e-9 for c in (self._cmd.vx_m_s, self._cmd.vy_m_s, self._cmd.wz_rad_s))
            if moving or not quiet:
                self._jog_zero_since = None
            elif self._jog_zero_since is None:
                self._jog_zero_since = now
            elif now - self._jog_zero_since > JOG_IDLE_END_S:
                self._end_status, self._end_at = EndStatus.COMPLETED, now
        elif self._mode is LoopMode.ABORTING:
            self._cmd = limit_twist(self._cmd, Twist2D(0.0, 0.0, 0.0), self._params, dt)
            if all(abs(c) < 1e-9 for c in (self._cmd.vx_m_s, self._cmd.vy_m_s, self._cmd.wz_rad_s)):
                if self._end_at is None:
                    self._end_at = now + SETTLE_S
                return zero
        c = self._cmd
        m = mix(self._geometry, np.array([c.vx_m_s]), np.array([c.vy_m_s]), np.array([c.wz_rad_s]))
        return tuple(float(d) for d in m.duty[0])

    def _jog_params(self) -> MotionParams:
        lim, p = self._jog_limits, self._params
        return MotionParams(
            linear=DofLimits(lim.linear.max_speed, p.linear.accel, p.linear.decel),
            angular=DofLimits(lim.angular.max_speed, p.angular.accel, p.angular.decel),
        )

    def _arena_bound(self, cmd: Twist2D, sample: PoseSample | None, now: float) -> Twist2D:
        """``cmd`` bounded at the arena's walls (``omniball.planner.arena.bound_twist``: decel limit
        times DECEL_HEADROOM, POSE_MARGIN_M off the boundary, REACTION_S) on the measured pose carried
        forward over its age with ``cmd``; without one, on the loop's estimate."""
        if self._arena is None:
            return cmd
        if sample is not None:
            pose = propagate(sample.pose, cmd, min(max(now - sample.t_s, 0.0), MAX_POSE_AGE_S))
        else:
            pose = self._planned_pose or self._last_estimate or Pose2D(0.0, 0.0, 0.0)
        decel = DECEL_HEADROOM * self._params.linear.decel
        return bound_twist(pose, cmd, self._arena, self._arena_radius_m, decel, self._period, REACTION_S)

    def _integrate_planned(self, dt: float) -> None:
        # A jog has no plan; its "planned" pose is the commanded twist integrated from the
        # pose where the jog began, so operator runs compare like planned ones.
        # Without a pose a new jog goes on from where the last run or jog left the estimate.
        base = self._planned_pose or self._measured or self._last_estimate or Pose2D(0.0, 0.0, 0.0)
        # Over the time since the last tick, not the nominal period: late ticks on a loaded
        # host still move the robot, and without a pose the arena bound uses this estimate.
        now = self._clock()
        last, self._integrated_at = self._integrated_at, now
        if last is not None and last >= self._t0:  # not the first tick of this jog
            dt = min(max(now - last, 0.0), JOG_DEADMAN_S)
        self._planned_pose = propagate(base, self._cmd, dt)

    def _finish(self, status: EndStatus) -> None:
        run_id, recorder = self._run_id, self._recorder
        source = self._source
        self._run_id = None
        self._recorder = None
        self._mode = LoopMode.IDLE
        self._end_at = None
        self._source = None
        self._cmd = Twist2D(0.0, 0.0, 0.0)
        # Where the robot is believed to be when there is no measured pose (the arena bound).
        self._last_estimate = self._planned_pose or self._last_estimate
        self._planned_pose = None
        if run_id is None or recorder is None:
            return
        planned_s = source.duration_s if source is not None else None
        reason = self._last_fault if status in (EndStatus.FAULTED, EndStatus.ESTOPPED) else None
        self._finisher.submit(
            lambda: self._on_finish(run_id, status, recorder.metrics(planned_s), recorder, reason)
        )


class _Finisher:
    """One bookkeeping thread so database writes never run on the control loop."""

    def __init__(self) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="omniball-finish")

    def submit(self, fn: Callable[[], None]) -> None:
        self._pool.submit(fn)

    def close(self) -> None:
        self._pool.shutdown(wait=True)
