"""omniball wire protocol: message types, byte layouts, framing. Pure: no I/O, no clock.

Wire frame: ``0x00 + COBS(payload + crc16_le(payload)) + 0x00``. Payload starts with
``version u8, type u8``; all integers are little-endian. See docs/protocol.md.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Final

from omniball.drivers.cobs import CobsDecodeError, cobs_decode, cobs_encode, crc16_xmodem
from omniball.drivers.errors import ForeignVersionError, FrameError, InvalidField

PROTOCOL_VERSION: Final[int] = 1
MAX_MOTORS: Final[int] = 8
DUTY_FULL_SCALE: Final[int] = 32767
# Largest COBS body any valid frame can have (8-motor telemetry is 62 B before COBS).
MAX_BODY_BYTES: Final[int] = 128


class MsgType(IntEnum):
    SETPOINT = 1
    TELEMETRY = 2
    COMMAND = 3
    ACK = 4
    NAK = 5


class CommandCode(IntEnum):
    HELLO = 1
    ARM = 2
    DISARM = 3
    CLEAR_FAULT = 4
    SET_WATCHDOG = 5
    ESTOP = 6


class ControllerState(IntEnum):
    DISARMED = 0
    ARMED = 1
    FAULT = 2
    ESTOP = 3


class Fault(IntFlag):
    NONE = 0
    LINK = 1  # setpoint watchdog tripped
    ESTOP = 2
    OVERCURRENT = 4
    UNDERVOLTAGE = 8
    RESET = 16  # controller rebooted since the last CLEAR_FAULT


class NakReason(IntEnum):
    BAD_STATE = 1
    BAD_ARGUMENT = 2
    UNKNOWN_COMMAND = 3
    LATCHED = 4


FAULT_MASK: Final[int] = int(
    Fault.LINK | Fault.ESTOP | Fault.OVERCURRENT | Fault.UNDERVOLTAGE | Fault.RESET
)

# struct layouts after the 2-byte header; "{n}" is the motor count of the frame.
HEADER_FMT: Final[str] = "<BB"
SETPOINT_FMT: Final[str] = "<HBB{n}h"  # seq, flags, n, duty[n]
TELEMETRY_FMT: Final[str] = "<HIB{n}i{n}hHB"  # last_seq, time_us, n, enc[n], duty[n], faults, state
COMMAND_FMT: Final[str] = "<HBI"  # seq, code, arg
ACK_FMT: Final[str] = "<HBBHBBI"  # seq, code, state, faults, version, motor_count, schema_hash
NAK_FMT: Final[str] = "<HBB"  # seq, code, reason
SETPOINT_FLAG_ENABLE: Final[int] = 0x01


def _enum_text(enum: type[IntEnum] | type[IntFlag]) -> str:
    # __members__ (not iteration) so NONE=0 and aliases are included on every Python.
    members = ",".join(f"{name}={m.value}" for name, m in enum.__members__.items())
    return f"{enum.__name__}:{members}"


def schema_text() -> str:
    """Canonical description of every layout and enum; SCHEMA_HASH is its CRC-32."""
    lines = [
        f"omniball protocol v{PROTOCOL_VERSION} max_motors={MAX_MOTORS}",
        "frame=00|cobs(payload|crc16_xmodem_le)|00",
        f"header={HEADER_FMT} version,type",
        f"SETPOINT={MsgType.SETPOINT.value}:{SETPOINT_FMT} flags.enable={SETPOINT_FLAG_ENABLE}",
        f"TELEMETRY={MsgType.TELEMETRY.value}:{TELEMETRY_FMT}",
        f"COMMAND={MsgType.COMMAND.value}:{COMMAND_FMT}",
        f"ACK={MsgType.ACK.value}:{ACK_FMT}",
        f"NAK={MsgType.NAK.value}:{NAK_FMT}",
        f"duty_full_scale={DUTY_FULL_SCALE}",
    ]
    lines += [_enum_text(e) for e in (CommandCode, ControllerState, Fault, NakReason)]
    return "\n".join(lines) + "\n"


SCHEMA_HASH: Final[int] = zlib.crc32(schema_text().encode("ascii")) & 0xFFFFFFFF


# ---------------------------------------------------------------- validation helpers
def _check_int(field: str, value: object, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise InvalidField(field, value, f"must be an int in [{lo}, {hi}]")


def _check_enum(field: str, value: object, enum: type[IntEnum]) -> None:
    if not isinstance(value, enum):
        raise InvalidField(field, value, f"must be a {enum.__name__} member")


def _check_faults(field: str, value: object) -> None:
    if not isinstance(value, Fault) or int(value) & ~FAULT_MASK:
        raise InvalidField(field, value, f"must be a Fault with only bits {FAULT_MASK:#x}")


def _check_vector(field: str, value: object, lo: int, hi: int) -> None:
    if not isinstance(value, tuple) or not 1 <= len(value) <= MAX_MOTORS:
        raise InvalidField(field, value, f"must be a tuple of 1..{MAX_MOTORS} ints")
    for i, item in enumerate(value):
        _check_int(f"{field}[{i}]", item, lo, hi)


U16: Final[int] = 0xFFFF
U32: Final[int] = 0xFFFFFFFF
I32_MIN: Final[int] = -(2**31)
I32_MAX: Final[int] = 2**31 - 1


# ---------------------------------------------------------------- messages
@dataclass(frozen=True, slots=True)
class Setpoint:
    """Host → controller duty stream. duty in counts, ±DUTY_FULL_SCALE = ±100 %."""

    seq: int
    enable: bool
    duty: tuple[int, ...]

    def __post_init__(self) -> None:
        _check_int("Setpoint.seq", self.seq, 0, U16)
        if not isinstance(self.enable, bool):
            raise InvalidField("Setpoint.enable", self.enable, "must be a bool")
        _check_vector("Setpoint.duty", self.duty, -DUTY_FULL_SCALE, DUTY_FULL_SCALE)


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Controller → host status. last_seq = seq of the last APPLIED setpoint."""

    last_seq: int
    time_us: int
    encoders: tuple[int, ...]
    duty: tuple[int, ...]
    faults: Fault
    state: ControllerState

    def __post_init__(self) -> None:
        _check_int("Telemetry.last_seq", self.last_seq, 0, U16)
        _check_int("Telemetry.time_us", self.time_us, 0, U32)
        _check_vector("Telemetry.encoders", self.encoders, I32_MIN, I32_MAX)
        _check_vector("Telemetry.duty", self.duty, -DUTY_FULL_SCALE, DUTY_FULL_SCALE)
        if len(self.duty) != len(self.encoders):
            raise InvalidField(
                "Telemetry.duty", self.duty, f"must have len(encoders)={len(self.encoders)} items"
            )
        _check_faults("Telemetry.faults", self.faults)
        _check_enum("Telemetry.state", self.state, ControllerState)


