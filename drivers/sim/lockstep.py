"""The virtual-clock link: host ↔ real protocol bytes ↔ ``FirmwareEmulator`` ↔
``SimulatedRobot``, watched by a ``SimulatedCamera``. No threads, no pty, no wall clock: time
moves only when the host calls ``advance``, so a run goes as fast as the Python allows
(bench/sim_bench.py: the real frames are COBS-coded by the ``cobs`` C extension and the
per-tick messages are not re-validated, so the robot, emulator and camera dominate) and is
exactly repeatable for a given seed.

Runs are streamed through it by ``omniball.server.lab.virtual_clock`` (the same run sources
as the live control loop).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

from omniball.drivers.errors import CommandRejected, HandshakeError, LinkError
from omniball.drivers.motor_driver import DriverStatus, LinkState, LinkStats
from omniball.drivers.protocol import (
    DUTY_FULL_SCALE,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    Ack,
    Command,
    CommandCode,
    Fault,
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
from omniball.planner.state import Pose2D

_FULL = float(DUTY_FULL_SCALE)
COMMAND_TIMEOUT_S = 0.2
COMMAND_TRIES = 3
_POLL_S = 0.001
_REAL = (int, float)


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
        self._telemetry_at_s = 0.0
        self._armed = False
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
        ack = self._command(CommandCode.ARM)
        self._armed = True
        return ack

    def disarm(self) -> Ack:
        return self._command(CommandCode.DISARM)

    def send_duty(self, duties: Sequence[float], *, enable: bool = True) -> int:
        """Send one SETPOINT with ``duties`` in [-1, 1] (clamped) per motor; returns its seq."""
        self._sp_seq = (self._sp_seq + 1) & 0xFFFF
        total = sum(duties)
        if total - total != 0.0:  # some duty is not finite: name it
            counts = tuple([duty_to_counts(d) for d in duties])
        elif min(duties, default=0.0) >= -1.0 and max(duties, default=0.0) <= 1.0:  # per tick
            counts = tuple(map(round, map(_FULL.__rmul__, duties)))  # duty_to_counts, mapped
        else:  # clamp and round inline
            counts = tuple([round((-1.0 if d < -1.0 else 1.0 if d > 1.0 else d) * _FULL) for d in duties])
        # encode_setpoint: seq is ours and every count is within ±DUTY_FULL_SCALE.
        frame = encode_setpoint(self._sp_seq, bool(enable), counts)
        self.emulator.receive(frame, self._now)
        self.setpoints_sent += 1
        return self._sp_seq

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` seconds pass; the camera captures at its exact frame times on the way."""
        if not (isinstance(dt_s, _REAL) and 0.0 <= dt_s < math.inf):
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

    def status(self) -> DriverStatus:
        """The link as a driver reports it: always connected; state, faults and applied duty
        from the newest telemetry, its age (s) from when the host collected it."""
        tel = self._telemetry
        return DriverStatus(
            link=LinkState.CONNECTED,
            state=tel.state if tel is not None else None,
            faults=tel.faults if tel is not None else Fault.NONE,
            telemetry=tel,
            telemetry_age_s=self._now - self._telemetry_at_s if tel is not None else None,
            armed_since_connect=self._armed,
            stats=LinkStats(frames_sent=self.setpoints_sent, frames_received=self.telemetry_frames),
        )

    def close(self) -> None:
        self.camera.close()

    # --- internals ------------------------------------------------------------------------
    def _collect(self) -> None:
        for msg in self._reader.feed(self.emulator.take_output()):
            if isinstance(msg, Telemetry):
                self._telemetry = msg
                self._telemetry_at_s = self._now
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
