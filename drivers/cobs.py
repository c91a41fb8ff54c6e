"""Consistent Overhead Byte Stuffing (COBS) and the frame CRC.

Hand-written rather than taken from the ``cobs`` package: it is ~40 lines, the firmware
has to implement the exact same algorithm in C anyway, and a strict decoder (reject a
zero byte or a code that runs past the end) matters for error detection, which the
package's lenient decoder does not guarantee. No dependency is added for it.
"""

from __future__ import annotations

import binascii


class CobsDecodeError(ValueError):
    """The COBS body is malformed (contains 0x00 or a code byte overruns the body)."""


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0, no reflection, xorout 0); check 0x31C3."""
    return binascii.crc_hqx(data, 0)


def cobs_encode(data: bytes) -> bytes:
    """Return COBS(data): no 0x00 in the output, len(data) + 1 + len(data) // 254 bytes max."""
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


def cobs_decode(body: bytes) -> bytes:
    """Invert :func:`cobs_encode`; raise CobsDecodeError on a malformed body."""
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
        # 0xFF blocks carry no implicit zero; nor does the final block.
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)
