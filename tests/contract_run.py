"""Run schemathesis (its command line, every check, every phase) against a running console
(test helper of ``tests/test_contract.py`` and ``bench/fuzz_api.py``). The control lease and
the calibration clean-up come from ``tests/fuzz_hooks.py``, the settings from
``tests/schemathesis.toml``."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import httpx

TESTS = Path(__file__).resolve().parent
CONFIG = TESTS / "schemathesis.toml"


@dataclass(frozen=True)
class FuzzResult:
    returncode: int
    output: str
    #: Failures by check, from the summary ("ST101 Server error" → 2); empty when none.
    failures: dict[str, int]
    #: "N generated, …" line of the summary.
    cases: str
    #: Operations tested.
    tested: int


def run_fuzz(
    base: str, *, examples: int, seed: int, report_dir: Path, timeout_s: float = 1800.0
) -> FuzzResult:
    """schemathesis ``run`` on ``base``'s ``/openapi.json`` with ``--checks all``, at most
    ``examples`` cases per operation and phase, seed ``seed``; a JUnit report in ``report_dir``."""
    # The first /openapi.json builds the document (seconds on a loaded machine): build it
    # before schemathesis's own 10 s read timeout starts.
    httpx.get(f"{base}/openapi.json", timeout=120.0).raise_for_status()
    exe = Path(sys.executable).with_name("schemathesis")
    env = dict(
        os.environ,
        SCHEMATHESIS_HOOKS="fuzz_hooks",
        OMNIBALL_FUZZ_BASE=base,
        PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
    )
    args = [
        str(exe), "--config-file", str(CONFIG), "run", f"{base}/openapi.json",
        "--checks", "all", "--max-examples", str(examples), "--seed", str(seed),
        "--workers", "1", "--generation-database", "none", "--no-color", "--request-timeout", "60",
        "--report", "junit", "--report-dir", str(report_dir),
    ]  # fmt: skip
    # In report_dir: schemathesis keeps a cache folder (.schemathesis/) where it runs.
    proc = subprocess.run(
        args, capture_output=True, text=True, env=env, timeout=timeout_s, check=False, cwd=report_dir
    )
    out = proc.stdout + proc.stderr
    failures = {m[1]: int(m[2]) for m in re.finditer(r"❌ (ST\d+ [^:\n]+): (\d+)", out)}
    cases = next((line.strip() for line in out.splitlines() if " generated, " in line), "")
    tested = re.search(r"Tested: (\d+)", out)
    return FuzzResult(proc.returncode, out, failures, cases, int(tested[1]) if tested else 0)
