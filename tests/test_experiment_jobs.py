"""``omniball experiment --jobs N``: virtual runs simulated in N forked worker processes are
stored exactly as one after the other (same ids, metrics, meta and sample bytes), and an error
in a worker is the same one-line CLI error as in the parent."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from omniball.planner.errors import InvalidParameter
from omniball.server.lab.parallel import fork_map

ROOT = Path(__file__).resolve().parent.parent
OMNIBALL = str(Path(sys.executable).parent / "omniball")


def _cli(*argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [OMNIBALL, *argv], capture_output=True, text=True, cwd=ROOT, timeout=300,
        env={**os.environ, **(env or {})},
    )  # fmt: skip


def _stored(db: Path) -> list[tuple[Any, ...]]:
    """Every stored run with its samples, without the wall-clock stamps."""
    with sqlite3.connect(db) as con:
        runs = con.execute(
            "select id, kind, param_set_id, geometry_id, status, metrics_json, meta_json, "
            "sample_columns_json from runs order by id"
        ).fetchall()
        chunks = "select chunk_index, t0, n, data from samples where run_id = ? order by chunk_index"
        return [(*r, con.execute(chunks, (r[0],)).fetchall()) for r in runs]


@pytest.mark.parametrize("closed", [False, True], ids=["open", "closed"])
def test_two_jobs_store_exactly_what_one_job_stores(tmp_path: Path, closed: bool) -> None:
    loop = ["--closed-loop"] if closed else []
    out = {}
    for jobs in ("1", "2"):
        db = tmp_path / f"j{jobs}.db"
        r = _cli("experiment", "all", "--repeat", "2", *loop, "--db", str(db), "--json", "--jobs", jobs)
        assert r.returncode == 0, r.stderr[-2000:]
        out[jobs] = (r.stdout, _stored(db))
    assert len(out["1"][1]) == 6 and all(run[-1] for run in out["1"][1])  # 3 × 2 runs, with samples
    assert out["2"] == out["1"]


def test_an_error_in_a_worker_is_the_same_one_line_exit_2(tmp_path: Path) -> None:
    # A 2.5 m arena: rotate90 fits, line3m (a run in a worker) leaves it.
    env = {"OMNIBALL_ARENA_HALF_SIZE_M": "2.5"}
    got = {}
    for jobs in ("1", "2"):
        db = tmp_path / f"e{jobs}.db"
        r = _cli("experiment", "all", "--repeat", "2", "--db", str(db), "--json", "--jobs", jobs, env=env)
        assert r.returncode == 2, r.stderr[-2000:]
        assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: experiment 'all': line3m"), r.stderr
        got[jobs] = (r.stderr, _stored(db))
    assert got["2"] == got["1"]
    assert len(got["1"][1]) == 2  # the rotate90 runs before it were stored, as one after the other


def test_jobs_is_checked_and_refused_with_live(tmp_path: Path) -> None:
    for argv, message in (
        (["--jobs", "0"], "--jobs = 0: must be within [1, "),
        (["--jobs", "2", "--live"], "--jobs = 2: only"),
    ):
        r = _cli("experiment", "rotate90", "--db", str(tmp_path / "x.db"), *argv)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and message in r.stderr, r.stderr


class _Odd(Exception):
    """An exception whose __init__ does not take its own ``args`` back (pickle would fail)."""

    def __init__(self, a: int, b: int) -> None:
        self.total = a + b
        super().__init__(f"odd {a} + {b}")


def _fails_at_3(k: int) -> int:
    if k == 3:
        raise InvalidParameter("k", k, "must not be 3")
    if k == 5:
        raise _Odd(2, 3)
    return k * k


def test_fork_map_keeps_order_and_raises_the_workers_exception_as_it_was() -> None:
    assert list(fork_map(_fails_at_3, [0, 1, 2], 2)) == [0, 1, 4]
    got = []
    with pytest.raises(InvalidParameter) as info:
        for v in fork_map(_fails_at_3, list(range(8)), 2):
            got.append(v)
    assert got == [0, 1, 4]  # the results before the failing item, in order
    e = info.value
    assert (str(e), e.field, e.value, e.rule) == ("k = 3: must not be 3", "k", 3, "must not be 3")
    assert any("raised in a worker process" in n for n in e.__notes__)
    with pytest.raises(_Odd) as odd:
        list(fork_map(_fails_at_3, [4, 5], 2))
    assert (str(odd.value), odd.value.total) == ("odd 2 + 3", 5)
    assert signal.getsignal(signal.SIGINT) is not signal.SIG_IGN  # only the workers ignore Ctrl-C
