"""omniball.drivers.cobs (the ``cobs`` C extension behind a strict wrapper) against the pure-Python
codec it replaced, kept here verbatim as the reference: same bytes out, same refusals."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.drivers.cobs import CobsDecodeError, cobs_decode, cobs_encode


def ref_encode(data: bytes) -> bytes:
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(0xFF)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def ref_decode(body: bytes) -> bytes:
    if not body:
        raise CobsDecodeError("empty COBS body")
    if 0 in body:
        raise CobsDecodeError("0x00 inside COBS body")
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        code = body[i]
        end = i + code
        if end > n:
            raise CobsDecodeError(f"code {code} at offset {i} overruns body of {n} bytes")
        out += body[i + 1 : end]
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def _outcome(fn: object, data: bytes) -> tuple[str, bytes]:
    try:
        return "ok", fn(data)  # type: ignore[operator]
    except CobsDecodeError:
        return "refused", b""


# Bytes biased towards 0x00, 0x01 and 0xFF so that zero runs, 254-byte blocks and
# overrunning codes all come up, not only uniform noise.
_biased = st.lists(st.one_of(st.sampled_from([0, 1, 2, 0xFE, 0xFF]), st.integers(0, 255)), max_size=800).map(
    bytes
)


# Runs of non-zero bytes whose length is near a multiple of 254, with zeros between them.
_blocks = st.lists(
    st.integers(0, 3).flatmap(lambda k: st.integers(max(0, 254 * k - 2), 254 * k + 2)), min_size=1, max_size=4
).map(lambda runs: b"\x00".join(b"\x2a" * r for r in runs))


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.binary(max_size=800), _biased, _blocks))
def test_encode_equals_reference(data: bytes) -> None:
    assert cobs_encode(data) == ref_encode(data)
    assert cobs_decode(cobs_encode(data)) == data


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=600), _biased))
def test_decode_equals_reference_including_refusals(body: bytes) -> None:
    assert _outcome(cobs_decode, body) == _outcome(ref_decode, body)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(min_size=1, max_size=300), _biased), st.data())
def test_decode_of_corrupted_frames_equals_reference(data: bytes, draw: st.DataObject) -> None:
    body = bytearray(ref_encode(data))
    i = draw.draw(st.integers(0, len(body) - 1))
    body[i] = draw.draw(st.integers(0, 255))
    cut = draw.draw(st.integers(0, len(body)))
    for candidate in (bytes(body), bytes(body[:cut])):
        assert _outcome(cobs_decode, candidate) == _outcome(ref_decode, candidate)


@pytest.mark.parametrize(
    "body",
    [b"", b"\x00", b"\x05\x01", b"\x02\x00\x01", b"\x03\x01", b"\x01\x00", b"\xff" + b"\x01" * 253],
)
def test_known_refusals(body: bytes) -> None:
    with pytest.raises(CobsDecodeError):
        cobs_decode(body)
    with pytest.raises(CobsDecodeError):
        ref_decode(body)


@pytest.mark.parametrize(
    ("data", "body"),
    [
        (b"", b"\x01"),
        (b"\x00", b"\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255)) + b"\x01"),
        (b"\x07" * 508, (b"\xff" + b"\x07" * 254) * 2 + b"\x01"),
        (
            b"\x07" * 254 + b"\x00" + b"\x07" * 254,
            b"\xff" + b"\x07" * 254 + b"\x01\xff" + b"\x07" * 254 + b"\x01",
        ),
    ],
)
def test_known_vectors(data: bytes, body: bytes) -> None:
    assert ref_encode(data) == body
    assert cobs_encode(data) == body
    assert cobs_decode(body) == data