@dataclass(frozen=True, slots=True)
class Command:
    """Reliable host → controller command; arg is the SET_WATCHDOG timeout in ms."""

    seq: int
    code: CommandCode
    arg: int = 0

    def __post_init__(self) -> None:
        _check_int("Command.seq", self.seq, 0, U16)
        _check_enum("Command.code", self.code, CommandCode)
        _check_int("Command.arg", self.arg, 0, U32)


@dataclass(frozen=True, slots=True)
class Ack:
    """Positive answer to a Command; version/motor_count/schema_hash are filled for HELLO."""

    seq: int
    code: CommandCode
    state: ControllerState
    faults: Fault
    version: int = 0
    motor_count: int = 0
    schema_hash: int = 0

    def __post_init__(self) -> None:
        _check_int("Ack.seq", self.seq, 0, U16)
        _check_enum("Ack.code", self.code, CommandCode)
        _check_enum("Ack.state", self.state, ControllerState)
        _check_faults("Ack.faults", self.faults)
        _check_int("Ack.version", self.version, 0, 0xFF)
        _check_int("Ack.motor_count", self.motor_count, 0, MAX_MOTORS)
        _check_int("Ack.schema_hash", self.schema_hash, 0, U32)


@dataclass(frozen=True, slots=True)
class Nak:
    """Negative answer to a Command."""

    seq: int
    code: CommandCode
    reason: NakReason

    def __post_init__(self) -> None:
        _check_int("Nak.seq", self.seq, 0, U16)
        _check_enum("Nak.code", self.code, CommandCode)
        _check_enum("Nak.reason", self.reason, NakReason)


