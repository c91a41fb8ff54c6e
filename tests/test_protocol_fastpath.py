"""The per-tick encoders and the decoder's trusted construction agree with the validated
message path: same bytes, same messages, and the wire checks still refuse what they must."""

from __future__ import annotations

import itertools
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.drivers.cobs import cobs_encode, crc16_xmodem
from omniball.drivers.errors import FrameError, InvalidField
from omniball.drivers.protocol import (
    DUTY_FULL_SCALE,
    MAX_MOTORS,
    ControllerState,
    Fault,
    FrameReader,
    Setpoint,
    Telemetry,
    decode_frame,
    encode,
    encode_setpoint,
    encode_telemetry,
)

_duty = st.integers(-DUTY_FULL_SCALE, DUTY_FULL_SCALE)
_faults = st.integers(0, 31).map(Fault)


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 0xFFFF), st.booleans(), st.lists(_duty, min_size=1, max_size=MAX_MOTORS))
def test_encode_setpoint_equals_encode(seq: int, enable: bool, duty: list[int]) -> None:
    frame = encode_setpoint(seq, enable, tuple(duty))
    assert frame == encode(Setpoint(seq, enable, tuple(duty)))
    assert decode_frame(frame[1:-1]) == Setpoint(seq, enable, tuple(duty))


@settings(max_examples=150, deadline=None)
@given(
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFFFFFFFF),
    st.integers(1, MAX_MOTORS).flatmap(
        lambda n: st.tuples(
            st.lists(st.integers(-(2**31), 2**31 - 1), min_size=n, max_size=n),
            st.lists(_duty, min_size=n, max_size=n),
        )
    ),
    _faults,
    st.sampled_from(ControllerState),
)
def test_encode_telemetry_equals_encode(
    last_seq: int, time_us: int, vectors: tuple[list[int], list[int]], faults: Fault, state: ControllerState
) -> None:
    enc, duty = tuple(vectors[0]), tuple(vectors[1])
    msg = Telemetry(last_seq, time_us, enc, duty, faults, state)
    frame = encode_telemetry(last_seq, time_us, enc, duty, faults, state)
    assert frame == encode(msg)
    got = decode_frame(frame[1:-1])
    assert got == msg
    assert type(got.faults) is Fault and type(got.state) is ControllerState  # type: ignore[union-attr]


def _frame(payload: bytes) -> bytes:
    return cobs_encode(payload + struct.pack("<H", crc16_xmodem(payload)))


def test_decoder_refuses_duty_beyond_full_scale() -> None:
    sp = struct.pack("<BBHBB2h", 1, 1, 7, 1, 2, 0, -32768)
    with pytest.raises(FrameError, match=r"Setpoint\.duty"):
        decode_frame(_frame(sp))
    tm = struct.pack("<BBHIB1i1hHB", 1, 2, 7, 0, 1, 5, -32768, 0, 0)
    with pytest.raises(FrameError, match=r"Telemetry\.duty"):
        decode_frame(_frame(tm))


def test_decoder_refuses_unknown_fault_bits_and_state() -> None:
    bad_faults = struct.pack("<BBHIB1i1hHB", 1, 2, 7, 0, 1, 5, 0, 0x40, 0)
    with pytest.raises(FrameError, match=r"Telemetry\.faults"):
        decode_frame(_frame(bad_faults))
    bad_state = struct.pack("<BBHIB1i1hHB", 1, 2, 7, 0, 1, 5, 0, 0, 9)
    with pytest.raises(FrameError):
        decode_frame(_frame(bad_state))


@pytest.mark.parametrize("duty", [(), tuple(range(MAX_MOTORS + 1))])
def test_encode_setpoint_refuses_a_wrong_motor_count(duty: tuple[int, ...]) -> None:
    with pytest.raises(InvalidField, match=r"Setpoint\.duty"):
        encode_setpoint(1, True, duty)


# A stream of frames for the reader: valid ones, corrupted ones, garbage past the size limit
# without a delimiter, runs of 0x00 and a frame of another protocol version.
_valid = st.builds(
    lambda seq, duty: encode_setpoint(seq, True, tuple(duty)),
    st.integers(0, 0xFFFF),
    st.lists(_duty, min_size=1, max_size=MAX_MOTORS),
)
_corrupt = _valid.flatmap(
    lambda f: st.integers(1, len(f) - 2).map(lambda i: f[:i] + bytes([f[i] ^ 0x10 or 1]) + f[i + 1 :])
)
_oversize = st.integers(129, 300).map(lambda n: b"\x00" + b"\x07" * n + b"\x00")
_foreign = st.just(b"\x00" + _frame(struct.pack("<BBHB", 9, 3, 1, 1)) + b"\x00")
_piece = st.one_of(_valid, _valid, _corrupt, _oversize, _foreign, st.just(b"\x00\x00"), st.binary(max_size=6))


def _read(chunks: list[bytes]) -> tuple[list[object], tuple[int, int, int, int | None, int]]:
    reader = FrameReader()
    out: list[object] = []
    for chunk in chunks:
        out += reader.feed(chunk)
    r = reader
    return out, (r.frames_ok, r.frames_bad, r.bytes_dropped, r.foreign_version, r.buffered)


@settings(max_examples=300, deadline=None)
@given(st.lists(_piece, max_size=12), st.lists(st.integers(0, 2000), max_size=8))
def test_reader_gives_the_same_for_any_chunking(pieces: list[bytes], cuts: list[int]) -> None:
    """Whole bodies of a chunk are decoded in place (the per-tick path); a frame split over
    chunks goes through the buffer. Both give what byte-at-a-time feeding gives."""
    stream = b"".join(pieces)
    bounds = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    chunked = [stream[a:b] for a, b in itertools.pairwise(bounds)]
    assert _read(chunked) == _read([stream[i : i + 1] for i in range(len(stream))])
    assert _read([stream]) == _read(chunked)
