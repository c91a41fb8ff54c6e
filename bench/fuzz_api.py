"""Nightly-style contract fuzz: the real ``omniball serve`` on the simulated robot, schemathesis
with every check and many more cases than the suite's ``tests/test_contract.py``.

    .venv/bin/python bench/fuzz_api.py --examples 200 [--seed 7]

Prints the failures by check and MET (no failure of any check) or NOT MET; the JUnit report
goes to ``test-artifacts/fuzz/``."""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.contract_run import run_fuzz  # noqa: E402
from tests.serverproc import start_server  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=200, help="cases per operation and phase")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    report = ROOT / "test-artifacts" / "fuzz"
    report.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="omniball-fuzz-") as tmp:
        srv = start_server(Path(tmp), timeout_s=120.0)
        try:
            t0 = time.monotonic()
            result = run_fuzz(srv.base, examples=args.examples, seed=args.seed, report_dir=report)
            elapsed = time.monotonic() - t0
        finally:
            srv.stop()
    (report / "schemathesis.txt").write_text(result.output)
    print(f"schemathesis: {args.examples} examples per operation, seed {args.seed}, {elapsed:.0f} s")
    print(f"  {result.cases}")
    for check, n in sorted(result.failures.items()):
        print(f"  {check}: {n}")
    met = result.returncode == 0 and not result.failures
    print(f"no failure of any check: {'MET' if met else 'NOT MET'} (output: {report / 'schemathesis.txt'})")
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
