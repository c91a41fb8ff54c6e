"""SerialMotorDriver: the omniball protocol over any pyserial URL or device path.

Threads: a reader thread (sole reader and sole closer of ports), an optional supervisor
thread (reconnects with back-off), and any number of caller threads. Lock order is
``_write_lock`` then ``_lock``; never the other way round.
"""

from __future__ import annotations

import io
import math
import random
import select
import statistics
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext, suppress
from types import TracebackType
from typing import Protocol, Self

import serial

from drivers.errors import CommandRejected, DriverError, HandshakeError, InvalidField, LinkError
from drivers.motor_driver import DriverStatus, EchoTracker, LinkState, LinkStats
from drivers.protocol import (
    MAX_MOTORS,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    Ack,
    Command,
    CommandCode,
    ControllerState,
    Fault,
    FrameReader,
    Message,
    Nak,
    Setpoint,
    Telemetry,
    duty_to_counts,
    encode,
)

BACKOFF_MIN_S = 0.05
BACKOFF_MAX_S = 1.0
STALE_PERIODS = 3
POLL_S = 0.02  # reader wake-up period: bounds close() latency and unplug detection


class _Port(Protocol):
    in_waiting: int

    def read(self, size: int) -> bytes: ...
    def write(self, data: bytes) -> int | None: ...
    def close(self) -> None: ...
    def fileno(self) -> int: ...


class _Pending:
    """One outstanding COMMAND; the reader fills reply (or error) and sets done."""

    def __init__(self, code: CommandCode, epoch: int) -> None:
        self.code = code
        self.epoch = epoch
        self.done = threading.Event()
        self.reply: Ack | Nak | None = None
        self.error: DriverError | None = None


