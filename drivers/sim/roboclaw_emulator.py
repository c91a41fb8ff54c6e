"""RoboClaw packet serial, controller side: a clock-free emulator of RoboClaws on one bus.

Written from the RoboClaw user manual's packet-serial chapter (and checked against the
``basicmicro`` library, the tests' host): every packet starts with the unit's address
(0x80-0x87) and a command byte. A write command carries its data (big-endian) and a CRC-16
(poly 0x1021, init 0, XMODEM) over address, command and data, and is answered with one 0xFF
byte; a read command is the address and the command only, and the answer is the data
followed by a CRC-16 over address, command and that data. A packet with a wrong CRC, for
another address, or whose bytes are more than 10 ms apart is dropped without an answer.

Several units share the bus (``addresses``); unit k drives the plant's motors 2k (M1) and
2k+1 (M2); a channel past the plant's motor count drives nothing. The serial timeout (cmd 14,
in 100 ms units, 0 = off, the factory setting) stops a unit's motors when no valid packet
for it has arrived for that long. The emulator has no PID: a speed command (cmd 35-37,
signed encoder counts/s) becomes duty = speed / ``qpps`` (the QPPS of Motion Studio's
velocity settings). Error bits (:meth:`inject_error`) other than the warnings stop the motors
while they are set, as the controller does. Faults on the byte streams come from
:mod:`omniball.drivers.sim.faults` (garble, drop, delay, silence); unplug is the link's.

Like :class:`omniball.drivers.sim.firmware.FirmwareEmulator` it never reads a clock (``now_s`` is
passed in) and it is served in real time by :class:`omniball.drivers.sim.wire_link.WireFirmware`.
"""

from __future__ import annotations

import math
import struct
import threading
from collections.abc import Sequence
from dataclasses import dataclass

from omniball.drivers.cobs import crc16_xmodem
from omniball.drivers.sim.faults import FaultCommands, FaultConfig, FaultInjector, TxQueue
from omniball.drivers.sim.firmware import Plant, step_plant
from omniball.drivers.sim.truth import TruthParams

BUS_ADDRESSES = range(0x80, 0x88)
INTER_BYTE_GAP_S = 0.010
"""A packet whose bytes are further apart than this is dropped (the manual's 10 ms)."""
DUTY_MAX = 32767
ACK = b"\xff"
DEFAULT_VERSION = "USB Roboclaw 2x7a v4.2.8 (emulated)\n"

# Error word of ReadError (cmd 90): errors in the low 16 bits, warnings in the high 16.
ERR_ESTOP = 0x0001
ERR_TEMP = 0x0002
ERR_TEMP2 = 0x0004
ERR_MBAT_HIGH = 0x0008
ERR_LBAT_HIGH = 0x0010
ERR_LBAT_LOW = 0x0020
ERR_CURRENT_M1 = 0x1000
ERR_CURRENT_M2 = 0x2000
ERR_MBAT_LOW = 0x4000
ERRORS_MASK = 0xFFFF

# Write commands: data layout after address and command (struct, big-endian).
_WRITES: dict[int, str] = {
    14: ">B",  # SetTimeout, 100 ms units
    20: "",  # ResetEncoders
    22: ">i",  # SetEncM1
    23: ">i",  # SetEncM2
    32: ">h",  # DutyM1
    33: ">h",  # DutyM2
    34: ">hh",  # DutyM1M2
    35: ">i",  # SpeedM1
    36: ">i",  # SpeedM2
    37: ">ii",  # SpeedM1M2
}
_READS = frozenset({15, 16, 17, 18, 19, 21, 24, 25, 48, 78, 82, 90, 108})


@dataclass(frozen=True, slots=True)
class RoboClawCounters:
    """Packet counts on the bus since construction (they survive power cycles)."""

    packets_ok: int
    crc_errors: int
    gap_drops: int
    bytes_skipped: int
    other_address: int
    timeouts: int


