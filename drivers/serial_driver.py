"""SerialMotorDriver: the omniball protocol over any pyserial URL or device path.

The port lifecycle (open + handshake, reader thread, reconnect with back-off, closing) is
``omniball.drivers.serial_link.SerialLink``; this module holds commands, setpoints and the decoded
messages. Threads: the link's reader and supervisor threads, and any number of caller threads.
Lock order is ``_write_lock`` then ``_lock``; never the other way round. Neither is reentrant:
holding ``_write_lock``, write with ``SerialLink.write_locked``, never ``SerialLink.write``.
"""

from __future__ import annotations

import math
import random
import statistics
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext, suppress
from types import TracebackType
from typing import Self

from omniball.drivers.errors import CommandRejected, DriverError, HandshakeError, InvalidField, LinkError
from omniball.drivers.motor_driver import DriverStatus, EchoTracker, LinkState, LinkStats
from omniball.drivers.protocol import (
    MAX_MOTORS,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    Ack,
    Command,
    CommandCode,
    ControllerState,
    Fault,
    Message,
    Nak,
    Setpoint,
    Telemetry,
    duty_to_counts,
    encode,
)
from omniball.drivers.serial_link import BACKOFF_MAX_S, BACKOFF_MIN_S, POLL_S, LinkHooks, SerialLink

# The back-off and poll constants were defined here before the link moved out: still importable.
__all__ = ["BACKOFF_MAX_S", "BACKOFF_MIN_S", "POLL_S", "STALE_PERIODS", "SerialMotorDriver"]

STALE_PERIODS = 3


class _Pending:
    """One outstanding COMMAND; the reader fills reply (or error) and sets done."""

    def __init__(self, code: CommandCode, epoch: int) -> None:
        self.code = code
        self.epoch = epoch
        self.done = threading.Event()
        self.reply: Ack | Nak | None = None
        self.error: DriverError | None = None


