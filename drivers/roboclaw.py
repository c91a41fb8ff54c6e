"""RoboClawDriver: a MotorDriver on Basicmicro RoboClaw controllers, through ``basicmicro``.

Several 2-channel RoboClaws share one packet-serial bus (addresses 0x80-0x87); a motor map
(:mod:`omniball.drivers.roboclaw_map`) says which channel drives which ball. Every duty setpoint
becomes one ``DutyM1M2`` (cmd 34, ±32767) per address, or in speed mode one ``SpeedM1M2``
(cmd 37, encoder counts/s = duty x the ball's counts/s at full duty). After the writes come
reads, round robin: ``GetEncoders`` (78) of one address every cycle, and ``ReadError`` (90)
or ``ReadPWMs`` (48) of one address. A bus worker thread runs one such cycle per setpoint,
so the caller never waits on the wire and the newest setpoint wins.

The link watchdog is the RoboClaw's serial timeout (cmd 14 ``SetTimeout``, 100 ms units:
the basicmicro docstring wrongly calls it an encoder timeout), set at connect on every
address to the smallest step >= ``watchdog_s``. The bus carries packets only when a setpoint
arrives, so a host that goes silent stops the motors within that timeout. RoboClaw has no
arming: ARMED is the driver's (zero duty until ``arm()`` since the last connect), and so are
the latched ESTOP and LINK (a gap between setpoints longer than the timeout while armed: the
controller has stopped). The controllers' error bits map onto :class:`Fault`; those with no
Fault bit (temperature, battery high, logic battery) are named in ``DriverStatus.detail``.
"""

from __future__ import annotations

import logging
import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Any, Self

import serial
from basicmicro.exceptions import BasicmicroError
from omniball.drivers.errors import CommandRejected, DriverError, HandshakeError, InvalidField, LinkError
from omniball.drivers.motor_driver import DriverStatus, LinkState, LinkStats
from omniball.drivers.protocol import (
    CommandCode,
    ControllerState,
    Fault,
    NakReason,
    Telemetry,
    duty_to_counts,
)
from omniball.drivers.roboclaw_bus import Bus, map_errors, timeout_steps
from omniball.drivers.roboclaw_map import MotorChannel, addresses_of
from omniball.drivers.serial_link import BACKOFF_MAX_S, BACKOFF_MIN_S

__all__ = ["RoboClawDriver", "map_errors", "timeout_steps"]
logging.getLogger("basicmicro").setLevel(logging.CRITICAL)  # failures are reported by status()

POLL_S = 0.02
HANDSHAKE_TRIES = 3  # ReadVersion calls (each with basicmicro's retries) before giving up
LOST_AFTER_FAILURES = 3
STALE_S = 0.1
_U32 = 1 << 32


