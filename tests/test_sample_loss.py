"""No silent sample loss: another connection holds the database's write lock for 8 s during a
live run of the real ``omniball serve`` (the control process, the simulator on the pty, a real
SQLite file). Within the writer's memory budget nothing is lost; beyond it the run records the
gap and says so."""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from omniball.web.formatting import metrics_md, runs_table_md
from omniball.web.service import RunSummary

from tests.serverproc import ServerProc, start_server, wait_for

LINE = {
    "waypoints": [{"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}, {"x_m": 3.0, "y_m": 0.0, "heading_deg": 0.0}]
}
LOCK_S = 8.0  # longer than the server's 5 s busy timeout: a plain retry-less commit fails


def _hold_lock(db: Path, seconds: float, held: threading.Event) -> None:
    conn = sqlite3.connect(db, timeout=10.0, isolation_level=None)
    try:
        conn.execute("BEGIN IMMEDIATE")  # the write lock: every other writer gets SQLITE_BUSY
        held.set()
        time.sleep(seconds)
        conn.execute("ROLLBACK")
    finally:
        conn.close()


def _run_under_lock(srv: ServerProc, c: httpx.Client) -> tuple[dict[str, Any], np.ndarray]:
    """Start a run, hold the lock for LOCK_S from about 0.3 s into it; the run once stored and
    its stored time column."""
    r = c.post("/api/runs", json=LINE)
    assert r.status_code == 201, r.text
    rid = r.json()["id"]
    assert wait_for(lambda: c.get("/api/status").json()["active_run"] is not None, 5.0, 0.02)
    time.sleep(0.3)
    held = threading.Event()
    locker = threading.Thread(target=_hold_lock, args=(srv.db, LOCK_S, held))
    locker.start()
    assert held.wait(10.0)
    # Reads go on under the lock (WAL); the run's end cannot be stored until it is released.
    assert c.get(f"/api/runs/{rid}").status_code == 200
    locker.join()
    assert wait_for(lambda: c.get(f"/api/runs/{rid}").json()["status"] != "running", 30.0, 0.1)
    assert wait_for(lambda: c.get("/api/status").json()["mode"] == "idle", 10.0, 0.05)
    # The writer commits its last rows (and any gap) within its interval after the run's end.
    run: dict[str, Any] = {}

    def stored() -> bool:
        nonlocal run
        run = c.get(f"/api/runs/{rid}").json()
        expected = int(run["metrics"]["samples"]) - int(run["metrics"].get("lost_samples", 0))
        return int(c.get(f"/api/runs/{rid}/samples").json()["count"]) >= expected

    wait_for(stored, 10.0, 0.2)
    time.sleep(1.0)  # longer than the commit interval: a gap still held would be stored by now
    run = c.get(f"/api/runs/{rid}").json()
    t = np.array(c.get(f"/api/runs/{rid}/samples").json()["data"]["t_s"], dtype=float)
    return run, t


def test_a_lock_within_the_budget_loses_no_row(tmp_path: Path) -> None:
    srv = start_server(tmp_path, timeout_s=120.0)
    try:
        with srv.client(lease=True, timeout=30.0) as c:
            run, t = _run_under_lock(srv, c)
            assert run["status"] == "completed", run
            assert "lost_samples" not in run["metrics"]
            # Every row the control loop recorded is stored, in order, without a hole.
            assert len(t) == int(run["metrics"]["samples"]) > 300
            assert np.all(np.diff(t) > 0) and float(np.diff(t).max()) < 0.1
            events = c.get("/api/events").json()
            assert not [e for e in events if e["detail"].get("status") == "sample_gap"]
        assert "retrying" in srv.output()  # the lock was met, not missed
    finally:
        srv.stop()


def test_a_lock_beyond_the_budget_records_the_gap(tmp_path: Path) -> None:
    config = tmp_path / "small-buffer.toml"
    config.write_text("sample_buffer_bytes = 16384\n")  # ~90 rows of 23 float64: under 1 s
    srv = start_server(tmp_path, "--config", str(config), timeout_s=120.0)
    try:
        with srv.client(lease=True, timeout=30.0) as c:
            run, t = _run_under_lock(srv, c)
            m = run["metrics"]
            assert run["status"] == "completed_with_gaps", run
            assert m["sample_gaps"] >= 1 and m["lost_samples"] > 100, m
            assert len(t) + int(m["lost_samples"]) == int(m["samples"])  # stored + lost = recorded
            gaps = [e for e in c.get("/api/events").json() if e["detail"].get("status") == "sample_gap"]
            assert gaps and all(e["run_id"] == run["id"] for e in gaps)
            lost = sum(int(e["detail"]["rows"]) for e in gaps)
            assert lost == int(m["lost_samples"])
            # The stored samples have the hole the gap names, the newest rows (within the
            # budget) are kept, and every other hole in the time axis is a recorded gap.
            spans = [(e["detail"]["from_t_s"], e["detail"]["to_t_s"]) for e in gaps]
            for lo, hi in spans:
                assert not np.any((t >= lo) & (t <= hi)), (lo, hi)
                assert np.any(t > hi), "the newest rows were dropped"
            for i in np.nonzero(np.diff(t) > 0.1)[0]:
                assert any(t[i] < lo <= hi < t[i + 1] for lo, hi in spans), (t[i], t[i + 1], spans)
        assert "sample rows dropped" in srv.output()
    finally:
        srv.stop()


def test_the_page_shows_a_run_with_gaps() -> None:
    gaps = {"samples": 470.0, "lost_samples": 412.0, "sample_gaps": 1.0, "final_position_error_m": 0.004}
    runs = [
        RunSummary(8, "plan", "completed_with_gaps", 1.7e9, 1.7e9 + 5, "L", 3, 4.7, 4.6, gaps),
        RunSummary(7, "plan", "completed", 1.7e9, 1.7e9 + 5, "L", 3, 4.7, 4.6, {"samples": 470.0}),
    ]
    table = runs_table_md(runs)
    assert "| **completed_with_gaps** (412 samples lost) |" in table
    assert "| completed |" in table and table.count("samples lost") == 1
    review = metrics_md(runs[0])
    assert "| lost samples | 412 |" in review and "| sample gaps | 1 |" in review
    assert "| status | completed_with_gaps |" in review
