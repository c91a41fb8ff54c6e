"""Virtual-clock simulation: host ↔ real protocol bytes ↔ ``FirmwareEmulator`` ↔ ``SimulatedRobot``,
watched by a ``SimulatedCamera``. No threads, no pty, no wall clock: time moves only when the
host calls ``advance``, so a run goes as fast as the Python allows (bench/sim_bench.py: the
real frames are COBS-coded by the ``cobs`` C extension and the per-tick messages are not
re-validated, so the robot, emulator and camera dominate) and is exactly repeatable for a
given seed.

``execute_open_loop`` streams a plan's duty through the link and measures the result with the
camera, the way the paper's experiments were measured (§VI–VII).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.drivers.errors import CommandRejected, HandshakeError, LinkError
from omniball.drivers.protocol import (
    DUTY_FULL_SCALE,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    Ack,
    Command,
    CommandCode,
    ControllerState,
    FrameReader,
    Nak,
    Telemetry,
    duty_to_counts,
    encode,
    encode_setpoint,
)
from omniball.drivers.sim.camera import SimulatedCamera
from omniball.drivers.sim.faults import FaultConfig
from omniball.drivers.sim.firmware import FirmwareEmulator
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.truth import TruthParams
from omniball.planner.errors import InvalidParameter
from omniball.planner.plan import Plan
from omniball.planner.state import Pose2D, tracking_error

FloatArray = npt.NDArray[np.float64]

_FULL = float(DUTY_FULL_SCALE)
COMMAND_TIMEOUT_S = 0.2
COMMAND_TRIES = 3
_POLL_S = 0.001


class LockstepLink:
    """A simulated robot behind a firmware emulator, driven byte for byte on a virtual clock.

    The host side speaks ``omniball.drivers.protocol``: commands and setpoints are encoded to wire
    frames and fed to the emulator; its output is parsed with a ``FrameReader``. ``seed``
    (default ``truth.seed``) seeds the slip noise, the camera noise and the fault injection.
    Time starts at 0 s and is in seconds.
    """

    def __init__(
        self,
        truth: TruthParams,
        *,
        seed: int | None = None,
        start_pose: Pose2D | None = None,
        telemetry_period_s: float = 0.01,
        watchdog_ms: int = 200,
        faults: FaultConfig | None = None,
    ) -> None:
        s = truth.seed if seed is None else seed
        self.robot = SimulatedRobot(truth, seed=s, pose=start_pose)
        self.emulator = FirmwareEmulator(
            self.robot,
            telemetry_period_s=telemetry_period_s,
            watchdog_ms=watchdog_ms,
            faults=faults,
            seed=s,
        )
        # A separate, fixed offset keeps camera noise independent of the slip noise stream.
        self.camera = SimulatedCamera.from_spec(self.robot, truth.camera, seed=s + 7919)
        self._now = 0.0
        self._reader = FrameReader()
        self._cmd_seq = 0
        self._sp_seq = 0
        self._telemetry: Telemetry | None = None
        self._replies: deque[Ack | Nak] = deque()
        self.telemetry_frames = 0
        self.setpoints_sent = 0
        self.emulator.advance(0.0)
        self.camera.update(0.0)

    @property
    def now_s(self) -> float:
        """Virtual time (s)."""
        return self._now

    @property
    def watchdog_ms(self) -> int:
        return self.emulator.watchdog_ms

    # --- host commands --------------------------------------------------------------------
    def hello(self) -> Ack:
        """HELLO; checks version, motor count and schema hash (HandshakeError if they differ)."""
        ack = self._command(CommandCode.HELLO)
        if ack.version != PROTOCOL_VERSION:
            raise HandshakeError(f"controller speaks protocol {ack.version}, host {PROTOCOL_VERSION}")
        if ack.motor_count != self.robot.motor_count:
            raise HandshakeError(
                f"controller has {ack.motor_count} motors, the robot {self.robot.motor_count}"
            )
        if ack.schema_hash != SCHEMA_HASH:
            raise HandshakeError(f"schema hash {ack.schema_hash:#010x}, host {SCHEMA_HASH:#010x}")
        return ack

    def arm(self) -> Ack:
        """ARM; CommandRejected if the controller refuses (latched fault, wrong state)."""
        return self._command(CommandCode.ARM)

    def disarm(self) -> Ack:
        return self._command(CommandCode.DISARM)

    def send_duty(self, duties: Sequence[float], *, enable: bool = True) -> int:
        """Send one SETPOINT with ``duties`` in [-1, 1] (clamped) per motor; returns its seq."""
        self._sp_seq = (self._sp_seq + 1) & 0xFFFF
        total = sum(duties)
        if total - total == 0.0:  # every duty finite: clamp and round inline, per tick
            counts = tuple([round((-1.0 if d < -1.0 else 1.0 if d > 1.0 else d) * _FULL) for d in duties])
        else:  # name the bad value
            counts = tuple([duty_to_counts(d) for d in duties])
        # encode_setpoint: seq is ours and every count is within ±DUTY_FULL_SCALE.
        frame = encode_setpoint(self._sp_seq, bool(enable), counts)
        self.emulator.receive(frame, self._now)
        self.setpoints_sent += 1
        return self._sp_seq

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` seconds pass; the camera captures at its exact frame times on the way."""
        if not (isinstance(dt_s, int | float) and math.isfinite(dt_s) and dt_s >= 0.0):
            raise InvalidParameter("dt_s", dt_s, "must be >= 0 and finite")
        target = self._now + float(dt_s)
        while True:
            nxt = self.camera.next_capture_s
            t = nxt if nxt is not None and nxt < target else target
            self.emulator.advance(t)
            self.camera.update(t)
            self._now = t
            if t >= target:
                break
        self._collect()

    def telemetry(self) -> Telemetry | None:
        """The newest TELEMETRY frame received, None before the first."""
        return self._telemetry

    def close(self) -> None:
        self.camera.close()

    # --- internals ------------------------------------------------------------------------
    def _collect(self) -> None:
        for msg in self._reader.feed(self.emulator.take_output()):
            if isinstance(msg, Telemetry):
                self._telemetry = msg
                self.telemetry_frames += 1
            elif isinstance(msg, Ack | Nak):
                self._replies.append(msg)

    def _reply_to(self, cmd: Command) -> Ack | Nak | None:
        while self._replies:
            reply = self._replies.popleft()
            if reply.seq == cmd.seq and reply.code == cmd.code:
                return reply
        return None

    def _command(self, code: CommandCode, arg: int = 0) -> Ack:
        self._cmd_seq = (self._cmd_seq + 1) & 0xFFFF
        cmd = Command(self._cmd_seq, code, arg)
        frame = encode(cmd)
        for _ in range(COMMAND_TRIES):
            # A retry repeats (seq, code, arg): the controller answers it without re-executing.
            self.emulator.receive(frame, self._now)
            self._collect()
            waited = 0.0
            reply = self._reply_to(cmd)
            while reply is None and waited < COMMAND_TIMEOUT_S:
                self.advance(_POLL_S)
                waited += _POLL_S
                reply = self._reply_to(cmd)
            if isinstance(reply, Nak):
                raise CommandRejected(code, reply.reason, reply.seq)
            if reply is not None:
                return reply
        raise LinkError(f"no reply to {code.name} after {COMMAND_TRIES} tries")


