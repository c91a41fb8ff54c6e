"""The control loop: one thread at a fixed rate with absolute-deadline scheduling.

Each tick it picks the command source (plan samples, jog limiter, abort ramp, or zero), sends
the duty to the driver, reads the measured pose and telemetry, and records one sample row for
the active run. E-stop is applied from the caller's thread at once (zero duty + ESTOP command)
and then held by the loop, so it takes effect within one period whatever the loop is doing.
The states and the snapshot are in ``status``, the jog input in ``jog``, the link-loss rule in
``link_loss`` and the deadlines in ``ticker``.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from omniball.drivers.motor_driver import DriverStatus, MotorDriver
from omniball.drivers.pose_source import PoseSample, PoseSource
from omniball.drivers.protocol import ControllerState
from omniball.planner.arena import POSE_MARGIN_M, Arena, robot_radius_m
from omniball.planner.geometry import DriveGeometry
from omniball.planner.limiter import limit_twist
from omniball.planner.params import MotionParams
from omniball.planner.state import Pose2D, Twist2D, propagate
from omniball.server.control.jog import JOG_DEADMAN_S, JogInput, arena_bound
from omniball.server.control.link_loss import LinkLoss
from omniball.server.control.mixer import TwistMixer
from omniball.server.control.recorder import RunRecorder
from omniball.server.control.sources import RunSource, RunSpec, make_source
from omniball.server.control.status import EndStatus, LoopBusy, LoopMode, LoopSnapshot
from omniball.server.control.ticker import IdleCollector, Ticker

FinishCallback = Callable[[int, EndStatus, dict[str, float], RunRecorder, str | None], None]
"""``(run_id, status, metrics, recorder, reason)``; ``reason`` says why a run ended faulted or
e-stopped (None otherwise)."""

SETTLE_S = 0.6
"""After an abort or e-stop, the run ends this long after the command reached zero (s)."""
_ZERO = Twist2D(0.0, 0.0, 0.0)
_ORIGIN = Pose2D(0.0, 0.0, 0.0)


def _at_rest(c: Twist2D) -> bool:
    return abs(c.vx_m_s) < 1e-9 and abs(c.vy_m_s) < 1e-9 and abs(c.wz_rad_s) < 1e-9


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
        gc_between_runs: bool = False,
    ) -> None:
        """``gc_between_runs``: the process is the loop's own; see ``ticker.IdleCollector``."""
        self._driver = driver
        #: Jog and closed-loop commands are bounded at its walls (None: unbounded, for tests).
        self._arena = arena
        self._pose = pose_source
        self._use_geometry(geometry)
        self._on_finish = on_finish
        self._period = 1.0 / rate_hz
        self._clock = clock
        self._ticker = Ticker(self._period, clock)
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
        self._cmd = _ZERO
        self._jog = JogInput(jog_limits)
        self._jog_params = jog_limits  # the jog's limits under the session's accel and decel
        self._duty = self._zero
        self._planned_pose: Pose2D | None = None
        self._integrated_at: float | None = None
        self._last_estimate: Pose2D | None = None
        self._measured: Pose2D | None = None
        self._recorder: RunRecorder | None = None
        self._tick = 0
        self._last_fault: str | None = None
        self._link = LinkLoss()
        self._finisher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="omniball-finish")
        self._gc = IdleCollector() if gc_between_runs else None

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        if self._gc is not None:
            self._gc.take_over()
        self._thread = threading.Thread(target=self._run_loop, name="omniball-control", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._lock:
            if self._run_id is not None:
                self._finish(EndStatus.ABORTED)
        self._finisher.shutdown(wait=True)
        with contextlib.suppress(Exception):
            self._driver.stop()

    def set_geometry(self, geometry: DriveGeometry) -> None:
        with self._lock:
            if self._mode is not LoopMode.IDLE:
                raise LoopBusy("cannot change the geometry while the robot is moving")
            self._use_geometry(geometry)
            self._duty = self._zero

    def _use_geometry(self, geometry: DriveGeometry) -> None:
        """What the loop keeps per geometry rather than per tick."""
        self._geometry = geometry
        #: The robot's radius plus the pose margin (m).
        self._arena_radius_m = robot_radius_m(geometry) + POSE_MARGIN_M
        self._zero: tuple[float, ...] = (0.0,) * geometry.motor_count
        self._mixer = TwistMixer(geometry)

    def jog_write_times_s(self) -> list[float]:
        """Clock times (s) at which a jog from rest first wrote a non-zero setpoint."""
        with self._lock:
            return self._jog.write_times_s()

    def period_errors_s(self) -> list[float]:
        """Absolute period errors of the recent ticks (s), for benchmarks."""
        return self._ticker.errors_s()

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
            self._jog_params = self._jog.params(params)
            self._jog.begin()
            self._begin(run_id, "jog", recorder, LoopMode.JOG)
            self._planned_pose = self._measured

    def jog(self, vx: float, vy: float, wz: float, received_s: float | None = None) -> bool:
        """Set the normalised jog input (each in [-1, 1]). False if no jog session is active.

        ``received_s`` is when the message reached the server (``time.monotonic()``, the same
        clock in every process on Linux); the dead-man counts from it, so a message that waited
        in a queue does not extend it. None: now. A stamp in the future counts as now."""
        with self._lock:
            if self._mode is not LoopMode.JOG:
                return False
            self._jog.set(vx, vy, wz, received_s, self._clock())
            return True

    def jog_release(self) -> None:
        """The jog socket closed: stop now, as the dead-man does."""
        with self._lock:
            self._jog.release()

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
            self._duty = self._zero
            self._last_fault = "e-stop pressed"
            # Before the ESTOP command's round trip, so the loop's next tick finds the run
            # already settling instead of ending it on the e-stop tick.
            self._settle_after_estop(self._clock())
        self._driver.stop()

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
        self._cmd = _ZERO
        self._last_fault = None

    def _settle_after_estop(self, now: float) -> None:
        """Zero the command and end the active run as e-stopped once the robot has come to rest:
        the time the command would take to ramp to zero at the decel limits, plus SETTLE_S, so
        the record (and its final error) covers the stop and the resting robot."""
        cmd, self._cmd = self._cmd, _ZERO
        if self._run_id is None or (self._end_status is EndStatus.ESTOPPED and self._end_at is not None):
            return
        lim = self._params
        stop_s = max(
            math.hypot(cmd.vx_m_s, cmd.vy_m_s) / lim.linear.decel, abs(cmd.wz_rad_s) / lim.angular.decel
        )
        self._end_status = EndStatus.ESTOPPED
        self._mode = LoopMode.ABORTING
        self._end_at = now + stop_s + SETTLE_S

    def _run_loop(self) -> None:
        while not self._stop.is_set():
            now, _lateness = self._ticker.wait()
            try:
                self._step(now)
            except Exception as exc:
                with self._lock:
                    self._last_fault = f"control loop error: {exc}"
                    if self._run_id is not None:
                        self._finish(EndStatus.FAULTED)
                with contextlib.suppress(Exception):
                    self._driver.stop()
            if self._gc is not None and self._run_id is None:
                self._gc.idle_tick(now)

    def _step(self, now: float) -> None:
        with self._lock:
            self._tick += 1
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
            self._jog.note_write(duty, self._clock)
        status = self._driver.status()
        with self._lock:
            if self._run_id is None or self._recorder is None:
                return
            self._recorder.record(
                now - self._t0, self._planned_pose, self._cmd, duty, sample, status, self._t0
            )
            self._check_link(now, status)
            if self._end_at is not None and now >= self._end_at:
                self._finish(self._end_status)

    def _check_link(self, now: float, status: DriverStatus) -> None:
        self._link.observe(now, status.link)
        if self._end_at is not None and self._end_status is not EndStatus.COMPLETED:
            return  # already ending for a reason of its own
        if self._estopped or status.state is ControllerState.ESTOP:
            self._last_fault = "e-stop pressed" if self._estopped else "controller reports ESTOP"
            self._settle_after_estop(now)
        elif (lost := self._link.lost(now, status)) is not None:
            self._last_fault = lost
            self._end_status, self._end_at = EndStatus.FAULTED, now
            self._duty = self._zero

    def _compute_duty(self, now: float, sample: PoseSample | None) -> tuple[float, ...]:
        zero = self._zero
        if self._estopped or self._run_id is None:
            self._cmd = _ZERO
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
            self._jog_command(now, sample, dt)
        elif self._mode is LoopMode.ABORTING:
            self._cmd = limit_twist(self._cmd, _ZERO, self._params, dt)
            if _at_rest(self._cmd):
                if self._end_at is None:
                    self._end_at = now + SETTLE_S
                return zero
        return self._mixer.duty(self._cmd)

    def _jog_command(self, now: float, sample: PoseSample | None, dt: float) -> None:
        """This tick's jog command: the input through the limiter, to zero at once when the
        input is gone (see JOG_DEADMAN_S), bounded at the arena's walls."""
        jog = self._jog
        quiet = jog.quiet(now)
        cmd = _ZERO if quiet else limit_twist(self._cmd, jog.target, self._jog_params, dt)
        if self._arena is not None:
            estimate = self._planned_pose or self._last_estimate or _ORIGIN
            cmd = arena_bound(
                cmd, sample, estimate, now, self._arena, self._arena_radius_m, self._params, self._period
            )
        self._cmd = cmd
        self._integrate_planned(dt)
        moving = not (
            abs(cmd.vx_m_s) <= 1e-9 and abs(cmd.vy_m_s) <= 1e-9 and abs(cmd.wz_rad_s) <= 1e-9
        )
        if jog.idle_too_long(moving, quiet, now):
            self._end_status, self._end_at = EndStatus.COMPLETED, now

    def _integrate_planned(self, dt: float) -> None:
        # A jog has no plan; its "planned" pose is the commanded twist integrated from the
        # pose where the jog began, so operator runs compare like planned ones.
        # Without a pose a new jog goes on from where the last run or jog left the estimate.
        base = self._planned_pose or self._measured or self._last_estimate or _ORIGIN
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
        self._cmd = _ZERO
        # Where the robot is believed to be when there is no measured pose (the arena bound).
        self._last_estimate = self._planned_pose or self._last_estimate
        self._planned_pose = None
        if self._gc is not None:
            self._gc.due()  # between runs
        if run_id is None or recorder is None:
            return
        planned_s = source.duration_s if source is not None else None
        reason = self._last_fault if status in (EndStatus.FAULTED, EndStatus.ESTOPPED) else None
        on_finish = self._on_finish
        self._finisher.submit(
            lambda: on_finish(run_id, status, recorder.metrics(planned_s), recorder, reason)
        )