Message = Setpoint | Telemetry | Command | Ack | Nak


# ---------------------------------------------------------------- encode / decode
# Compiled layouts, header included, per motor count: formatting and parsing a format string
# per frame cost more than packing the frame.
_COUNTS = range(1, MAX_MOTORS + 1)
_SETPOINT_S = {n: struct.Struct(HEADER_FMT + SETPOINT_FMT.format(n=n)[1:]) for n in _COUNTS}
_TELEMETRY_S = {n: struct.Struct(HEADER_FMT + TELEMETRY_FMT.format(n=n)[1:]) for n in _COUNTS}
_SETPOINT_BODY_S = {n: struct.Struct(SETPOINT_FMT.format(n=n)) for n in _COUNTS}
_TELEMETRY_BODY_S = {n: struct.Struct(TELEMETRY_FMT.format(n=n)) for n in _COUNTS}
_CRC = struct.Struct("<H")
_V = PROTOCOL_VERSION
_T_SETPOINT, _T_TELEMETRY = int(MsgType.SETPOINT), int(MsgType.TELEMETRY)


def _frame(payload: bytes) -> bytes:
    return b"\x00" + cobs_encode(payload + _CRC.pack(crc16_xmodem(payload))) + b"\x00"


def encode_setpoint(seq: int, enable: bool, duty: tuple[int, ...]) -> bytes:
    """Wire frame of ``Setpoint(seq, enable, duty)`` without building the message: the
    per-tick path of a host whose values are already checked (seq a u16, duty from
    :func:`duty_to_counts`). Same bytes as ``encode(Setpoint(...))``."""
    layout = _SETPOINT_S.get(len(duty))
    if layout is None:
        _check_vector("Setpoint.duty", duty, -DUTY_FULL_SCALE, DUTY_FULL_SCALE)
    flags = SETPOINT_FLAG_ENABLE if enable else 0
    return _frame(layout.pack(_V, _T_SETPOINT, seq, flags, len(duty), *duty))  # type: ignore[union-attr]


def encode_telemetry(
    last_seq: int, time_us: int, encoders: tuple[int, ...], duty: tuple[int, ...], faults: int, state: int
) -> bytes:
    """Wire frame of ``Telemetry(...)`` without building the message: the per-tick path of a
    controller whose state is valid by construction. Same bytes as ``encode(Telemetry(...))``."""
    n = len(encoders)
    return _frame(
        _TELEMETRY_S[n].pack(_V, _T_TELEMETRY, last_seq, time_us, n, *encoders, *duty, faults, state)
    )


def encode_payload(msg: Message) -> bytes:
    """Return the un-framed payload (header + body, no CRC) of ``msg``."""
    if isinstance(msg, Setpoint):
        n = len(msg.duty)
        flags = SETPOINT_FLAG_ENABLE if msg.enable else 0
        return _SETPOINT_S[n].pack(_V, _T_SETPOINT, msg.seq, flags, n, *msg.duty)
    if isinstance(msg, Telemetry):
        n = len(msg.encoders)
        return _TELEMETRY_S[n].pack(
            _V, _T_TELEMETRY, msg.last_seq, msg.time_us, n, *msg.encoders, *msg.duty, msg.faults, msg.state
        )
    if isinstance(msg, Command):
        body = struct.pack(COMMAND_FMT, msg.seq, msg.code, msg.arg)
        kind = MsgType.COMMAND
    elif isinstance(msg, Ack):
        body = struct.pack(
            ACK_FMT, msg.seq, msg.code, msg.state, msg.faults,
            msg.version, msg.motor_count, msg.schema_hash,
        )  # fmt: skip
        kind = MsgType.ACK
    elif isinstance(msg, Nak):
        body = struct.pack(NAK_FMT, msg.seq, msg.code, msg.reason)
        kind = MsgType.NAK
    else:
        raise InvalidField("msg", msg, "must be a protocol Message")
    return struct.pack(HEADER_FMT, PROTOCOL_VERSION, kind) + body


def encode(msg: Message) -> bytes:
    """Return the complete wire frame of ``msg``, including both 0x00 delimiters."""
    return _frame(encode_payload(msg))