class _Unit:
    """One RoboClaw's state: two channels, their encoders, the serial timeout and errors."""

    def __init__(self, address: int, motors: tuple[int | None, int | None]) -> None:
        self.address = address
        self.motors = motors
        self.duty = [0, 0]  # applied, ±DUTY_MAX
        self.timeout_ds = 0
        self.last_valid_s = 0.0
        self.errors = 0
        self.enc_offset = [0, 0]
        self.speed = [0.0, 0.0]  # counts/s, measured
        self.speed_ref: tuple[float, list[int]] | None = None
        self.timed_out_s: float | None = None  # when the serial timeout last stopped it
        self.last_packet_s: float | None = None


class RoboClawEmulator(FaultCommands):
    """RoboClaws at ``addresses`` on one packet-serial bus, driving ``plant``. Thread-safe."""

    def __init__(
        self,
        plant: Plant,
        *,
        addresses: Sequence[int] = (0x80, 0x81),
        qpps: float = 12_000.0,
        main_battery_v: float = 12.0,
        logic_battery_v: float = 5.0,
        version: str = DEFAULT_VERSION,
        faults: FaultConfig | None = None,
        seed: int = 0,
    ) -> None:
        addrs = tuple(addresses)
        if not addrs or len(set(addrs)) != len(addrs) or any(a not in BUS_ADDRESSES for a in addrs):
            raise ValueError(f"addresses={addrs!r}: must be distinct, each in 0x80..0x87")
        if not (math.isfinite(qpps) and qpps > 0):
            raise ValueError(f"qpps={qpps!r}: must be > 0 and finite")
        self._lock = threading.RLock()
        self._plant = plant
        n = plant.motor_count
        self._units = {
            a: _Unit(a, (2 * k if 2 * k < n else None, 2 * k + 1 if 2 * k + 1 < n else None))
            for k, a in enumerate(addrs)
        }
        self._qpps = float(qpps)
        self._mbat_dv = round(main_battery_v * 10)
        self._lbat_dv = round(logic_battery_v * 10)
        self._version = version.encode("ascii") + b"\x00"
        self._injector = FaultInjector(faults, seed=seed)
        self._tx = TxQueue(self._injector)
        self._now_s: float | None = None
        self._rx = bytearray()
        self._rx_last_s = -math.inf
        self._c = dict.fromkeys(
            ("packets_ok", "crc_errors", "gap_drops", "bytes_skipped", "other_address", "timeouts"), 0
        )
        self.power_on()

    # --- host-facing I/O (the WireEmulator protocol) -----------------------------------
    def receive(self, data: bytes, now_s: float) -> None:
        """Handle bus bytes arriving at now_s (time is first advanced to now_s)."""
        with self._lock:
            self.advance(now_s)
            if self._rx and now_s - self._rx_last_s > INTER_BYTE_GAP_S:
                self._c["gap_drops"] += 1  # the host paused mid-packet: the controller resyncs
                self._rx.clear()
            self._rx_last_s = now_s
            self._rx += self._injector.corrupt_rx(bytes(data))
            self._parse()

    def advance(self, now_s: float) -> None:
        """Step the plant to now_s, stopping a unit at its serial-timeout deadline."""
        with self._lock:
            if not math.isfinite(now_s):
                raise ValueError(f"now_s={now_s!r}: must be finite")
            if self._now_s is None:
                self._now_s = float(now_s)
                for u in self._units.values():
                    u.last_valid_s = self._now_s
                return
            if now_s < self._now_s:
                raise ValueError(f"now_s={now_s!r}: must not be earlier than {self._now_s!r}")
            while True:
                t_evt = self._timeout_deadline_s()
                if t_evt > now_s:
                    break
                self._step_to(t_evt)
                for u in self._units.values():
                    if self._deadline_of(u) <= t_evt:
                        u.duty = [0, 0]
                        u.timed_out_s = t_evt
                        self._c["timeouts"] += 1
            self._step_to(float(now_s))

    def take_output(self, max_bytes: int | None = None) -> bytes:
        """Answers due for the host, after drop/garble injection."""
        with self._lock:
            now = self._now_s if self._now_s is not None else -math.inf
            return self._tx.take(now, max_bytes)

    def next_event_s(self) -> float:
        """The next serial-timeout deadline or delayed answer coming due (inf if none)."""
        with self._lock:
            if self._now_s is None:
                return -math.inf
            return min(self._timeout_deadline_s(), self._tx.next_release_s(self._now_s))

    def power_on(self) -> None:
        """Power-cycle every unit: motors off, timeout off, encoders zero, errors clear."""
        with self._lock:
            self._tx.clear()
            self._rx.clear()
            counts = self._plant.encoder_counts()
            for u in self._units.values():
                u.duty = [0, 0]
                u.timeout_ds = 0
                u.errors = 0
                u.enc_offset = [counts[m] if m is not None else 0 for m in u.motors]
                u.speed = [0.0, 0.0]
                u.speed_ref = None
                u.last_valid_s = self._now_s if self._now_s is not None else 0.0

    # --- fault injection and observation -------------------------------------------------
    def inject_error(self, address: int, bits: int) -> None:
        """Set ReadError bits on the unit at ``address`` (errors stop its motors)."""
        with self._lock:
            unit = self._units[address]
            unit.errors |= bits
            if unit.errors & ERRORS_MASK:
                unit.duty = [0, 0]

    def clear_error(self, address: int) -> None:
        """The condition behind every error bit of ``address`` has gone."""
        with self._lock:
            self._units[address].errors = 0

    def applied_duty(self, address: int) -> tuple[int, int]:
        """The duty (±32767) the unit at ``address`` applies to M1 and M2 now."""
        with self._lock:
            d = self._units[address].duty
            return d[0], d[1]

    def timed_out_at_s(self, address: int) -> float | None:
        """When the serial timeout last stopped the unit at ``address`` (caller's clock)."""
        with self._lock:
            return self._units[address].timed_out_s

    def timeout_s(self, address: int) -> float:
        """The unit's serial timeout (s); 0 = off."""
        with self._lock:
            return self._units[address].timeout_ds / 10.0

    @property
    def addresses(self) -> tuple[int, ...]:
        return tuple(self._units)

    @property
    def counters(self) -> RoboClawCounters:
        with self._lock:
            return RoboClawCounters(**self._c)

    # --- internals -----------------------------------------------------------------------
    def _deadline_of(self, u: _Unit) -> float:
        if u.timeout_ds == 0 or u.duty == [0, 0]:
            return math.inf
        return u.last_valid_s + u.timeout_ds / 10.0

    def _timeout_deadline_s(self) -> float:
        return min((self._deadline_of(u) for u in self._units.values()), default=math.inf)

    def _step_to(self, t_s: float) -> None:
        assert self._now_s is not None  # noqa: S101 (set by the first advance)
        span = t_s - self._now_s
        if span <= 0.0:
            return
        duty = [0.0] * self._plant.motor_count
        for u in self._units.values():
            for ch, m in enumerate(u.motors):
                if m is not None:
                    duty[m] = u.duty[ch] / DUTY_MAX
        step_plant(self._plant, duty, span)
        self._now_s = t_s
        self._measure_speeds()

    def _encoders(self, u: _Unit) -> list[int]:
        counts = self._plant.encoder_counts()
        return [
            _wrap_i32(counts[m] - u.enc_offset[ch]) if m is not None else 0 for ch, m in enumerate(u.motors)
        ]

    def _measure_speeds(self) -> None:
        now = self._now_s or 0.0
        for u in self._units.values():
            enc = self._encoders(u)
            ref = u.speed_ref
            if ref is None:
                u.speed_ref = (now, enc)
            elif now - ref[0] >= 0.01:  # a 10 ms window, like the controller's speed sampling
                u.speed = [(e - r) / (now - ref[0]) for e, r in zip(enc, ref[1], strict=True)]
                u.speed_ref = (now, enc)

    def _parse(self) -> None:
        buf = self._rx
        while len(buf) >= 2:
            if buf[0] not in BUS_ADDRESSES:
                del buf[0]  # not a packet start: skip to the next address byte
                self._c["bytes_skipped"] += 1
                continue
            addr, cmd = buf[0], buf[1]
            if cmd in _READS:
                del buf[:2]
                self._answer_read(addr, cmd)
                continue
            layout = _WRITES.get(cmd)
            if layout is None:
                del buf[0]  # unknown command: resync on the next address byte
                self._c["bytes_skipped"] += 1
                continue
            size = 2 + struct.calcsize(layout) + 2
            if len(buf) < size:
                return  # wait for the rest (or the 10 ms gap)
            packet = bytes(buf[:size])
            del buf[:size]
            if crc16_xmodem(packet[:-2]) != struct.unpack(">H", packet[-2:])[0]:
                self._c["crc_errors"] += 1
                continue
            unit = self._units.get(addr)
            if unit is None:
                self._c["other_address"] += 1
                continue
            self._c["packets_ok"] += 1
            unit.last_valid_s = self._now_s or 0.0
            self._execute(unit, cmd, struct.unpack(layout, packet[2:-2]) if layout else ())
            self._tx.push(ACK, self._now_s or 0.0)

    def _execute(self, u: _Unit, cmd: int, args: tuple[int, ...]) -> None:
        stopped = bool(u.errors & ERRORS_MASK)
        if cmd == 14:
            u.timeout_ds = args[0]
        elif cmd == 20:
            u.enc_offset = [e + o for e, o in zip(self._encoders(u), u.enc_offset, strict=True)]
        elif cmd in (22, 23):
            ch = cmd - 22
            u.enc_offset[ch] += self._encoders(u)[ch] - args[0]
        elif cmd in (32, 33, 34, 35, 36, 37):
            values = [self._to_duty(v, cmd >= 35) for v in args]
            channels = (0, 1) if cmd in (34, 37) else ((cmd - 32) % 3,)
            for ch, v in zip(channels, values, strict=True):
                u.duty[ch] = 0 if stopped else v

    def _to_duty(self, value: int, speed: bool) -> int:
        if speed:  # no PID here: the speed as a fraction of QPPS
            value = round(value / self._qpps * DUTY_MAX)
        return max(-DUTY_MAX, min(DUTY_MAX, value))

    def _answer_read(self, addr: int, cmd: int) -> None:
        unit = self._units.get(addr)
        if unit is None:
            self._c["other_address"] += 1
            return
        self._c["packets_ok"] += 1
        unit.last_valid_s = self._now_s or 0.0
        data = self._read_data(unit, cmd)
        self._tx.push(data + struct.pack(">H", crc16_xmodem(bytes((addr, cmd)) + data)), self._now_s or 0.0)

    def _read_data(self, u: _Unit, cmd: int) -> bytes:
        if cmd == 21:
            return self._version
        if cmd == 15:
            return struct.pack(">B", u.timeout_ds)
        enc = self._encoders(u)
        if cmd in (16, 17):
            ch = cmd - 16
            return struct.pack(">iB", enc[ch], 0x02 if u.duty[ch] < 0 else 0x00)  # bit 1: backwards
        speeds = [round(s) for s in u.speed]
        if cmd in (18, 19):
            ch = cmd - 18
            return struct.pack(">IB", abs(speeds[ch]), 0x01 if speeds[ch] < 0 else 0x00)  # bit 0: backwards
        if cmd == 24:
            return struct.pack(">H", self._mbat_dv)
        if cmd == 25:
            return struct.pack(">H", self._lbat_dv)
        if cmd == 48:
            return struct.pack(">hh", *(round(d / DUTY_MAX * 32767) for d in u.duty))
        if cmd == 78:
            return struct.pack(">ii", *enc)
        if cmd == 82:
            return struct.pack(">H", 250)  # 25.0 °C
        if cmd == 90:
            return struct.pack(">I", u.errors)
        return struct.pack(">ii", *speeds)  # 108 GetSpeeds


def roboclaw_bus(plant: Plant, truth: TruthParams, *, seed: int = 0) -> RoboClawEmulator:
    """RoboClaws at 0x80, 0x81, ... (two motors each) for ``plant``, whose QPPS is the
    plant's encoder counts/s at full duty (its counts per metre over the duty gain)."""
    units = (plant.motor_count + 1) // 2
    gains = [b.gain_duty_per_m_s for b in truth.geometry.balls]
    qpps = truth.encoder_counts_per_m * len(gains) / sum(gains)
    return RoboClawEmulator(plant, addresses=tuple(range(0x80, 0x80 + units)), qpps=qpps, seed=seed)


def _wrap_i32(x: int) -> int:
    return ((x + (1 << 31)) % (1 << 32)) - (1 << 31)
