"""Controller side of the omniball serial protocol, as a pure, clock-free state machine.

`FirmwareEmulator` never reads a clock: every call that can change state takes `now_s`
(seconds on any monotonic time base chosen by the caller). Bytes from the host go into
`receive`, time passes through `advance`, and bytes for the host come out of `take_output`.
The physics live in a `Plant`; `NullPlant` is a trivial one for tests (both in
``plant_coupling``, re-exported here, with ``step_plant``).

It implements docs/protocol.md §4 (states, commands, duplicates, setpoints, watchdog,
telemetry). Choices that document leaves to the firmware:

- The watchdog is checked at its exact deadline on the caller's time base, and the plant
  is stepped in sub-steps of at most MAX_SUBSTEP_S, so a trip zeroes the duty on time.
- A stale setpoint (not newer than the last accepted seq, equal included) is ignored
  entirely: it neither changes the duty nor feeds the watchdog.
- CLEAR_FAULT from ARMED also disarms (it always ends in DISARMED).
- reset_mid_frame(): half a telemetry frame goes out, then the controller reboots with
  Fault.RESET set (ARM refused, LATCHED, until HELLO or CLEAR_FAULT). power_on() is the
  same reboot without RESET and with the output queue lost (a clean power-up, e.g. a
  replug). Encoders and time_us count from the last boot.
- UNKNOWN_COMMAND is never sent: protocol.FrameReader drops a frame with an unknown code.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, fields
from operator import sub as _sub

from omniball.drivers.protocol import (
    DUTY_FULL_SCALE,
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
    NakReason,
    Setpoint,
    encode,
    encode_telemetry,
    seq_newer,
)
from omniball.drivers.sim.faults import FaultCommands, FaultConfig, FaultCounters, FaultInjector, TxQueue
from omniball.drivers.sim.plant_coupling import MAX_SUBSTEP_S as MAX_SUBSTEP_S
from omniball.drivers.sim.plant_coupling import NullPlant as NullPlant
from omniball.drivers.sim.plant_coupling import Plant as Plant
from omniball.drivers.sim.plant_coupling import step_plant as step_plant

WATCHDOG_MIN_MS = 20
WATCHDOG_MAX_MS = 5000
_TIME_EPS_S = 1e-9  # boot + k * period rounds differently from a caller's running sum
_S = ControllerState


@dataclass(frozen=True, slots=True)
class FirmwareCounters:
    """Event counts since construction (they survive reboots); `injected` = fault injection.

    tx_frames_overflowed: refused by a full output queue; telemetry_superseded: stale
    telemetry dropped under wire backpressure (see take_output).
    """

    frames_rx_ok: int
    frames_rx_bad: int
    rx_bytes_dropped: int
    setpoints_accepted: int
    setpoints_stale: int
    setpoints_wrong_motor_count: int
    commands_executed: int
    commands_duplicate: int
    messages_unexpected: int
    telemetry_sent: int
    watchdog_trips: int
    resets: int
    tx_frames_overflowed: int
    telemetry_superseded: int
    injected: FaultCounters


_DERIVED = ("frames_rx_ok", "frames_rx_bad", "rx_bytes_dropped", "tx_frames_overflowed",
            "telemetry_superseded", "injected")  # fmt: skip


# Encoder counts wrap to int32 on the wire: ((x + 2**31) mod 2**32) - 2**31.
_I32, _U32 = 1 << 31, (1 << 32) - 1
_REAL = (int, float)
_PER_COUNT = float(DUTY_FULL_SCALE).__rtruediv__  # c ↦ c / DUTY_FULL_SCALE


class FirmwareEmulator(FaultCommands):
    """The motor controller's protocol state machine; time is always passed in.

    Thread-safe: every public method holds an internal lock, so a link thread can drive it
    while another thread injects faults or reads state. The first receive/advance call
    sets the boot time.
    """

    def __init__(
        self,
        plant: Plant,
        *,
        telemetry_period_s: float = 0.01,
        watchdog_ms: int = 200,
        faults: FaultConfig | None = None,
        seed: int = 0,
    ) -> None:
        n = plant.motor_count
        if not (isinstance(n, int) and 1 <= n <= MAX_MOTORS):
            raise ValueError(f"plant.motor_count={n!r}: must be an int in 1..{MAX_MOTORS}")
        p = telemetry_period_s
        if not (isinstance(p, int | float) and math.isfinite(p) and 0.001 <= p <= 10.0):
            raise ValueError(f"telemetry_period_s={p!r}: must be finite and in [0.001, 10]")
        if not (isinstance(watchdog_ms, int) and WATCHDOG_MIN_MS <= watchdog_ms <= WATCHDOG_MAX_MS):
            rule = f"must be an int in {WATCHDOG_MIN_MS}..{WATCHDOG_MAX_MS}"
            raise ValueError(f"watchdog_ms={watchdog_ms!r}: {rule}")
        self._lock = threading.RLock()
        self._plant = plant
        self._whole_span = bool(getattr(plant, "steps_any_span", False))  # see step_plant
        self._n = n
        self._period_s = float(p)
        self._default_watchdog_ms = watchdog_ms
        self._injector = FaultInjector(faults, seed=seed)
        self._tx = TxQueue(self._injector)
        self._now_s: float | None = None
        own = (f.name for f in fields(FirmwareCounters) if f.name not in _DERIVED)
        self._c = dict.fromkeys(own, 0)
        self._reader = FrameReader()
        self._duty_counts = self._zero_counts = (0,) * n
        self._duty_float: tuple[float, ...] = (0.0,) * n
        # Per-boot state, (re)initialised by _reboot().
        self._state: ControllerState
        self._faults: Fault
        self._last_seq: int | None
        self._wd_ref_s: float
        self._watchdog_ms: int
        self._last_cmd: tuple[int, int, int] | None
        self._last_reply: bytes
        self._boot_s: float
        self._tel_index: int
        self._encoder_offset: tuple[int, ...]
        self._reboot(Fault.NONE)

    # --- host-facing I/O -----------------------------------------------------------------
    def receive(self, data: bytes, now_s: float) -> None:
        """Handle bytes from the host at now_s (time is first advanced to now_s)."""
        with self._lock:
            if now_s != self._now_s:  # at the same time there is nothing to step or fire
                self.advance(now_s)
            raw = bytes(data) if self._injector.clean else self._injector.corrupt_rx(bytes(data))
            for msg in self._reader.feed(raw):
                self._handle(msg)

    def advance(self, now_s: float) -> None:
        """Step the plant to now_s, firing watchdog and telemetry events in time order."""
        with self._lock:
            last = self._now_s
            if not (isinstance(now_s, _REAL) and -math.inf < now_s < math.inf):
                raise ValueError(f"now_s={now_s!r}: must be finite")
            if last is None:
                self._now_s = self._boot_s = float(now_s)
                return
            if now_s < last:
                raise ValueError(f"now_s={now_s!r}: must not be earlier than {last!r}")
            t = float(last)
            while True:
                t_tel = self._boot_s + self._tel_index * self._period_s
                # _watchdog_deadline_s inline (once or twice per event):
                t_wd = self._wd_ref_s + self._watchdog_ms / 1000.0 if self._state is _S.ARMED else math.inf
                t_evt = t_tel if t_tel < t_wd else t_wd
                if t_evt > now_s + _TIME_EPS_S:
                    break
                t = self._step_plant_to(t, t_evt if t_evt < now_s else now_s)
                if t_wd <= t_evt and self._state is _S.ARMED:
                    self._trip_watchdog()
                if t_tel <= t_evt:
                    self._tel_index += 1
                    self._c["telemetry_sent"] += 1
                    self._tx.push(self._telemetry_frame(), t, telemetry=True)
            self._step_plant_to(t, float(now_s))

    def take_output(self, max_bytes: int | None = None) -> bytes:
        """Whole frames due for the host by the current time, after drop/garble injection.

        max_bytes: passed by a wire-limited caller (the pty link) as the room in its TX
        FIFO; stale telemetry is then superseded instead of queueing up (TxQueue.take).
        """
        with self._lock:
            now = self._now_s if self._now_s is not None else -math.inf
            return self._tx.take(now, max_bytes)

    def next_event_s(self) -> float:
        """The earliest time at which advance() has work: telemetry, the watchdog deadline or
        a delayed frame coming due (a real-time driver sleeps until then)."""
        with self._lock:
            if self._now_s is None:
                return -math.inf
            t_tel = self._boot_s + self._tel_index * self._period_s
            return min(t_tel, self._watchdog_deadline_s(), self._tx.next_release_s(self._now_s))

    # --- runtime fault commands (inject_garble & co. come from FaultCommands) ----------
    def inject_fault(self, fault: Fault) -> None:
        """Latch `fault` (e.g. OVERCURRENT) as if the hardware raised it: FAULT, duty zero."""
        with self._lock:
            if fault == Fault.NONE:
                return
            self._faults |= fault
            if self._state is not _S.ESTOP:
                self._state = _S.FAULT
            self._zero_duty()

    def reset_mid_frame(self) -> None:
        """Send the first half of a telemetry frame, then reboot with Fault.RESET set."""
        with self._lock:
            frame = self._telemetry_frame()
            self._tx.push(frame[: len(frame) // 2], self._now())
            self._c["resets"] += 1
            self._reboot(Fault.RESET)

    def power_on(self) -> None:
        """Reboot to the power-on state without Fault.RESET; pending output is lost."""
        with self._lock:
            self._tx.clear()
            self._c["resets"] += 1
            self._reboot(Fault.NONE)

    # --- observable state ----------------------------------------------------------------
    @property
    def state(self) -> ControllerState:
        return self._state

    @property
    def faults(self) -> Fault:
        return self._faults

    @property
    def applied_duty(self) -> tuple[float, ...]:
        """Duty driving the plant, in [-1, 1] per motor."""
        return self._duty_float

    @property
    def applied_duty_counts(self) -> tuple[int, ...]:
        """Duty driving the plant, in int16 counts (±DUTY_FULL_SCALE = ±100 %)."""
        return self._duty_counts

    @property
    def watchdog_ms(self) -> int:
        return self._watchdog_ms

    @property
    def motor_count(self) -> int:
        return self._n

    @property
    def last_seq(self) -> int | None:
        """Seq of the newest accepted setpoint since boot/HELLO, None if there is none."""
        return self._last_seq

    @property
    def now_s(self) -> float | None:
        """The latest time passed in, None before the first call."""
        return self._now_s

    @property
    def counters(self) -> FirmwareCounters:
        with self._lock:
            r = self._reader
            return FirmwareCounters(
                frames_rx_ok=r.frames_ok,
                frames_rx_bad=r.frames_bad,
                rx_bytes_dropped=r.bytes_dropped,
                tx_frames_overflowed=self._tx.overflowed,
                telemetry_superseded=self._tx.telemetry_superseded,
                injected=self._injector.counters,
                **self._c,
            )

    # --- internals -----------------------------------------------------------------------
    def _reboot(self, faults: Fault) -> None:
        self._reader.reset()  # a partial frame is lost; the reader's counters are kept
        self._state = _S.DISARMED
        self._faults = faults
        self._zero_duty()
        self._last_seq = None
        self._wd_ref_s = self._boot_s = self._now()
        self._watchdog_ms = self._default_watchdog_ms
        self._last_cmd = None
        self._last_reply = b""
        self._tel_index = 1
        self._encoder_offset = self._plant.encoder_counts()

    def _now(self) -> float:
        return self._now_s if self._now_s is not None else 0.0

    def _watchdog_deadline_s(self) -> float:
        if self._state is not _S.ARMED:
            return math.inf
        return self._wd_ref_s + self._watchdog_ms / 1000.0

    def _step_plant_to(self, now_s: float, t_s: float) -> float:
        """Hold the duty from ``now_s`` (the time now) to ``t_s`` if later; the time after."""
        span = t_s - now_s
        if span > 0.0:
            if self._whole_span:  # step_plant's first case, without its lookup per span
                self._plant.step(self._duty_float, span)
            else:
                step_plant(self._plant, self._duty_float, span)
            self._now_s = now_s = t_s
        return now_s

    def _set_duty(self, counts: tuple[int, ...]) -> None:
        # The same duty keeps its tuple (the plant knows it by identity). counts_to_duty mapped
        # (the same quotient): one Python call per motor per setpoint would be a third of this.
        if counts != self._duty_counts:
            self._duty_counts, self._duty_float = counts, tuple(map(_PER_COUNT, counts))

    def _zero_duty(self) -> None:
        self._set_duty(self._zero_counts)

    def _trip_watchdog(self) -> None:
        self._zero_duty()
        self._state = _S.FAULT
        self._faults |= Fault.LINK
        self._c["watchdog_trips"] += 1

    def _telemetry_frame(self) -> bytes:
        """This tick's TELEMETRY frame, packed straight from the state (valid by construction:
        no Telemetry message is built per tick)."""
        enc = tuple(map(_sub, self._plant.encoder_counts(), self._encoder_offset))
        if not (min(enc) >= -_I32 and max(enc) < _I32):  # beyond int32: wrap
            enc = tuple([((e + _I32) & _U32) - _I32 for e in enc])
        return encode_telemetry(
            self._last_seq if self._last_seq is not None else 0,
            round((self._now() - self._boot_s) * 1e6) % (1 << 32),
            enc,  # offsets from the same plant: a count of values but motor_count fails the pack
            self._duty_counts,
            self._faults,
            self._state,
        )

    def _handle(self, msg: Message) -> None:
        if isinstance(msg, Setpoint):
            self._handle_setpoint(msg)
        elif isinstance(msg, Command):
            key = (msg.seq, int(msg.code), msg.arg)
            if key == self._last_cmd:  # a retry: same answer, not executed again
                self._c["commands_duplicate"] += 1
            else:
                self._c["commands_executed"] += 1
                self._last_reply = encode(self._execute(msg))
                self._last_cmd = key
            self._tx.push(self._last_reply, self._now())
        else:
            self._c["messages_unexpected"] += 1

    def _handle_setpoint(self, sp: Setpoint) -> None:
        if len(sp.duty) != self._n:
            self._c["setpoints_wrong_motor_count"] += 1
            return
        if self._last_seq is not None and not seq_newer(sp.seq, self._last_seq):
            self._c["setpoints_stale"] += 1
            return
        self._c["setpoints_accepted"] += 1
        self._last_seq = sp.seq
        self._wd_ref_s = self._now()
        if self._state is _S.ARMED and sp.enable:
            self._set_duty(sp.duty)  # Setpoint already validated each to ±DUTY_FULL_SCALE
        else:
            self._zero_duty()

    def _execute(self, cmd: Command) -> Ack | Nak:
        code, seq = cmd.code, cmd.seq
        if code == CommandCode.HELLO:
            self._faults &= ~Fault.RESET
            self._last_seq = None
            return Ack(seq, code, self._state, self._faults, PROTOCOL_VERSION, self._n, SCHEMA_HASH)
        if code == CommandCode.ARM:
            if self._faults != Fault.NONE:
                return Nak(seq, code, NakReason.LATCHED)
            if self._state is not _S.DISARMED:
                return Nak(seq, code, NakReason.BAD_STATE)
            self._state = _S.ARMED
            self._wd_ref_s = self._now()
            self._zero_duty()
        elif code == CommandCode.DISARM:
            if self._state is _S.ARMED:  # in FAULT/ESTOP an ACKed no-op
                self._state = _S.DISARMED
                self._zero_duty()
        elif code == CommandCode.CLEAR_FAULT:
            self._faults = Fault.NONE
            self._state = _S.DISARMED
            self._zero_duty()
        elif code == CommandCode.SET_WATCHDOG:
            if not WATCHDOG_MIN_MS <= cmd.arg <= WATCHDOG_MAX_MS:
                return Nak(seq, code, NakReason.BAD_ARGUMENT)
            self._watchdog_ms = cmd.arg
        elif code == CommandCode.ESTOP:
            self._state = _S.ESTOP
            self._faults |= Fault.ESTOP
            self._zero_duty()
        else:  # unreachable with protocol.FrameReader; a future code gets an answer
            return Nak(seq, code, NakReason.UNKNOWN_COMMAND)
        return Ack(seq, code, self._state, self._faults)