_new = object.__new__
_set = object.__setattr__


def _trusted_setpoint(seq: int, enable: bool, duty: tuple[int, ...]) -> Setpoint:
    """A Setpoint whose fields the decoder has checked: skips ``__post_init__``."""
    sp: Setpoint = _new(Setpoint)
    _set(sp, "seq", seq)
    _set(sp, "enable", enable)
    _set(sp, "duty", duty)
    return sp


def _trusted_telemetry(
    last_seq: int, time_us: int, encoders: tuple[int, ...], duty: tuple[int, ...],
    faults: Fault, state: ControllerState,
) -> Telemetry:  # fmt: skip
    """A Telemetry whose fields the decoder has checked: skips ``__post_init__``."""
    tm: Telemetry = _new(Telemetry)
    _set(tm, "last_seq", last_seq)
    _set(tm, "time_us", time_us)
    _set(tm, "encoders", encoders)
    _set(tm, "duty", duty)
    _set(tm, "faults", faults)
    _set(tm, "state", state)
    return tm


def _check_wire_duty(kind: str, duty: tuple[int, ...]) -> None:
    # int16 admits -32768, one count beyond full scale; the rest of the range is the layout's.
    if min(duty) < -DUTY_FULL_SCALE:
        _check_vector(f"{kind}.duty", duty, -DUTY_FULL_SCALE, DUTY_FULL_SCALE)


def _counted(data: bytes, head_fmt: str, field: str) -> int:
    """Read the motor count n from a variable-length body and check it."""
    size = struct.calcsize(head_fmt)
    if len(data) < size:
        raise FrameError(f"{field}: body of {len(data)} bytes too short for header")
    n = int(data[size - 1])
    if not 1 <= n <= MAX_MOTORS:
        raise FrameError(f"{field}: motor count {n} outside 1..{MAX_MOTORS}")
    return n


def _decode_body(kind: int, data: bytes) -> Message:
    # SETPOINT and TELEMETRY arrive every tick: the struct layout already bounds every field
    # but the duty's -32768, the flags, the fault bits and the state; those are checked here
    # (the bytes' point of entry) and the message is built without re-checking the rest.
    if kind == MsgType.SETPOINT:
        n = _counted(data, "<HBB", "SETPOINT")
        seq, flags, _, *duty = _SETPOINT_BODY_S[n].unpack(data)
        if flags & ~SETPOINT_FLAG_ENABLE:
            raise FrameError(f"SETPOINT: unknown flag bits {flags:#04x}")
        sp_duty = tuple(duty)
        _check_wire_duty("Setpoint", sp_duty)
        return _trusted_setpoint(seq, flags == SETPOINT_FLAG_ENABLE, sp_duty)
    if kind == MsgType.TELEMETRY:
        n = _counted(data, "<HIB", "TELEMETRY")
        last_seq, time_us, _, *rest = _TELEMETRY_BODY_S[n].unpack(data)
        tm_duty = tuple(rest[n : 2 * n])
        _check_wire_duty("Telemetry", tm_duty)
        faults = rest[2 * n]
        if faults & ~FAULT_MASK:
            _check_faults("Telemetry.faults", Fault(faults))
        return _trusted_telemetry(
            last_seq, time_us, tuple(rest[:n]), tm_duty, Fault(faults), ControllerState(rest[2 * n + 1])
        )
    if kind == MsgType.COMMAND:
        seq, code, arg = struct.unpack(COMMAND_FMT, data)
        return Command(seq, CommandCode(code), arg)
    if kind == MsgType.ACK:
        seq, code, state, faults, version, count, schema = struct.unpack(ACK_FMT, data)
        return Ack(
            seq, CommandCode(code), ControllerState(state), Fault(faults), version, count, schema
        )
    if kind == MsgType.NAK:
        seq, code, reason = struct.unpack(NAK_FMT, data)
        return Nak(seq, CommandCode(code), NakReason(reason))
    raise FrameError(f"unknown message type {kind}")


