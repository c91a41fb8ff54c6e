"""omniball wire protocol: framing, encoding and decoding. Pure: no I/O, no clock.

Wire frame: ``0x00 + COBS(payload + crc16_le(payload)) + 0x00``. Payload starts with
``version u8, type u8``; all integers are little-endian. See docs/protocol.md. The schema
(constants, enums, layouts, message types) is ``omniball.drivers.protocol_messages``; every
name of it is re-exported here, so ``from omniball.drivers.protocol import Telemetry`` works.

Validation happens where values enter: a message built by a program checks its fields
(``__post_init__``), bytes from the wire are checked by :func:`decode_frame`. The per-tick
encoders (:func:`encode_setpoint`, :func:`encode_telemetry`) take values their callers hold
valid by construction and build no message; the decoder checks what the struct layouts do
not bound and builds its messages without checking the rest again.
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Callable

from omniball.drivers.cobs import CobsCDecodeError, cobs_decode_nonempty, cobs_encode_short
from omniball.drivers.errors import ForeignVersionError, FrameError, InvalidField
from omniball.drivers.protocol_messages import (
    ACK_FMT,
    COMMAND_FMT,
    DUTY_FULL_SCALE,
    FAULT_MASK,
    HEADER_FMT,
    I32_MAX,
    I32_MIN,
    MAX_BODY_BYTES,
    MAX_MOTORS,
    NAK_FMT,
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    SETPOINT_FLAG_ENABLE,
    SETPOINT_FMT,
    TELEMETRY_FMT,
    U16,
    U32,
    Ack,
    Command,
    CommandCode,
    ControllerState,
    Fault,
    Message,
    MsgType,
    Nak,
    NakReason,
    Setpoint,
    Telemetry,
    _check_faults,
    _check_vector,
    schema_text,
)

__all__ = [
    "ACK_FMT", "COMMAND_FMT", "DUTY_FULL_SCALE", "FAULT_MASK", "HEADER_FMT", "I32_MAX", "I32_MIN",
    "MAX_BODY_BYTES", "MAX_MOTORS", "NAK_FMT", "PROTOCOL_VERSION", "SCHEMA_HASH",
    "SETPOINT_FLAG_ENABLE", "SETPOINT_FMT", "TELEMETRY_FMT", "U16", "U32",
    "Ack", "Command", "CommandCode", "ControllerState", "Fault", "FrameReader", "Message", "MsgType",
    "Nak", "NakReason", "Setpoint", "Telemetry",
    "counts_to_duty", "decode_frame", "duty_to_counts", "encode", "encode_payload", "encode_setpoint",
    "encode_telemetry", "schema_text", "seq_newer",
]  # fmt: skip

# Compiled layouts, header included, per motor count: formatting and parsing a format string
# per frame cost more than packing the frame.
_COUNTS = range(1, MAX_MOTORS + 1)
_SETPOINT_S = {n: struct.Struct(HEADER_FMT + SETPOINT_FMT.format(n=n)[1:]) for n in _COUNTS}
_TELEMETRY_S = {n: struct.Struct(HEADER_FMT + TELEMETRY_FMT.format(n=n)[1:]) for n in _COUNTS}
_COMMAND_S = struct.Struct(HEADER_FMT + COMMAND_FMT[1:])
_ACK_S = struct.Struct(HEADER_FMT + ACK_FMT[1:])
_NAK_S = struct.Struct(HEADER_FMT + NAK_FMT[1:])
_CRC = struct.Struct("<H")
_crc_pack = _CRC.pack
_crc16 = binascii.crc_hqx  # CRC-16/XMODEM with init 0: omniball.drivers.cobs.crc16_xmodem
_V = PROTOCOL_VERSION
_T_SETPOINT, _T_TELEMETRY = int(MsgType.SETPOINT), int(MsgType.TELEMETRY)
_T_COMMAND, _T_ACK, _T_NAK = int(MsgType.COMMAND), int(MsgType.ACK), int(MsgType.NAK)
# Byte offsets in the payload of the motor count n: after version, type and the fixed fields.
_SETPOINT_N_AT, _TELEMETRY_N_AT = 5, 8
# Enum members by value: calling an IntEnum / IntFlag costs a microsecond a frame.
_FAULTS = tuple(Fault(v) for v in range(FAULT_MASK + 1))
_STATES = {int(s): s for s in ControllerState}


def _frame(payload: bytes) -> bytes:
    # Every payload is at most 64 bytes with its CRC: the short-input COBS is exact.
    body: bytes = cobs_encode_short(payload + _crc_pack(_crc16(payload, 0)))
    return b"\x00" + body + b"\x00"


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
        return _COMMAND_S.pack(_V, _T_COMMAND, msg.seq, msg.code, msg.arg)
    if isinstance(msg, Ack):
        return _ACK_S.pack(
            _V, _T_ACK, msg.seq, msg.code, msg.state, msg.faults,
            msg.version, msg.motor_count, msg.schema_hash,
        )  # fmt: skip
    if isinstance(msg, Nak):
        return _NAK_S.pack(_V, _T_NAK, msg.seq, msg.code, msg.reason)
    raise InvalidField("msg", msg, "must be a protocol Message")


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


def _motor_count(payload: bytes, at: int, field: str) -> int:
    """The motor count n at byte ``at`` of a variable-length payload, checked."""
    if len(payload) <= at:
        raise FrameError(f"{field}: body of {len(payload) - 2} bytes too short for header")
    n = payload[at]
    if not 1 <= n <= MAX_MOTORS:
        raise FrameError(f"{field}: motor count {n} outside 1..{MAX_MOTORS}")
    return n


def _decode_setpoint(payload: bytes) -> Setpoint:
    n = _motor_count(payload, _SETPOINT_N_AT, "SETPOINT")
    v = _SETPOINT_S[n].unpack(payload)  # version, type, seq, flags, n, duty[n]
    flags = v[3]
    if flags & ~SETPOINT_FLAG_ENABLE:
        raise FrameError(f"SETPOINT: unknown flag bits {flags:#04x}")
    sp_duty = v[5:]
    _check_wire_duty("Setpoint", sp_duty)
    return _trusted_setpoint(v[2], flags == SETPOINT_FLAG_ENABLE, sp_duty)


def _decode_telemetry(payload: bytes) -> Telemetry:
    n = _motor_count(payload, _TELEMETRY_N_AT, "TELEMETRY")
    # version, type, last_seq, time_us, n, encoders[n], duty[n], faults, state
    v = _TELEMETRY_S[n].unpack(payload)
    tm_duty = v[5 + n : 5 + 2 * n]
    _check_wire_duty("Telemetry", tm_duty)
    faults, state_value = v[-2], v[-1]
    if faults & ~FAULT_MASK:
        _check_faults("Telemetry.faults", Fault(faults))
    state = _STATES.get(state_value)
    if state is None:
        state = ControllerState(state_value)  # raises the ValueError naming the value
    return _trusted_telemetry(v[2], v[3], v[5 : 5 + n], tm_duty, _FAULTS[faults], state)


def _decode_command(payload: bytes) -> Command:
    _, _, seq, code, arg = _COMMAND_S.unpack(payload)
    return Command(seq, CommandCode(code), arg)


def _decode_ack(payload: bytes) -> Ack:
    _, _, seq, code, state, faults, version, count, schema = _ACK_S.unpack(payload)
    return Ack(seq, CommandCode(code), ControllerState(state), Fault(faults), version, count, schema)


def _decode_nak(payload: bytes) -> Nak:
    _, _, seq, code, reason = _NAK_S.unpack(payload)
    return Nak(seq, CommandCode(code), NakReason(reason))


# SETPOINT and TELEMETRY arrive every tick: the struct layout already bounds every field but
# the duty's -32768, the flags, the fault bits and the state; those are checked by their
# decoders (the bytes' point of entry) and the message is built without re-checking the rest.
_DECODERS: dict[int, Callable[[bytes], Message]] = {
    _T_TELEMETRY: _decode_telemetry,
    _T_SETPOINT: _decode_setpoint,
    _T_COMMAND: _decode_command,
    _T_ACK: _decode_ack,
    _T_NAK: _decode_nak,
}


def decode_frame(body: bytes) -> Message:
    """Decode one COBS body (the bytes between two 0x00). Raises only FrameError."""
    if len(body) > MAX_BODY_BYTES:
        raise FrameError(f"frame body of {len(body)} bytes exceeds {MAX_BODY_BYTES}")
    if not body:  # the one body the package's strict decoder accepts (omniball.drivers.cobs)
        raise FrameError("COBS: empty COBS body")
    try:
        raw: bytes = cobs_decode_nonempty(body)
    except CobsCDecodeError as exc:
        raise FrameError(f"COBS: {exc}") from None
    if len(raw) < 4:
        raise FrameError(f"decoded frame of {len(raw)} bytes is shorter than 4")
    payload = raw[:-2]
    crc = raw[-2] | raw[-1] << 8
    computed = _crc16(payload, 0)
    if computed != crc:
        raise FrameError(f"CRC mismatch: frame says {crc:#06x}, computed {computed:#06x}")
    if payload[0] != _V:
        raise ForeignVersionError(payload[0], PROTOCOL_VERSION)
    kind = payload[1]
    decoder = _DECODERS.get(kind)
    if decoder is None:
        raise FrameError(f"unknown message type {kind}")
    try:
        return decoder(payload)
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
        tail = parts.pop()  # after the last 0x00 (all of data if there is none): a partial frame
        if parts:
            first = parts[0]
            if self._buf or self._overflow:  # the frame began in an earlier chunk
                if first:
                    self._append(first)
                self._end_frame(out)
            elif first:
                self._body(first, out)
            for body in parts[1:]:  # whole bodies, between two 0x00 of this chunk
                if body:
                    self._body(body, out)
        if tail:
            self._append(tail)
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
        self._body(body, out)

    def _body(self, body: bytes, out: list[Message]) -> None:
        """Decode one non-empty body that ended at a 0x00."""
        if len(body) > self.max_body_bytes:  # as _append counts garbage without delimiters
            self.bytes_dropped += len(body)
            self.frames_bad += 1
            return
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
