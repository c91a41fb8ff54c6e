"""Wire protocol: round trips, framing robustness, validation, doc test vectors.

Run ``.venv/bin/python tests/test_protocol.py`` to print the test-vector block pasted
into docs/protocol.md.
"""

from __future__ import annotations

import itertools
import re
import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omniball.drivers import protocol_messages
from omniball.drivers.cobs import cobs_decode, cobs_encode, crc16_xmodem
from omniball.drivers.errors import ForeignVersionError, FrameError, InvalidField
from omniball.drivers.protocol import (
    DUTY_FULL_SCALE,
    FAULT_MASK,
    MAX_BODY_BYTES,
    MAX_MOTORS,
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
    Telemetry,
    counts_to_duty,
    decode_frame,
    duty_to_counts,
    encode,
    encode_payload,
    schema_text,
    seq_newer,
)

# No deadline or too_slow check: the suite also runs on loaded CI machines.
RELAXED = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow]}

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
i32 = st.integers(-(2**31), 2**31 - 1)
duty = st.integers(-DUTY_FULL_SCALE, DUTY_FULL_SCALE)
faults = st.integers(0, FAULT_MASK).map(Fault)
codes = st.sampled_from(CommandCode)
states = st.sampled_from(ControllerState)


def _vec(elem: st.SearchStrategy[int], n: int) -> st.SearchStrategy[tuple[int, ...]]:
    return st.lists(elem, min_size=n, max_size=n).map(tuple)


setpoints = st.builds(
    Setpoint, u16, st.booleans(), st.lists(duty, min_size=1, max_size=MAX_MOTORS).map(tuple)
)
telemetry = st.integers(1, MAX_MOTORS).flatmap(
    lambda n: st.builds(Telemetry, u16, u32, _vec(i32, n), _vec(duty, n), faults, states)
)
commands = st.builds(Command, u16, codes, u32)
acks = st.builds(Ack, u16, codes, states, faults, u8, st.integers(0, MAX_MOTORS), u32)
naks = st.builds(Nak, u16, codes, st.sampled_from(NakReason))
messages: st.SearchStrategy[Message] = st.one_of(setpoints, telemetry, commands, acks, naks)


def frame_from_payload(payload: bytes) -> bytes:
    """Frame arbitrary payload bytes correctly (valid COBS and CRC)."""
    return b"\x00" + cobs_encode(payload + struct.pack("<H", crc16_xmodem(payload))) + b"\x00"


def feed_chunked(reader: FrameReader, data: bytes, cuts: list[int]) -> list[Message]:
    out: list[Message] = []
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    for a, b in itertools.pairwise(points):
        out += reader.feed(data[a:b])
    return out


# ------------------------------------------------------------------ round trips
@settings(**RELAXED)  # type: ignore[arg-type]
@given(messages)
def test_every_message_round_trips(msg: Message) -> None:
    frame = encode(msg)
    assert frame[0] == 0 and frame[-1] == 0
    assert 0 not in frame[1:-1]
    assert decode_frame(frame[1:-1]) == msg
    reader = FrameReader()
    assert reader.feed(frame) == [msg]
    assert (reader.frames_ok, reader.frames_bad, reader.bytes_dropped) == (1, 0, 0)


@settings(**RELAXED)  # type: ignore[arg-type]
@given(st.binary(max_size=1200))
def test_cobs_round_trip_and_overhead(data: bytes) -> None:
    enc = cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + 1 + len(data) // 254
    assert cobs_decode(enc) == data


def test_crc_check_value() -> None:
    assert crc16_xmodem(b"123456789") == 0x31C3


# ------------------------------------------------------------------ robustness
@settings(max_examples=300, **RELAXED)  # type: ignore[arg-type]
@given(st.binary(max_size=700), st.lists(st.integers(0, 700), max_size=8))
def test_feed_arbitrary_bytes_never_raises(data: bytes, cuts: list[int]) -> None:
    reader = FrameReader()
    accepted = feed_chunked(reader, data, cuts)
    assert reader.frames_ok == len(accepted)
    assert reader.bytes_dropped <= len(data)
    for msg in accepted:  # anything accepted must be a self-consistent frame
        assert decode_frame(encode(msg)[1:-1]) == msg


