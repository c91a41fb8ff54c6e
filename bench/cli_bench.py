"""CLI start-up benchmark: the wall time of ``omniball --help`` and of
``omniball plan examples/line_3m.json --json``, each a fresh process, next to
``python -c pass`` (the interpreter's own start-up) measured in the same run.

Targets (issue 18): ``--help`` <= 0.2 s and ``plan ... --json`` <= 0.35 s of wall time, printed
MET / NOT MET on the median over ``--rounds`` (the rounds interleave the commands, so a burst of
load on the shared machine hits all of them alike). ``--compare DIR`` times the same commands
with ``PYTHONPATH=DIR`` too (e.g. a link tree of another checkout's ``omniball`` package) in
the same rounds. ``--importtime`` prints each command's heaviest imports (``python -X
importtime``, cumulative µs), which is where start-up goes.

Run: ``.venv/bin/python bench/cli_bench.py [--rounds N] [--compare DIR] [--importtime]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OMNIBALL = str(Path(sys.executable).with_name("omniball"))
#: name, argv, target wall time in s (None: the reference)
COMMANDS: tuple[tuple[str, list[str], float | None], ...] = (
    ("python -c pass", [sys.executable, "-c", "pass"], None),
    ("omniball --help", [OMNIBALL, "--help"], 0.2),
    ("omniball plan line_3m --json", [OMNIBALL, "plan", "examples/line_3m.json", "--json"], 0.35),
)


def _env(pythonpath: str | None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    return env


def wall_s(argv: list[str], pythonpath: str | None) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, env=_env(pythonpath), cwd=ROOT)
    return time.perf_counter() - t0


def heaviest_imports(argv: list[str], top: int) -> list[tuple[int, str]]:
    """The ``top`` top-level imports of ``argv`` by cumulative time (µs), from -X importtime."""
    cmd = [sys.executable, "-X", "importtime", *argv] if argv[0] == sys.executable else [
        sys.executable, "-X", "importtime", "-m", "omniball.server.cli", *argv[1:]
    ]  # fmt: skip
    err = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stderr
    rows = []
    for line in err.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _self, cumulative, name = line.removeprefix("import time:").split("|")
        if not name.startswith("  "):  # one leading space: a top-level import
            rows.append((int(cumulative), name.strip()))
    return sorted(rows, reverse=True)[:top]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--compare", metavar="DIR", help="also time with PYTHONPATH=DIR (e.g. the base tree)")
    ap.add_argument("--importtime", action="store_true", help="print each command's heaviest imports")
    args = ap.parse_args()
    trees: list[tuple[str, str | None]] = [("this tree", None)]
    if args.compare:
        trees.append((f"PYTHONPATH={args.compare}", args.compare))
    times: dict[tuple[str, str], list[float]] = {}
    for _name, argv, _ in COMMANDS:  # warm the page cache and the .pyc files once
        for _label, path in trees:
            wall_s(argv, path)
    for _ in range(args.rounds):
        for name, argv, _ in COMMANDS:
            for label, path in trees:
                times.setdefault((label, name), []).append(wall_s(argv, path))
    base = statistics.median(times[("this tree", COMMANDS[0][0])])
    print(f"median wall time over {args.rounds} rounds, fresh process each:")
    for name, _argv, target in COMMANDS:
        for label, _path in trees:
            t = statistics.median(times[(label, name)])
            line = f"  {name:30s} {label:24s} {t:6.3f} s  (+{t - base:6.3f} s over python -c pass)"
            if target is not None and label == "this tree":
                line += f"  target <= {target} s {'MET' if t <= target else 'NOT MET'}"
            print(line)
    if args.importtime:
        for name, argv, _ in COMMANDS[1:]:
            print(f"heaviest top-level imports of {name} (cumulative µs, -X importtime):")
            for us, module in heaviest_imports(argv, 8):
                print(f"  {us:8d}  {module}")


if __name__ == "__main__":
    main()
