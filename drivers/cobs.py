"""Consistent Overhead Byte Stuffing (COBS) and the frame CRC.

Encode and decode are the PyPI ``cobs`` package's C extension (``cobs.cobs``), about 30×
faster than a pure-Python codec (0.1 µs a frame against 3–4 µs). Its decoder is strict:
it raises ``cobs.cobs.DecodeError`` on a 0x00 inside the body ("zero byte found in input")
and on a code byte that runs past the end ("not enough input bytes for length code"). The
one input it accepts and we do not is the empty body, which it decodes to ``b""``: this
wrapper refuses it, so that every malformed body raises :class:`CobsDecodeError`. Its
encoder omits the closing 0x01 after a final run of 254·k non-zero bytes; the wrapper adds
it, so the output is byte for byte the classic codec's. The
firmware implements the same algorithm in C; the conformance vectors (tests/test_conformance.py)
hold both to the same bytes.
"""

from __future__ import annotations

import binascii

from cobs import cobs as _cobs


class CobsDecodeError(ValueError):
    """The COBS body is malformed (empty, contains 0x00 or a code byte overruns the body)."""


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0, no reflection, xorout 0); check 0x31C3."""
    return binascii.crc_hqx(data, 0)


def cobs_encode(data: bytes) -> bytes:
    """Return COBS(data): no 0x00 in the output, len(data) + 1 + len(data) // 254 bytes max."""
    out: bytes = _cobs.encode(data)
    if len(data) >= 254:
        # The package ends a final 254·k-byte run of non-zero bytes at its 0xFF block; our
        # codec (and the firmware's) adds the closing code 0x01. Both decoders accept either,
        # but the bytes must be ours. Frames (at most 128 B) never get here.
        tail = len(data) - 1 - data.rfind(0)
        if tail and tail % 254 == 0:
            out += b"\x01"
    return out


#: The C encoder itself, for data shorter than 254 bytes (every protocol frame): there it
#: gives exactly :func:`cobs_encode`'s bytes, without the wrapper's call.
cobs_encode_short = _cobs.encode
#: The C decoder itself and its error, for a caller that refuses the empty body first (it
#: alone decodes to ``b""``): :func:`omniball.drivers.protocol.decode_frame` per frame.
cobs_decode_nonempty = _cobs.decode
CobsCDecodeError = _cobs.DecodeError


def cobs_decode(body: bytes) -> bytes:
    """Invert :func:`cobs_encode`; raise CobsDecodeError on a malformed body (empty included)."""
    if not body:
        raise CobsDecodeError("empty COBS body")
    try:
        out: bytes = _cobs.decode(body)
    except _cobs.DecodeError as exc:
        raise CobsDecodeError(str(exc)) from None
    return out