@settings(max_examples=400, **RELAXED)  # type: ignore[arg-type]
@given(messages, messages, st.data())
def test_single_byte_corruption_is_never_accepted(
    msg: Message, follower: Message, data: st.DataObject
) -> None:
    frame = bytearray(encode(msg))
    pos = data.draw(st.integers(0, len(frame) - 1), label="pos")
    frame[pos] ^= data.draw(st.integers(1, 255), label="xor")
    accepted = FrameReader().feed(bytes(frame) + encode(follower))
    # The corrupted frame is never accepted; the follower survives (leading 0x00).
    assert accepted == [follower]


@pytest.mark.parametrize(
    "msg",
    [
        Setpoint(0x1234, True, (DUTY_FULL_SCALE, -DUTY_FULL_SCALE, 0, 1)),
        Telemetry(7, 2**32 - 1, (-1, 2**31 - 1, 0, 5), (0, 0, 1, -1), Fault.LINK, ControllerState.FAULT),
        Ack(0xFFFF, CommandCode.HELLO, ControllerState.DISARMED, Fault.RESET, 1, 4, SCHEMA_HASH),
    ],
)
def test_every_single_bit_flip_is_rejected_exhaustively(msg: Message) -> None:
    frame = encode(msg)
    for pos in range(len(frame)):
        for bit in range(8):
            mutated = bytearray(frame)
            mutated[pos] ^= 1 << bit
            assert FrameReader().feed(bytes(mutated)) == [], (pos, bit)


chunks = st.tuples(messages, st.binary(max_size=40), st.none() | st.integers(1, 200))


@settings(max_examples=300, **RELAXED)  # type: ignore[arg-type]
@given(st.lists(chunks, max_size=12), st.lists(st.integers(0, 5000), max_size=10))
def test_intact_frames_survive_garbage_and_truncation(
    items: list[tuple[Message, bytes, int | None]], cuts: list[int]
) -> None:
    stream = bytearray()
    expected: list[Message] = []
    for msg, garbage, cut in items:
        stream += garbage
        frame = encode(msg)
        if cut is None:
            stream += frame
            expected.append(msg)
        else:  # lose at least the last body byte and the trailing delimiter
            stream += frame[: 1 + cut % (len(frame) - 2)]
    reader = FrameReader()
    assert feed_chunked(reader, bytes(stream), cuts) == expected
    assert reader.frames_ok == len(expected)


def test_oversize_garbage_is_bounded_and_counted() -> None:
    reader = FrameReader()
    for _ in range(100):
        assert reader.feed(b"\x55" * 100) == []
        assert reader.buffered <= MAX_BODY_BYTES
    assert reader.frames_bad == 1
    assert reader.bytes_dropped == 10_000
    msg = Command(1, CommandCode.ARM)
    assert reader.feed(encode(msg)) == [msg]  # the frame's leading 0x00 resynchronises
    assert (reader.frames_ok, reader.bytes_dropped) == (1, 10_000)


def test_empty_bodies_are_not_errors() -> None:
    reader = FrameReader()
    msg = Nak(3, CommandCode.ARM, NakReason.LATCHED)
    assert reader.feed(b"\x00" * 50 + encode(msg) + b"\x00" * 5) == [msg]
    assert (reader.frames_bad, reader.bytes_dropped) == (0, 0)


# ------------------------------------------------------------------ decode rejections
HELLO_BODY = struct.pack("<HBI", 1, 1, 0)


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        (bytes([2, 3]) + HELLO_BODY, "version 2"),
        (bytes([1, 9]) + HELLO_BODY, "unknown message type 9"),
        (bytes([1, 3]) + HELLO_BODY + b"\x01", "type 3"),  # one byte too long
        (bytes([1, 3]) + struct.pack("<HBI", 1, 99, 0), "type 3"),  # unknown command code
        (bytes([1, 1]) + struct.pack("<HBBh", 1, 1, 1, -32768), "Setpoint.duty[0]"),
        (bytes([1, 1]) + struct.pack("<HBBh", 1, 2, 1, 0), "unknown flag bits"),
        (bytes([1, 1]) + struct.pack("<HBB", 1, 1, 0), "motor count 0"),
        (bytes([1, 2]) + struct.pack("<HIBihHB", 0, 0, 1, 0, 0, 32, 0), "Telemetry.faults"),
        (bytes([1, 4]) + struct.pack("<HBBHBBI", 0, 1, 7, 0, 1, 4, 0), "type 4"),
        (b"\x01", "shorter than 4"),
    ],
)
def test_decode_rejects_bad_payloads(payload: bytes, needle: str) -> None:
    with pytest.raises(FrameError, match=re.escape(needle)):
        decode_frame(frame_from_payload(payload)[1:-1])


