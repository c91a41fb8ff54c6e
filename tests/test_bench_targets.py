"""bench/targets.py's summary parser on lines in the benchmarks' own formats (no benchmark runs)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def targets() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_targets", ROOT / "bench" / "targets.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look the module up by name
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    ("line", "target", "figure", "verdict"),
    [
        (  # cli_bench.py
            "  omniball --help                this tree                 0.325 s  "
            "(+ 0.228 s over python -c pass)  target <= 0.2 s NOT MET",
            "omniball --help this tree <= 0.2 s",
            "0.325 s",
            "NOT MET",
        ),
        (  # plan_bench.py
            "target: 1 move (2 waypoints) @10 ms (stop) ≤ 0.1 ms: 2.091 ms wall NOT MET (CPU 0.622 ms)",
            "1 move (2 waypoints) @10 ms (stop) ≤ 0.1 ms",
            "2.091 ms",
            "NOT MET",
        ),
        (  # plan_bench.py, a count of rows
            "target: ≥ 10× the Python loop in every row: MET (10/10 rows)",
            "≥ 10× the Python loop in every row",
            "10/10 rows",
            "MET",
        ),
        (  # sim_bench.py: the target inside parentheses, after the figure
            "lockstep_x_realtime_atom              1210x real time (protocol + emulator + camera; "
            "target >= 1000x) MET",
            "lockstep_x_realtime_atom >= 1000x",
            "1210x",
            "MET",
        ),
        (
            "omniball experiment all -r 20        6.75 s wall, start-up included (5.20 s CPU; "
            "python -c pass 0.10 s; target <= 1.5 s) NOT MET",
            "omniball experiment all -r 20 <= 1.5 s",
            "6.75 s",
            "NOT MET",
        ),
        (  # server_bench.py: "p99" is a name, not a figure
            "control loop with a headless Chromium showing the page p99 0.297 ms <= 1 ms: MET",
            "control loop with a headless Chromium showing the page p99 <= 1 ms",
            "0.297 ms",
            "MET",
        ),
    ],
)
def test_verdict_lines_give_target_figure_and_verdict(
    targets: ModuleType, line: str, target: str, figure: str, verdict: str
) -> None:
    assert targets.verdict_row("x.py", line) == targets.Row("x.py", target, figure, verdict)


@pytest.mark.parametrize(
    "line",
    [
        "control loop @ 100 Hz, idle:   period error p50 0.028 ms, p99 0.285 ms, max 0.486 ms",
        "targets: loop p99 <= 0.5 ms, jog p99 <= 15 ms, ingest >= 100k/s, load <= 30 ms  [main]",
        "  missed: 1 moves @10 ms stop: 1.2×",
        "METRES, METHOD and UNMET are words, not verdicts",
    ],
)
def test_lines_without_a_verdict_give_no_row(targets: ModuleType, line: str) -> None:
    assert targets.verdict_row("x.py", line) is None


def test_a_failed_or_silent_script_is_a_not_met_row_and_the_table_counts(targets: ModuleType) -> None:
    ok = targets.rows_of("a.py", ["x p99 0.3 ms <= 0.5 ms: MET", "no verdict here"], 0)
    assert [r.verdict for r in ok] == ["MET"]
    crashed = targets.rows_of("b.py", ["x p99 0.3 ms <= 0.5 ms: MET"], 1)
    assert [(r.figure, r.verdict) for r in crashed] == [("0.3 ms", "MET"), ("exit code 1", "NOT MET")]
    silent = targets.rows_of("c.py", ["figures only"], 0)
    assert [(r.figure, r.verdict) for r in silent] == [("no MET / NOT MET line", "NOT MET")]
    text = targets.table(ok + crashed + silent)
    assert text.splitlines()[0].split() == ["bench", "target", "figure", "verdict"]
    assert text.splitlines()[-1] == "2/4 targets MET"