def decode_frame(body: bytes) -> Message:
    """Decode one COBS body (the bytes between two 0x00). Raises only FrameError."""
    if len(body) > MAX_BODY_BYTES:
        raise FrameError(f"frame body of {len(body)} bytes exceeds {MAX_BODY_BYTES}")
    try:
        raw = cobs_decode(body)
    except CobsDecodeError as exc:
        raise FrameError(f"COBS: {exc}") from None
    if len(raw) < 4:
        raise FrameError(f"decoded frame of {len(raw)} bytes is shorter than 4")
    payload, (crc,) = raw[:-2], _CRC.unpack(raw[-2:])
    computed = crc16_xmodem(payload)
    if computed != crc:
        raise FrameError(f"CRC mismatch: frame says {crc:#06x}, computed {computed:#06x}")
    version, kind = payload[0], payload[1]
    if version != PROTOCOL_VERSION:
        raise ForeignVersionError(version, PROTOCOL_VERSION)
    try:
        return _decode_body(kind, payload[2:])
    except FrameError:
        raise
    except (struct.error, ValueError) as exc:  # wrong length, unknown enum value, bad range
        raise FrameError(f"type {kind}: {exc}") from None


class FrameReader:
    """Incremental stream decoder. Splits on 0x00, decodes each non-empty body.

    Counters: ``frames_ok``; ``frames_bad`` (COBS/CRC/length/type/version errors);
    ``bytes_dropped`` (bytes of bad bodies plus oversize garbage). ``foreign_version`` is
    the version byte of the last CRC-valid frame of another protocol version, else None.
    """

    def __init__(self, max_body_bytes: int = MAX_BODY_BYTES) -> None:
        self.max_body_bytes = max_body_bytes
        self.frames_ok = 0
        self.frames_bad = 0
        self.bytes_dropped = 0
        self.foreign_version: int | None = None
        self.last_error: FrameError | None = None
        self._buf = bytearray()
        self._overflow = False  # discarding bytes until the next 0x00

    @property
    def buffered(self) -> int:
        """Bytes of the current partial frame held (never more than max_body_bytes)."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget a partial frame (e.g. after reopening the port); counters are kept."""
        self._buf.clear()
        self._overflow = False

    def feed(self, data: bytes) -> list[Message]:
        """Consume ``data`` and return every message completed by it, in order."""
        out: list[Message] = []
        parts = data.split(b"\x00")
        if parts[0]:
            self._append(parts[0])
        for part in parts[1:]:
            self._end_frame(out)
            if part:
                self._append(part)
        return out

    def _append(self, chunk: bytes) -> None:
        if self._overflow:
            self.bytes_dropped += len(chunk)
            return
        self._buf += chunk
        if len(self._buf) > self.max_body_bytes:
            # Garbage without delimiters: drop it and count it as one bad frame.
            self.bytes_dropped += len(self._buf)
            self.frames_bad += 1
            self._buf.clear()
            self._overflow = True

    def _end_frame(self, out: list[Message]) -> None:
        if self._overflow:
            self._overflow = False
            return
        if not self._buf:
            return  # consecutive 0x00: inter-frame fill, not an error
        body = bytes(self._buf)
        self._buf.clear()
        try:
            out.append(decode_frame(body))
        except ForeignVersionError as exc:
            self.foreign_version = exc.version
            self._bad(exc, len(body))
        except FrameError as exc:
            self._bad(exc, len(body))
        else:
            self.frames_ok += 1

    def _bad(self, exc: FrameError, size: int) -> None:
        self.frames_bad += 1
        self.bytes_dropped += size
        self.last_error = exc


# ---------------------------------------------------------------- duty helpers
def duty_to_counts(duty: float) -> int:
    """Map duty in [-1, 1] (clamped) to int16 counts, ±1.0 → ±DUTY_FULL_SCALE, rounded."""
    if not math.isfinite(duty):
        raise InvalidField("duty", duty, "must be finite")
    return round(max(-1.0, min(1.0, duty)) * DUTY_FULL_SCALE)


def counts_to_duty(c: int) -> float:
    """Map int16 counts to duty (counts / DUTY_FULL_SCALE)."""
    return c / DUTY_FULL_SCALE


def seq_newer(a: int, b: int) -> bool:
    """True if u16 sequence ``a`` is newer than ``b`` (serial-number arithmetic, RFC 1982)."""
    return 0 < (a - b) & 0xFFFF < 0x8000
