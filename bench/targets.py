"""Every performance target of issue 18 in one run, with one summary table at the end.

Runs, one after the other as subprocesses (their output passes through as it comes):
``cli_bench.py``, ``plan_bench.py``, ``sim_bench.py`` and ``server_bench.py --browser``; then
prints every line any of them printed with a verdict (``MET`` / ``NOT MET``) as one row
``bench | target | figure | verdict``. The scripts keep their own line formats: a row's target
and figure are picked out of the line (see :func:`verdict_row`), and its verdict is the
script's word. A script that exits non-zero, or prints no verdict at all, adds a NOT MET row.
``--quick`` passes the scripts' fewer-rounds flags, each only if the script's ``--help``
lists it.

    .venv/bin/python bench/targets.py [--quick]      (or: make bench)
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

BENCH = Path(__file__).resolve().parent
#: (script, arguments always passed, arguments passed with --quick: flag then its value, if any).
SCRIPTS: tuple[tuple[str, tuple[str, ...], tuple[tuple[str, ...], ...]], ...] = (
    ("cli_bench.py", (), (("--rounds", "3"),)),
    ("plan_bench.py", (), (("--quick",), ("--reps", "3"))),
    ("sim_bench.py", (), (("--rounds", "2"), ("--seeds", "2"))),
    ("server_bench.py", ("--browser",), (("--seconds", "3"),)),
)

_VERDICT = re.compile(r"(?<![\w-])(NOT MET|MET)(?![\w-])")
#: A target's comparison: "<= 0.5 ms", "≥ 10×", "target >= 1000x".
_COMPARISON = re.compile(r"(?:<=|>=|≤|≥|<|>)\s*[-+]?\d[\d.,]*\s*(?:[^\s\d,;:()]+)?")
#: A measured figure: a number with a unit, not part of a word ("p99") or a rate ("@10 ms").
_FIGURE = re.compile(
    r"(?<![\w.@/])(?<!@ )[-+]?\d[\d,]*(?:\.\d+)?(?:e[-+]?\d+)?\s*(?:ms|µs|us|ns|s|x|×|%)(?![\w/])"
)


@dataclass(frozen=True, slots=True)
class Row:
    """One verdict line: the script that printed it, what was asked, what was measured."""

    bench: str
    target: str
    figure: str
    verdict: str  # "MET" or "NOT MET"


def _squash(text: str) -> str:
    return " ".join(text.split())


def _outside_parens(line: str, start: int, end: int) -> bool:
    depth = 0
    for ch in line[:start]:
        depth += {"(": 1, ")": -1}.get(ch, 0)
    return depth <= 0 and ")" not in line[start:end]


def verdict_row(bench: str, line: str) -> Row | None:
    """The row for one output line, or None if it has no verdict. The verdict is the line's
    last ``MET`` / ``NOT MET``; the figure its first number-with-unit before the verdict that
    is outside parentheses and not a target's comparison (else what follows the verdict, e.g.
    "(4/10 rows)"); the target what comes before the figure, with the line's comparison
    ("<= 0.5 ms") added when that text has none."""
    verdicts = list(_VERDICT.finditer(line))
    if not verdicts:
        return None
    verdict = verdicts[-1]
    head = line[: verdict.start()]
    comparisons = list(_COMPARISON.finditer(head))
    in_comparison = {i for m in comparisons for i in range(m.start(), m.end())}
    figure = next(
        (
            m
            for m in _FIGURE.finditer(head)
            if m.start() not in in_comparison and _outside_parens(line, m.start(), m.end())
        ),
        None,
    )
    if figure is not None:
        shown, name = figure.group(0), head[: figure.start()]
    else:
        shown, name = line[verdict.end() :].strip(" :;,-").strip("()"), head
    name = re.sub(r"^\s*targets?\s*:\s*", "", name).strip(" :;,-")
    if comparisons and not _COMPARISON.search(name):
        name = f"{name} {comparisons[-1].group(0)}"
    return Row(bench, _squash(name) or _squash(head), _squash(shown), verdict.group(1))


def rows_of(bench: str, lines: list[str], returncode: int) -> list[Row]:
    """Every verdict row of one script's output; a failed or silent script is a NOT MET row."""
    rows = [row for line in lines if (row := verdict_row(bench, line)) is not None]
    if returncode != 0:
        rows.append(Row(bench, f"{bench} runs to the end", f"exit code {returncode}", "NOT MET"))
    elif not rows:
        rows.append(Row(bench, f"{bench} prints its verdicts", "no MET / NOT MET line", "NOT MET"))
    return rows


def table(rows: list[Row]) -> str:
    """The summary: one aligned line per row, then the count met."""
    head = Row("bench", "target", "figure", "verdict")
    widths = [max(len(getattr(r, f)) for r in [head, *rows]) for f in ("bench", "target", "figure")]
    lines = [
        f"{r.bench:{widths[0]}}  {r.target:{widths[1]}}  {r.figure:{widths[2]}}  {r.verdict}"
        for r in [head, *rows]
    ]
    lines.insert(1, "-" * len(max(lines, key=len)))
    met = sum(r.verdict == "MET" for r in rows)
    lines.append(f"{met}/{len(rows)} targets MET")
    return "\n".join(lines)


def _quick_args(script: Path, quick: tuple[tuple[str, ...], ...]) -> list[str]:
    """The quick flags the script's --help lists (the scripts change; a flag gone is skipped)."""
    help_text = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, check=False
    ).stdout
    return [a for group in quick if re.search(rf"{re.escape(group[0])}\b", help_text) for a in group]


def run(script: str, always: tuple[str, ...], quick: tuple[tuple[str, ...], ...] | None) -> list[Row]:
    path = BENCH / script
    args = [sys.executable, str(path), *always, *(_quick_args(path, quick) if quick else [])]
    print(f"\n== {' '.join([f'bench/{script}', *args[2:]])}", flush=True)
    lines: list[str] = []
    with subprocess.Popen(args, stdout=subprocess.PIPE, text=True, bufsize=1) as proc:
        assert proc.stdout is not None  # stdout=PIPE
        for line in proc.stdout:
            print(line, end="", flush=True)
            lines.append(line.rstrip("\n"))
    return rows_of(script, lines, proc.returncode)


def main() -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the scripts' fewer-rounds flags")
    args = ap.parse_args()
    rows: list[Row] = []
    for script, always, quick in SCRIPTS:
        rows += run(script, always, quick if args.quick else None)
    print("\n== summary\n" + table(rows))


if __name__ == "__main__":
    main()