def test_foreign_version_is_recorded() -> None:
    reader = FrameReader()
    assert reader.feed(frame_from_payload(bytes([2, 3]) + HELLO_BODY)) == []
    assert reader.foreign_version == 2
    assert isinstance(reader.last_error, ForeignVersionError)


def test_bad_crc_and_bad_cobs_raise_frame_error() -> None:
    body = bytearray(encode(Command(5, CommandCode.DISARM))[1:-1])
    body[-1] ^= 0x01
    with pytest.raises(FrameError, match="CRC mismatch"):
        decode_frame(bytes(body))
    with pytest.raises(FrameError, match="COBS"):
        decode_frame(b"\x09\x01\x02")


# ------------------------------------------------------------------ validation
def _bad(factory: Callable[[], object], field: str) -> tuple[Callable[[], object], str]:
    return factory, field


@pytest.mark.parametrize(
    ("factory", "field"),
    [
        _bad(lambda: Setpoint(-1, True, (0,)), "Setpoint.seq"),
        _bad(lambda: Setpoint(65536, True, (0,)), "Setpoint.seq"),
        _bad(lambda: Setpoint(0, 1, (0,)), "Setpoint.enable"),  # type: ignore[arg-type]
        _bad(lambda: Setpoint(0, True, ()), "Setpoint.duty"),
        _bad(lambda: Setpoint(0, True, (0,) * 9), "Setpoint.duty"),
        _bad(lambda: Setpoint(0, True, [0]), "Setpoint.duty"),  # type: ignore[arg-type]
        _bad(lambda: Setpoint(0, True, (0, 32768)), "Setpoint.duty[1]"),
        _bad(lambda: Setpoint(0, True, (-32768,)), "Setpoint.duty[0]"),
        _bad(lambda: Setpoint(0, True, (1.5,)), "Setpoint.duty[0]"),  # type: ignore[arg-type]
        _bad(
            lambda: Telemetry(0, 2**32, (0,), (0,), Fault.NONE, ControllerState.ARMED),
            "Telemetry.time_us",
        ),
        _bad(
            lambda: Telemetry(0, 0, (2**31,), (0,), Fault.NONE, ControllerState.ARMED),
            "Telemetry.encoders[0]",
        ),
        _bad(
            lambda: Telemetry(0, 0, (0, 0), (0,), Fault.NONE, ControllerState.ARMED),
            "Telemetry.duty",
        ),
        _bad(
            lambda: Telemetry(0, 0, (0,), (0,), Fault(64), ControllerState.ARMED),
            "Telemetry.faults",
        ),
        _bad(lambda: Telemetry(0, 0, (0,), (0,), Fault.NONE, 1), "Telemetry.state"),  # type: ignore[arg-type]
        _bad(lambda: Command(0, 2), "Command.code"),  # type: ignore[arg-type]
        _bad(lambda: Command(0, CommandCode.SET_WATCHDOG, -1), "Command.arg"),
        _bad(lambda: Command(0, CommandCode.SET_WATCHDOG, 2**32), "Command.arg"),
        _bad(
            lambda: Ack(0, CommandCode.HELLO, ControllerState.ARMED, Fault.NONE, 1, 9, 0),
            "Ack.motor_count",
        ),
        _bad(
            lambda: Ack(0, CommandCode.HELLO, ControllerState.ARMED, Fault.NONE, 256, 4, 0),
            "Ack.version",
        ),
        _bad(lambda: Nak(0, CommandCode.ARM, 4), "Nak.reason"),  # type: ignore[arg-type]
    ],
)
def test_invalid_fields_raise_naming_the_field(factory: Callable[[], object], field: str) -> None:
    with pytest.raises(InvalidField) as info:
        factory()
    assert isinstance(info.value, ValueError)
    assert info.value.field == field
    assert str(info.value).startswith(field + "=")