@dataclass(frozen=True, slots=True)
class ExecutionResult:
    """Outcome of one open-loop run, measured by the camera against the plan.

    Errors follow eq. 5 (position, m) and eq. 6 (heading, signed, wrapped, deg). ``final_*``
    use the mean of the camera samples captured in the last ``settle_window_s`` of the rest
    after the motion; ``true_final_*`` use the simulator's true pose (no camera). RMS and max
    compare each camera sample with the plan at the sample's capture time. Arrays have one
    element per camera sample: ``t_s`` is the capture time from the first setpoint (s).
    """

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


def _wrap(a: FloatArray) -> FloatArray:
    out: FloatArray = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return out


def execute_open_loop(
    plan: Plan,
    link: LockstepLink,
    *,
    dt_s: float | None = None,
    rest_s: float = 1.0,
    settle_window_s: float = 0.5,
) -> ExecutionResult:
    """Stream ``plan.samples.duty`` open loop through ``link`` and measure the run with its camera.

    HELLO, ARM (unless already armed), put the robot at the plan's start pose, then every
    ``dt_s`` (default ``plan.dt_s``) send one setpoint and advance ``dt_s``. The setpoint sent
    at time t is the plan's duty at ``t + dt_s`` (linearly interpolated in time): the robot
    ramps towards a commanded speed at its acceleration limit, so it has to be told the speed
    of the *end* of the interval; sending the duty of its start would lag the plan by one
    sample (1.1 cm at full speed). Then zero duty for ``rest_s`` seconds, and DISARM.
    """
    n = link.robot.motor_count
    if plan.geometry.motor_count != n:
        raise InvalidParameter(
            "plan.geometry", plan.geometry.name, f"has {plan.geometry.motor_count} motors, the robot {n}"
        )
    dt = plan.dt_s if dt_s is None else dt_s
    if not (isinstance(dt, int | float) and math.isfinite(dt) and 0.0 < dt < link.watchdog_ms / 1000.0):
        raise InvalidParameter("dt_s", dt, f"must be > 0 and below the {link.watchdog_ms} ms watchdog")
    for name, value in (("rest_s", rest_s), ("settle_window_s", settle_window_s)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
            raise InvalidParameter(name, value, "must be > 0 and finite")
    if link.hello().state is not ControllerState.ARMED:
        link.arm()
    link.robot.reset(plan.samples.pose(0))
    link.camera.drain()
    t0 = link.now_s
    sent0 = link.setpoints_sent
    steps = max(1, math.ceil(plan.duration_s / dt - 1e-9))
    lead = np.minimum((np.arange(steps) + 1.0) * dt, plan.duration_s)
    duty = np.column_stack([np.interp(lead, plan.samples.t_s, plan.samples.duty[:, i]) for i in range(n)])
    samples = []
    for row in duty.tolist():
        link.send_duty(row)
        link.advance(dt)
        samples += link.camera.drain()
    zero = [0.0] * n
    for _ in range(max(1, math.ceil(rest_s / dt - 1e-9))):
        link.send_duty(zero)
        link.advance(dt)
        samples += link.camera.drain()
    link.disarm()
    t_end = link.now_s - t0
    # Strictly after the start: a frame captured at t0 itself may predate the reset.
    samples = [s for s in samples if s.t_s > t0]
    if not samples:
        raise InvalidParameter("camera.rate_hz", 1.0 / dt, "no camera sample arrived during the run")

    t = np.array([s.t_s - t0 for s in samples])
    mx = np.array([s.pose.x_m for s in samples])
    my = np.array([s.pose.y_m for s in samples])
    mth = np.array([s.pose.heading_rad for s in samples])
    for a in (t, mx, my, mth):
        a.setflags(write=False)
    return measured_result(plan, t, mx, my, mth, t_end, link, link.setpoints_sent - sent0, settle_window_s)


def measured_result(
    plan: Plan,
    t: FloatArray,
    mx: FloatArray,
    my: FloatArray,
    mth: FloatArray,
    t_end: float,
    link: LockstepLink,
    sent: int,
    settle_window_s: float,
) -> ExecutionResult:
    """Metrics of a run from its camera samples (time since start (s), x, y (m), heading
    (rad)) against the plan: eq. 5 and 6 on the mean pose of the last ``settle_window_s``,
    and RMS/max position error at the capture times. Shared by open and closed loop."""
    px = np.interp(t, plan.samples.t_s, plan.samples.x_m)
    py = np.interp(t, plan.samples.t_s, plan.samples.y_m)
    pth = np.interp(t, plan.samples.t_s, plan.samples.heading_rad)
    pos_err = np.hypot(mx - px, my - py)
    head_err = _wrap(mth - pth)
    goal = plan.samples.pose(-1)
    last = t >= t_end - settle_window_s
    if not last.any():
        last = t >= t[-1]
    final = Pose2D(
        float(mx[last].mean()),
        float(my[last].mean()),
        goal.heading_rad + float(_wrap(mth[last] - goal.heading_rad).mean()),
    )
    e_xy, e_th = tracking_error(final, goal)
    true_final = link.robot.true_pose()
    te_xy, te_th = tracking_error(true_final, goal)
    for a in (px, py, pth, pos_err, head_err):
        a.setflags(write=False)
    return ExecutionResult(
        duration_s=plan.duration_s,
        final_position_error_m=e_xy,
        final_heading_error_deg=math.degrees(e_th),
        rms_position_error_m=float(np.sqrt(np.mean(pos_err * pos_err))),
        max_position_error_m=float(pos_err.max()),
        true_final_position_error_m=te_xy,
        true_final_heading_error_deg=math.degrees(te_th),
        final_pose=final,
        true_final_pose=true_final,
        setpoints_sent=sent,
        telemetry_frames=link.telemetry_frames,
        t_s=t,
        measured_x_m=mx,
        measured_y_m=my,
        measured_heading_rad=mth,
        planned_x_m=px,
        planned_y_m=py,
        planned_heading_rad=pth,
        position_error_m=pos_err,
        heading_error_rad=head_err,
    )