class SerialMotorDriver:
    """MotorDriver over a serial link. Without a successful arm() since the last
    (re)connect, send_duty() sends enable=0 zero setpoints instead of raising; while the
    link is down it drops setpoints silently (status() tells). Thread-safe."""

    def __init__(
        self,
        url: str,
        *,
        motor_count: int,
        baudrate: int = 115200,
        telemetry_period_s: float = 0.01,
        command_timeout_s: float = 0.05,
        command_retries: int = 5,
        reconnect: bool = True,
        clock: Callable[[], float] = time.monotonic,
        write_timeout_s: float = 0.1,
        rtt_window: int = 100,
    ) -> None:
        if type(motor_count) is not int or not 1 <= motor_count <= MAX_MOTORS:
            raise InvalidField("motor_count", motor_count, f"must be an int in 1..{MAX_MOTORS}")
        for name, value in (
            ("telemetry_period_s", telemetry_period_s),
            ("command_timeout_s", command_timeout_s),
            ("write_timeout_s", write_timeout_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise InvalidField(name, value, "must be > 0 and finite")
        for name, count, low in (("command_retries", command_retries, 0), ("rtt_window", rtt_window, 1)):
            if count < low:
                raise InvalidField(name, count, f"must be >= {low}")
        self.url = url
        self.motor_count = motor_count
        self._period_s = telemetry_period_s
        self._cmd_timeout_s = command_timeout_s
        self._cmd_retries = command_retries
        self._clock = clock
        # Shared with the link: a port change and the disarm it implies are one atomic step.
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._cmd_lock = threading.Lock()  # one ordinary COMMAND outstanding at a time
        self._closed = False
        self._armed = False
        self._epoch = 0  # bumped by disarm/estop/link loss: a late ARM ACK must not re-arm
        self._state: ControllerState | None = None
        self._faults = Fault.NONE
        self._telemetry: Telemetry | None = None
        self._telemetry_t: float | None = None
        self._pending: dict[int, _Pending] = {}
        # Random starts so a new session never collides with a seq the controller remembers.
        self._cmd_seq = random.getrandbits(16)
        self._sp_seq = random.getrandbits(16)
        self._tracker = EchoTracker(telemetry_period_s, rtt_window)
        self._retried = 0
        self._link = SerialLink(
            url,
            baudrate=baudrate,
            write_timeout_s=write_timeout_s,
            reconnect=reconnect,
            clock=clock,
            lock=self._lock,
            write_lock=self._write_lock,
            hooks=LinkHooks(
                attached_locked=self._attached_locked,
                detached_locked=self._detached_locked,
                handshake=self._handshake,
                received=self._dispatch,
            ),
        )

    # ------------------------------------------------------------ public API
    def connect(self) -> None:
        """Open the port, start the reader, HELLO; a controller found ARMED is DISARMED."""
        if self._closed:
            raise LinkError("driver is closed")
        self._link.open()  # no-op if connected, or the supervisor is already reconnecting

    def arm(self) -> None:
        ack = self._command(CommandCode.ARM)
        with self._lock:
            if not self._armed:
                raise DriverError(
                    f"ARM acknowledged in state {ack.state.name} but superseded "
                    "(disarm/estop/link loss meanwhile or controller not ARMED)"
                )

    def disarm(self) -> None:
        self._disable()
        self._send_setpoint(self._zeros())
        self._command(CommandCode.DISARM)

    def clear_fault(self) -> None:
        self._disable()
        self._command(CommandCode.CLEAR_FAULT)

    def set_watchdog(self, timeout_ms: int) -> None:
        """Set the controller's setpoint watchdog (the default is 200 ms)."""
        if isinstance(timeout_ms, bool) or not isinstance(timeout_ms, int) or timeout_ms < 1:
            raise InvalidField("timeout_ms", timeout_ms, "must be an int >= 1")
        self._command(CommandCode.SET_WATCHDOG, timeout_ms)

    def send_duty(self, duties: Sequence[float]) -> None:
        """Duty per motor in [-1, 1] (clamped); NaN/inf or a wrong length raise InvalidField."""
        if len(duties) != self.motor_count:
            raise InvalidField("duties", tuple(duties), f"must have {self.motor_count} items")
        counts = []
        for i, d in enumerate(duties):
            if not math.isfinite(d):
                raise InvalidField(f"duties[{i}]", d, "must be finite")
            counts.append(duty_to_counts(d))
        self._send_setpoint(tuple(counts))

    def stop(self) -> None:
        self._send_setpoint(self._zeros())

    def estop(self) -> None:
        """Disable locally, write a zero setpoint at once, then ESTOP (not queued behind
        another command). Raises LinkError if the ESTOP could not be confirmed."""
        self._disable()
        self._send_setpoint(self._zeros())
        self._command(CommandCode.ESTOP)

    def status(self) -> DriverStatus:
        now = self._clock()
        with self._lock:
            link = self._link.state
            if link is LinkState.CONNECTED:
                connected_t = self._link.connected_t
                ref = max(self._telemetry_t or connected_t, connected_t)
                if now - ref > STALE_PERIODS * self._period_s:
                    link = LinkState.STALE
            rtts = list(self._tracker.rtts_ms)
            stats = LinkStats(
                frames_sent=self._link.frames_sent,
                frames_received=self._link.frames.frames_ok,
                crc_errors=self._link.frames.frames_bad,
                commands_retried=self._retried,
                rtt_ms_last=self._tracker.rtt_ms_last,
                rtt_ms_p50=statistics.median(rtts) if rtts else None,
                setpoints_lost=self._tracker.lost,
                reconnects=self._link.reconnects,
            )
            age = None if self._telemetry_t is None else now - self._telemetry_t
            return DriverStatus(
                link, self._state, self._faults, self._telemetry, age,
                self._armed, stats, self._link.last_error,
            )  # fmt: skip

    def rtt_samples_ms(self) -> tuple[float, ...]:
        """The RTT window (newest last), for benchmarks."""
        with self._lock:
            return tuple(self._tracker.rtts_ms)

    def close(self) -> None:
        """Zero setpoint + DISARM (best effort, errors ignored), stop threads, close port."""
        if self._closed:
            return
        self._closed = True
        if self._link.has_port:
            self._disable()
            self._send_setpoint(self._zeros())
            with suppress(DriverError):  # best effort: the controller watchdog is the backstop
                self._command(CommandCode.DISARM)
        self._link.shutdown()

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ------------------------------------------------------------ commands and writes
    def _zeros(self) -> tuple[int, ...]:
        return (0,) * self.motor_count

    def _disable(self) -> None:
        with self._lock:
            self._armed = False
            self._epoch += 1

    def _command(self, code: CommandCode, arg: int = 0) -> Ack:
        """Send a COMMAND, wait for its ACK/NAK, retry with the same seq; NAK raises."""
        # ESTOP must not wait for a slot behind a retrying ARM; the controller's
        # duplicate cache only needs to cover the ordinary command.
        slot: AbstractContextManager[object] = (
            nullcontext() if code is CommandCode.ESTOP else self._cmd_lock
        )
        with slot:
            with self._lock:
                seq = self._cmd_seq
                self._cmd_seq = (seq + 1) & 0xFFFF
                pending = _Pending(code, self._epoch)
                self._pending[seq] = pending
            frame = encode(Command(seq, code, arg))
            try:
                for attempt in range(self._cmd_retries + 1):
                    if attempt:
                        with self._lock:
                            self._retried += 1
                    self._link.write(frame)
                    if pending.done.wait(self._cmd_timeout_s):
                        break
                else:
                    raise LinkError(
                        f"{code.name} seq {seq}: no ACK/NAK after {self._cmd_retries + 1} "
                        f"attempts of {self._cmd_timeout_s * 1e3:.0f} ms"
                    )
            finally:
                with self._lock:
                    self._pending.pop(seq, None)
        if pending.error is not None:
            raise pending.error
        reply = pending.reply
        if isinstance(reply, Nak):
            raise CommandRejected(reply.code, reply.reason, reply.seq)
        if reply is None:  # unreachable: done is only set with a reply or an error
            raise LinkError(f"{code.name} seq {seq}: no reply")
        return reply

    def _send_setpoint(self, counts: tuple[int, ...]) -> None:
        """Write one setpoint; enable and real duty only when armed. Never raises LinkError."""
        with self._write_lock:  # seq order on the wire == allocation order
            with self._lock:
                enable = self._armed
                seq = self._sp_seq
                self._sp_seq = (seq + 1) & 0xFFFF
            frame = encode(Setpoint(seq, enable, counts if enable else self._zeros()))
            try:
                self._link.write_locked(frame)
            except LinkError:
                return
            with self._lock:
                self._tracker.sent(seq, self._clock())

    # ------------------------------------------------------------ link hooks
    def _attached_locked(self) -> None:
        """A new port is in place (lock held): arming and echo tracking start afresh."""
        self._armed = False
        self._epoch += 1
        self._tracker.clear()

    def _detached_locked(self, why: str) -> Callable[[], None]:
        """The port is gone (lock held): disarm; the returned call fails waiting commands."""
        self._armed = False
        self._epoch += 1
        pending = list(self._pending.values())

        def fail_pending() -> None:  # run by the link once the lock is released
            for p in pending:
                p.error = LinkError(f"link to {self.url} lost while waiting for {p.code.name}: {why}")
                p.done.set()

        return fail_pending

    def _handshake(self) -> None:
        try:
            ack = self._command(CommandCode.HELLO)
        except LinkError as exc:
            foreign = self._link.frames.foreign_version
            if foreign is not None:
                raise HandshakeError(
                    f"HELLO mismatch: protocol version expected {PROTOCOL_VERSION}, "
                    f"got {foreign} (frames of another protocol version)"
                ) from exc
            raise
        wrong = [
            f"{name} expected {want}, got {got}"
            for name, want, got in (
                ("protocol version", PROTOCOL_VERSION, ack.version),
                ("motor_count", self.motor_count, ack.motor_count),
                ("schema_hash", f"{SCHEMA_HASH:#010x}", f"{ack.schema_hash:#010x}"),
            )
            if want != got
        ]
        if wrong:
            raise HandshakeError(f"HELLO mismatch on {self.url}: " + "; ".join(wrong))
        if ack.state is ControllerState.ARMED:  # armed by a previous session: not ours
            self._command(CommandCode.DISARM)

    def _dispatch(self, msgs: list[Message], now: float) -> None:
        for msg in msgs:
            if isinstance(msg, Telemetry):
                with self._lock:
                    self._telemetry, self._telemetry_t = msg, now
                    self._state, self._faults = msg.state, msg.faults
                    if msg.state is not ControllerState.ARMED:
                        self._armed = False  # watchdog trip, estop or reboot: re-arm needed
                    self._tracker.echoed(msg.last_seq, now, msg.time_us)
            elif isinstance(msg, Ack | Nak):
                self._on_reply(msg)

    def _on_reply(self, reply: Ack | Nak) -> None:
        with self._lock:
            pending = self._pending.get(reply.seq)
            if pending is None or pending.code is not reply.code or pending.done.is_set():
                return  # answer to an already-answered retry, or not ours
            if isinstance(reply, Ack):
                self._state, self._faults = reply.state, reply.faults
                if (
                    reply.code is CommandCode.ARM
                    and reply.state is ControllerState.ARMED
                    and pending.epoch == self._epoch
                ):
                    self._armed = True
            pending.reply = reply
        pending.done.set()