# ------------------------------------------------------------------ helpers and schema
def test_duty_conversion_limits() -> None:
    assert duty_to_counts(1.0) == DUTY_FULL_SCALE
    assert duty_to_counts(-1.0) == -DUTY_FULL_SCALE
    assert duty_to_counts(7.0) == DUTY_FULL_SCALE
    assert duty_to_counts(-1e9) == -DUTY_FULL_SCALE
    assert duty_to_counts(0.0) == 0
    with pytest.raises(InvalidField):
        duty_to_counts(float("nan"))


@settings(**RELAXED)  # type: ignore[arg-type]
@given(st.floats(-1.0, 1.0))
def test_duty_conversion_error_is_half_a_count(d: float) -> None:
    assert abs(counts_to_duty(duty_to_counts(d)) - d) <= 0.5 / DUTY_FULL_SCALE + 1e-15


def test_seq_newer_wraps() -> None:
    assert seq_newer(0, 0xFFFF)
    assert not seq_newer(0xFFFF, 0)
    assert not seq_newer(5, 5)
    assert seq_newer(5 + 0x7FFF, 5)
    assert not seq_newer(5 + 0x8000, 5)


def test_schema_hash_tracks_layouts(monkeypatch: pytest.MonkeyPatch) -> None:
    assert zlib.crc32(schema_text().encode()) == SCHEMA_HASH
    monkeypatch.setattr(protocol_messages, "SETPOINT_FMT", "<HBB{n}i")  # where schema_text reads it
    assert zlib.crc32(schema_text().encode()) != SCHEMA_HASH


# ------------------------------------------------------------------ doc test vectors
DOC_VECTORS: dict[str, Message] = {
    "setpoint_enable_4": Setpoint(258, True, (DUTY_FULL_SCALE, -DUTY_FULL_SCALE, 0, 16384)),
    "setpoint_zero_4": Setpoint(0xFFFF, False, (0, 0, 0, 0)),
    "telemetry_4": Telemetry(
        258, 1_000_000, (100, -100, 0, 2**31 - 1), (DUTY_FULL_SCALE, 0, 0, -1),
        Fault.NONE, ControllerState.ARMED,
    ),
    "telemetry_fault_4": Telemetry(
        7, 4_294_967_295, (0, 0, 0, 0), (0, 0, 0, 0), Fault.LINK | Fault.RESET,
        ControllerState.FAULT,
    ),
    "command_hello": Command(1, CommandCode.HELLO),
    "command_set_watchdog_200ms": Command(2, CommandCode.SET_WATCHDOG, 200),
    "ack_hello_4": Ack(
        1, CommandCode.HELLO, ControllerState.DISARMED, Fault.RESET, 1, 4, SCHEMA_HASH
    ),
    "ack_arm": Ack(3, CommandCode.ARM, ControllerState.ARMED, Fault.NONE),
    "nak_arm_latched": Nak(4, CommandCode.ARM, NakReason.LATCHED),
}


def render_vectors() -> str:
    lines = []
    for name, msg in DOC_VECTORS.items():
        payload = encode_payload(msg)
        lines += [
            f"{name}: {msg!r}",
            f"  payload {payload.hex(' ')}",
            f"  crc     {struct.pack('<H', crc16_xmodem(payload)).hex(' ')}",
            f"  wire    {encode(msg).hex(' ')}",
            "",
        ]
    return "\n".join(lines)


def test_doc_vectors_match_encoder() -> None:
    text = DOC.read_text()
    found = dict(re.findall(r"^(\w+): .*\n  payload .*\n  crc .*\n  wire +([0-9a-f ]+)$", text, re.M))
    assert set(found) == set(DOC_VECTORS)
    for name, msg in DOC_VECTORS.items():
        wire = bytes.fromhex(found[name])
        assert wire == encode(msg), name
        assert decode_frame(wire[1:-1]) == msg, name
    assert f"0x{SCHEMA_HASH:08x}" in text.lower()


if __name__ == "__main__":
    print(render_vectors())
