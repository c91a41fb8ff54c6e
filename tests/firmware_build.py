"""Builds the C firmware (firmware/Makefile) once per test session: the host unit-test binary,
the ATmega2560 ELF and the simavr harness. The toolchain comes from `.ci/ensure-avr` (run by
`make test`); a missing tool is a test failure, never a skip. Under pytest-xdist each worker
calls it; a lock file makes one `make` run at a time, so two never write one output file."""

from __future__ import annotations

import fcntl
import functools
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"
BUILD = FIRMWARE / "build"


@functools.cache
def build(target: str) -> str:
    """`make -C firmware <target>`; returns its stdout (avr-size for "avr")."""
    BUILD.mkdir(exist_ok=True)
    with (BUILD / ".tests.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        proc = subprocess.run(
            ["make", "--no-print-directory", "-C", str(FIRMWARE), target],
            capture_output=True,
            text=True,
            timeout=300,
        )
    if proc.returncode != 0:
        raise AssertionError(f"make -C firmware {target} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc.stdout