def _fileno(port: _Port) -> int | None:
    try:
        return port.fileno()
    except (OSError, io.UnsupportedOperation, AttributeError):
        return None  # loop://, socket:// ... : poll in_waiting instead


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
        self._baudrate = baudrate
        self._period_s = telemetry_period_s
        self._cmd_timeout_s = command_timeout_s
        self._cmd_retries = command_retries
        self._reconnect = reconnect
        self._clock = clock
        self._write_timeout_s = write_timeout_s
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._write_lock = threading.Lock()
        self._cmd_lock = threading.Lock()  # one ordinary COMMAND outstanding at a time
        self._closing = threading.Event()
        self._lost = threading.Event()
        self._closed = False
        self._running = False
        self._threads: list[threading.Thread] = []
        self._port: _Port | None = None
        self._to_close: list[_Port] = []
        self._link = LinkState.DISCONNECTED
        self._connected_t = 0.0
        self._armed = False
        self._epoch = 0  # bumped by disarm/estop/link loss: a late ARM ACK must not re-arm
        self._state: ControllerState | None = None
        self._faults = Fault.NONE
        self._telemetry: Telemetry | None = None
        self._telemetry_t: float | None = None
        self._last_error: str | None = None
        self._frames = FrameReader()
        self._pending: dict[int, _Pending] = {}
        # Random starts so a new session never collides with a seq the controller remembers.
        self._cmd_seq = random.getrandbits(16)
        self._sp_seq = random.getrandbits(16)
        self._tracker = EchoTracker(telemetry_period_s, rtt_window)
        self._frames_sent = 0
        self._retried = 0
        self._reconnects = 0

    # ------------------------------------------------------------ public API
    def connect(self) -> None:
        """Open the port, start the reader, HELLO; a controller found ARMED is DISARMED."""
        if self._closed:
            raise LinkError("driver is closed")
        if self._port is not None or (self._running and self._reconnect):
            return  # connected, or the supervisor is already reconnecting
        self._closing.clear()
        self._start_thread(self._reader_loop, "serial-reader")
        try:
            self._open_and_handshake()
        except DriverError:
            self._shutdown()
            raise
        self._running = True
        if self._reconnect:
            self._start_thread(self._supervise, "serial-reconnect")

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
            link = self._link
            if link is LinkState.CONNECTED:
                ref = max(self._telemetry_t or self._connected_t, self._connected_t)
                if now - ref > STALE_PERIODS * self._period_s:
                    link = LinkState.STALE
            rtts = list(self._tracker.rtts_ms)
            stats = LinkStats(
                frames_sent=self._frames_sent,
                frames_received=self._frames.frames_ok,
                crc_errors=self._frames.frames_bad,
                commands_retried=self._retried,
                rtt_ms_last=self._tracker.rtt_ms_last,
                rtt_ms_p50=statistics.median(rtts) if rtts else None,
                setpoints_lost=self._tracker.lost,
                reconnects=self._reconnects,
            )
            age = None if self._telemetry_t is None else now - self._telemetry_t
            return DriverStatus(
                link, self._state, self._faults, self._telemetry, age,
                self._armed, stats, self._last_error,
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
        if self._port is not None:
            self._disable()
            self._send_setpoint(self._zeros())
            with suppress(DriverError):  # best effort: the controller watchdog is the backstop
                self._command(CommandCode.DISARM)
        self._shutdown()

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
                    self._write(frame)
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

    def _write(self, data: bytes) -> None:
        with self._write_lock:
            self._write_locked(data)

    def _write_locked(self, data: bytes) -> None:
        """Write one frame; the caller holds _write_lock. Raises LinkError."""
        port = self._port
        if port is None:
            raise LinkError(f"not connected to {self.url}")
        try:
            port.write(data)
        except serial.SerialTimeoutException as exc:
            # Not a disconnect: pyserial raises this after a complete write too, when the
            # thread was descheduled past write_timeout. Treat the frame as maybe lost.
            with self._lock:
                self._last_error = f"write timeout on {self.url}: {exc}"
            return
        except (serial.SerialException, OSError) as exc:
            self._link_lost(port, f"write failed: {exc}")
            raise LinkError(f"write to {self.url} failed: {exc}") from exc
        with self._lock:
            self._frames_sent += 1

    def _send_setpoint(self, counts: tuple[int, ...]) -> None:
        """Write one setpoint; enable and real duty only when armed. Never raises LinkError."""
        with self._write_lock:  # seq order on the wire == allocation order
            with self._lock:
                enable = self._armed
                seq = self._sp_seq
                self._sp_seq = (seq + 1) & 0xFFFF
            frame = encode(Setpoint(seq, enable, counts if enable else self._zeros()))
            try:
                self._write_locked(frame)
            except LinkError:
                return
            with self._lock:
                self._tracker.sent(seq, self._clock())

    # ------------------------------------------------------------ connection lifecycle
    def _start_thread(self, target: Callable[[], None], name: str) -> None:
        self._threads = [t for t in self._threads if t.is_alive()]
        if any(t.name == name for t in self._threads):
            return
        thread = threading.Thread(target=target, name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    def _open_and_handshake(self) -> None:
        with self._lock:
            self._link = LinkState.CONNECTING
        try:
            port: _Port = serial.serial_for_url(
                self.url, baudrate=self._baudrate, timeout=0, write_timeout=self._write_timeout_s
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            with self._lock:
                self._link = LinkState.DISCONNECTED
                self._last_error = f"cannot open {self.url}: {exc}"
            raise LinkError(f"cannot open {self.url}: {exc}") from exc
        with self._lock:
            if self._closing.is_set():  # close() ran while we were opening
                self._to_close.append(port)
                raise LinkError("driver closed during connect")
            self._port = port
            self._armed = False
            self._epoch += 1
            self._connected_t = self._clock()
            self._tracker.clear()
            self._frames.foreign_version = None
            self._cond.notify_all()
        try:
            self._handshake()
        except DriverError as exc:
            self._link_lost(port, str(exc))
            raise
        with self._lock:
            if self._port is port:
                self._link = LinkState.CONNECTED

    def _handshake(self) -> None:
        try:
            ack = self._command(CommandCode.HELLO)
        except LinkError as exc:
            foreign = self._frames.foreign_version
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

    def _link_lost(self, port: _Port, why: str) -> None:
        with self._lock:
            if self._port is not port:
                return
            self._port = None
            self._to_close.append(port)
            self._link = LinkState.DISCONNECTED
            self._armed = False
            self._epoch += 1
            self._last_error = why
            pending = list(self._pending.values())
            self._cond.notify_all()
        for p in pending:
            p.error = LinkError(f"link to {self.url} lost while waiting for {p.code.name}: {why}")
            p.done.set()
        self._lost.set()

    def _supervise(self) -> None:
        delay = BACKOFF_MIN_S
        while not self._closing.is_set():
            with self._lock:
                up = self._port is not None
            if up:  # _lost only wakes us early; the port check is authoritative
                delay = BACKOFF_MIN_S
                self._lost.wait(POLL_S * 5)
                self._lost.clear()
                continue
            if self._closing.wait(delay):
                return
            try:
                self._open_and_handshake()
            except DriverError:
                delay = min(delay * 2, BACKOFF_MAX_S)
                continue
            with self._lock:
                self._reconnects += 1

    def _shutdown(self) -> None:
        self._running = False
        self._closing.set()
        self._lost.set()
        with self._lock:
            if self._port is not None:
                self._to_close.append(self._port)
                self._port = None
            self._link = LinkState.DISCONNECTED
            self._cond.notify_all()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._close_detached()

    def _close_detached(self) -> None:
        with self._lock:
            ports, self._to_close = self._to_close, []
        for port in ports:
            with self._write_lock, suppress(serial.SerialException, OSError):
                port.close()

    # ------------------------------------------------------------ reader thread
    def _reader_loop(self) -> None:
        port: _Port | None = None
        fd: int | None = None
        while not self._closing.is_set():
            with self._lock:
                if self._port is not port:
                    port = self._port
                    fd = None if port is None else _fileno(port)
                    self._frames.reset()
                if port is None:
                    self._cond.wait(POLL_S)
            self._close_detached()  # only this thread closes: no fd reuse under select()
            if port is None:
                continue
            try:
                data = self._read_some(port, fd)
            except (serial.SerialException, OSError) as exc:
                self._link_lost(port, f"read failed: {exc}")
                continue
            if data:
                self._dispatch(self._frames.feed(data), self._clock())

    @staticmethod
    def _read_some(port: _Port, fd: int | None) -> bytes:
        # Never read(n) with n > available: it would wait for all n bytes (pyserial#216).
        if fd is None:
            waiting = port.in_waiting
            if waiting:
                return port.read(waiting)
            time.sleep(0.001)
            return b""
        ready, _, _ = select.select([fd], [], [], POLL_S)
        if not ready:
            return b""
        # Readable with nothing waiting = hang-up; read(1) (timeout=0) then raises.
        return port.read(max(1, port.in_waiting))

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
