"""The C firmware core on the host: gcc -Wall -Wextra -Werror, unit tests fed with the
framing vectors of the Python encoder (one source of truth for the wire format)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from omniball.drivers.protocol import Command, CommandCode, Setpoint, encode, encode_payload

from tests.firmware_build import BUILD, build
from tests.test_protocol import DOC_VECTORS


def _vector_lines() -> list[str]:
    msgs = dict(DOC_VECTORS)
    # Extra vectors around the edges: 1 and 8 motors, seq wrap, every command code.
    msgs["setpoint_1"] = Setpoint(0, True, (-32767,))
    msgs["setpoint_8"] = Setpoint(32768, False, tuple(range(-4, 4)))
    for code in CommandCode:
        msgs[f"command_{code.name.lower()}_wrap"] = Command(65535, code, 0xFFFFFFFF)
    return [f"{name} {encode_payload(m).hex()} {encode(m).hex()}" for name, m in msgs.items()]


def test_core_host_unit_tests(tmp_path: Path) -> None:
    build("host")
    vectors = tmp_path / "vectors.txt"
    lines = _vector_lines()
    vectors.write_text("\n".join(lines) + "\n")
    proc = subprocess.run(
        [str(BUILD / "test_core"), str(vectors)], capture_output=True, text=True, timeout=60
    )
    print(proc.stdout)
    assert proc.returncode == 0, proc.stderr
    assert f"framing vectors: {len(lines)}" in proc.stdout
    assert ", 0 failures" in proc.stdout


def test_core_rejects_a_vector_the_python_side_disagrees_with(tmp_path: Path) -> None:
    """The vector check can fail: a wire frame with one altered CRC byte is reported."""
    build("host")
    m = Command(1, CommandCode.HELLO, 0)
    wire = bytearray(encode(m))
    wire[-2] ^= 0x01
    vectors = tmp_path / "vectors.txt"
    vectors.write_text(f"bad {encode_payload(m).hex()} {wire.hex()}\n")
    proc = subprocess.run(
        [str(BUILD / "test_core"), str(vectors)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 1 and "vector bad" in proc.stderr