class RoboClawDriver:
    """MotorDriver over RoboClaws on one bus; duties are fractions in [-1, 1] per ball (the
    order of ``motors``). Thread-safe; ``bus_lock`` serialises the wire, ``_lock`` the state."""

    def __init__(
        self,
        url: str,
        *,
        motors: Sequence[MotorChannel],
        baudrate: int = 115200,
        speed_counts_per_s: Sequence[float] | None = None,
        watchdog_s: float = 0.2,
        reply_timeout_s: float = 0.05,
        retries: int = 2,
        reconnect: bool = True,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not motors:
            raise InvalidField("motors", motors, "must map at least one ball")
        if speed_counts_per_s is not None and len(speed_counts_per_s) != len(motors):
            raise InvalidField("speed_counts_per_s", speed_counts_per_s, f"must have {len(motors)} items")
        self.url = url
        self.motors = tuple(motors)
        self.motor_count = len(self.motors)
        self.addresses = addresses_of(self.motors)
        self.timeout_steps = timeout_steps(watchdog_s)
        self._speed = None if speed_counts_per_s is None else tuple(float(c) for c in speed_counts_per_s)
        self._bus = Bus(url, baudrate, reply_timeout_s, retries)
        self._baudrate = baudrate
        self._reconnect = reconnect
        self._clock = clock
        self._lock = threading.Lock()
        self.bus_lock = threading.Lock()
        self._tick = threading.Event()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._link = LinkState.DISCONNECTED
        self._connected_t = 0.0
        self._armed = False
        self._armed_t = 0.0
        self._latched = Fault.NONE  # ESTOP / LINK, the driver's own until clear_fault
        self._ctrl_faults: dict[int, tuple[Fault, tuple[str, ...]]] = {}
        self._duty = (0,) * self.motor_count  # requested, counts, ball order
        self._enc = [0] * self.motor_count
        self._pwm = [0] * self.motor_count
        self._read_t: float | None = None
        self._last_ok: dict[int, float] = {}  # address -> last answered packet (clock s)
        #: When the newest answered packet started on the wire (clock s; for measurements).
        self.last_sent_s = 0.0
        self._cycle = 0
        self._failures = 0
        self._n = dict.fromkeys(("sent", "answered", "failed", "lost", "reconnects"), 0)
        self._rtts: deque[float] = deque(maxlen=100)
        self._last_error: str | None = None

    # ------------------------------------------------------------ MotorDriver
    def connect(self) -> None:
        """Open the bus, ReadVersion every address, set the serial timeout, zero the motors."""
        if self._closed:
            raise LinkError("driver is closed")
        if self._thread is not None:
            return
        self._open_and_handshake()
        self._thread = threading.Thread(target=self._run, name="roboclaw-bus", daemon=True)
        self._thread.start()

    def arm(self) -> None:
        with self._lock:
            if self._link is not LinkState.CONNECTED:
                raise LinkError(f"cannot arm: the RoboClaw link is {self._link.value}")
            if self._faults_locked()[0] != Fault.NONE or self._detail_locked():
                raise CommandRejected(CommandCode.ARM, NakReason.LATCHED, 0)
            self._armed = True
            self._armed_t = self._clock()

    def disarm(self) -> None:
        with self._lock:
            self._check_silence_locked(self._clock())
            self._armed = False
        self.stop()

    def clear_fault(self) -> None:
        with self._lock:
            self._armed = False
            self._latched = Fault.NONE

    def send_duty(self, duties: Sequence[float]) -> None:
        if len(duties) != self.motor_count:
            raise InvalidField("duties", tuple(duties), f"must have {self.motor_count} items")
        counts = []
        for i, d in enumerate(duties):
            if not math.isfinite(d):
                raise InvalidField(f"duties[{i}]", d, "must be finite")
            counts.append(duty_to_counts(d))
        with self._lock:
            self._check_silence_locked(self._clock())
            self._duty = tuple(counts)
        self._tick.set()

    def stop(self) -> None:
        with self._lock:
            self._check_silence_locked(self._clock())
            self._duty = (0,) * self.motor_count
        self._tick.set()

    def estop(self) -> None:
        """Latch ESTOP and write zero duty to every address now (not after the bus worker's
        cycle). Raises LinkError if an address did not acknowledge; the latch holds anyway."""
        with self._lock:
            self._armed = False
            self._latched |= Fault.ESTOP
            self._duty = (0,) * self.motor_count
        failed = [a for a in self.addresses if not self._write_duty(a, 0, 0, speed=False)]
        if failed:
            raise LinkError("e-stop zero duty not acknowledged by " + ", ".join(f"{a:#04x}" for a in failed))

    def status(self) -> DriverStatus:
        now = self._clock()
        with self._lock:
            self._check_silence_locked(now)
            link = self._link
            if link is LinkState.CONNECTED and now - (self._read_t or self._connected_t) > STALE_S:
                link = LinkState.STALE
            faults, _ = self._faults_locked()
            tel = None
            if self._read_t is not None:
                tel = Telemetry(0, round((self._read_t - self._connected_t) * 1e6) % _U32,
                                tuple(self._enc), tuple(self._pwm), faults, self._state_locked())  # fmt: skip
            rtts = list(self._rtts)
            stats = LinkStats(
                frames_sent=self._n["sent"], frames_received=self._n["answered"],
                crc_errors=self._n["failed"], rtt_ms_last=rtts[-1] if rtts else None,
                rtt_ms_p50=statistics.median(rtts) if rtts else None,
                setpoints_lost=self._n["lost"], reconnects=self._n["reconnects"],
            )  # fmt: skip
            return DriverStatus(
                link, self._state_locked() if self._read_t is not None else None, faults, tel,
                None if self._read_t is None else now - self._read_t, self._armed, stats,
                self._last_error, self._detail_locked(),
            )  # fmt: skip

    def close(self) -> None:
        """Zero every motor (best effort), stop the worker, close the port. Idempotent."""
        if self._closed:
            return
        self._closed = True
        with self._lock:
            self._armed = False
            up = self._link is not LinkState.DISCONNECTED
        self._closing.set()
        self._tick.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if up:
            for a in self.addresses:
                self._write_duty(a, 0, 0, speed=False)
        with self.bus_lock:
            self._bus.close()
        with self._lock:
            self._link = LinkState.DISCONNECTED

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------ state
    def _check_silence_locked(self, now: float) -> None:
        """Armed, and a unit heard nothing valid past its serial timeout: it has stopped its
        motors, so LINK latches. Checked by every call (the first after a frozen host wins)."""
        if not self._armed or self._link is not LinkState.CONNECTED:
            return
        # From the arming at the earliest: a timeout while disarmed stopped zero duty.
        heard = min(self._last_ok.get(a, self._connected_t) for a in self.addresses)
        quiet = now - max(heard, self._armed_t)
        if quiet > self.timeout_steps / 10:
            self._armed = False
            self._latched |= Fault.LINK

    def _faults_locked(self) -> tuple[Fault, tuple[str, ...]]:
        faults = self._latched
        for f, _ in self._ctrl_faults.values():
            faults |= f
        return faults, self._detail_locked()

    def _detail_locked(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(n for _, names in self._ctrl_faults.values() for n in names))

    def _state_locked(self) -> ControllerState:
        faults = self._faults_locked()[0]
        if faults & Fault.ESTOP:
            return ControllerState.ESTOP
        if faults != Fault.NONE or self._detail_locked():
            return ControllerState.FAULT
        return ControllerState.ARMED if self._armed else ControllerState.DISARMED

    # ------------------------------------------------------------ the bus
    def _call(self, what: str, fn: Callable[..., Any], *args: int | float) -> Any:
        """One transaction under bus_lock; None if it failed (counted, the link maybe lost)."""
        t0 = self._clock()
        with self.bus_lock:
            try:
                result = fn(*args)
            except (BasicmicroError, serial.SerialException, OSError) as exc:
                result, error = None, f"{what}: {exc}"
            else:
                ok = result if isinstance(result, bool) else bool(result[0])
                error = "" if ok else f"{what}: no valid answer"
                result = result if ok else None
        with self._lock:
            self._n["sent"] += 1
            if result is None:
                self._n["failed"] += 1
                self._failures += 1
                self._last_error = f"{error} on {self.url}"
            else:
                self._n["answered"] += 1
                self._failures = 0
                if args and isinstance(args[0], int):
                    self._last_ok[args[0]] = self._clock()  # feeds that unit's serial timeout
                    self.last_sent_s = t0
                self._rtts.append((self._clock() - t0) * 1e3)
        return result

    def _write_duty(self, addr: int, m1: int, m2: int, *, speed: bool) -> bool:
        fn = self._bus.SpeedM1M2 if speed else self._bus.DutyM1M2
        return self._call(f"{'SpeedM1M2' if speed else 'DutyM1M2'} {addr:#04x}", fn, addr, m1, m2) is not None

    def _open_and_handshake(self) -> None:
        with self._lock:
            self._link = LinkState.CONNECTING
        with self.bus_lock:
            opened = self._bus.Open()
        if not opened:
            self._drop(f"cannot open {self.url}: {self._bus.open_error}")
            raise LinkError(f"cannot open {self.url}: {self._bus.open_error}")
        for addr in self.addresses:
            answered = any(
                self._call(f"ReadVersion {addr:#04x}", self._bus.ReadVersion, addr) is not None
                for _ in range(HANDSHAKE_TRIES)
            )
            if not answered:
                why = (
                    f"RoboClaw {addr:#04x} did not answer ReadVersion (cmd 21) on {self.url} at "
                    f"{self._baudrate} baud: check its address, packet serial mode and baud rate"
                )
                self._drop(why)
                raise HandshakeError(why)
            steps = self.timeout_steps / 10 + 0.001  # basicmicro sends int(seconds * 10)
            if self._call(f"SetTimeout {addr:#04x}", self._bus.SetTimeout, addr, steps) is None or not (
                self._write_duty(addr, 0, 0, speed=False)
            ):
                why = self._last_error or f"RoboClaw {addr:#04x}: setup failed"
                self._drop(why)
                raise LinkError(why)
        with self._lock:
            self._armed = False
            self._ctrl_faults.clear()
            self._read_t = None
            self._connected_t = self._clock()
            self._failures = 0
            self._link = LinkState.CONNECTED

    def _drop(self, why: str) -> None:
        with self.bus_lock:
            self._bus.close()
        with self._lock:
            self._link = LinkState.DISCONNECTED
            self._armed = False
            self._last_error = why

    def _run(self) -> None:
        delay = BACKOFF_MIN_S
        while not self._closing.is_set():
            with self._lock:
                up = self._link is LinkState.CONNECTED
            if not up:
                if not self._reconnect or self._closing.wait(delay):
                    return
                try:
                    self._open_and_handshake()
                except DriverError:
                    delay = min(delay * 2, BACKOFF_MAX_S)
                    continue
                delay = BACKOFF_MIN_S
                with self._lock:
                    self._n["reconnects"] += 1
                continue
            if self._tick.wait(POLL_S):
                self._tick.clear()
                if not self._closing.is_set():
                    self._bus_cycle()
            with self._lock:
                lost = self._failures >= LOST_AFTER_FAILURES
            if lost:
                self._drop(f"link to {self.url} lost: {self._last_error}")

    def _bus_cycle(self) -> None:
        now = self._clock()
        with self._lock:
            self._check_silence_locked(now)
            duty = self._duty if self._armed else (0,) * self.motor_count
        for addr in self.addresses:
            pair = [0, 0]
            for i, m in enumerate(self.motors):
                if m.address == addr:
                    value = duty[i] * m.sign
                    if self._speed is not None:
                        value = round(value / 32767 * self._speed[i])
                    pair[m.channel - 1] = value
            if not self._write_duty(addr, pair[0], pair[1], speed=self._speed is not None and any(pair)):
                with self._lock:
                    self._n["lost"] += 1
        self._read_cycle()

    def _read_cycle(self) -> None:
        # One read per cycle keeps a cycle to len(addresses) + 1 packets: encoders every other
        # cycle (address by address), between them ReadError and ReadPWMs in turn.
        n = len(self.addresses)
        k, self._cycle = self._cycle, self._cycle + 1
        addr = other = self.addresses[(k // 2) % n]
        enc = err = pwm = None
        if k % 2 == 0:
            enc = self._call(f"GetEncoders {addr:#04x}", self._bus.GetEncoders, addr)
        elif (k // (2 * n)) % 2 == 0:
            err = self._call(f"ReadError {other:#04x}", self._bus.ReadError, other)
        else:
            pwm = self._call(f"ReadPWMs {other:#04x}", self._bus.ReadPWMs, other)
        with self._lock:
            for i, m in enumerate(self.motors):
                if enc is not None and m.address == addr:
                    raw = int(enc[m.channel])
                    self._enc[i] = (raw - _U32 if raw & 0x80000000 else raw) * m.sign
                if pwm is not None and m.address == other:
                    self._pwm[i] = max(-32767, min(32767, int(pwm[m.channel]) * m.sign))
            if err is not None:
                self._ctrl_faults[other] = map_errors(int(err[1]) & 0xFFFF)
                if self._ctrl_faults[other] != (Fault.NONE, ()):
                    self._armed = False
            if enc is not None or err is not None or pwm is not None:
                self._read_t = self._clock()
