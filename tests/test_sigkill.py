"""A SIGKILL of the real ``omniball serve`` mid-run loses at most one commit interval of
samples, and the next start on the same file ends the run (``interrupted``, ``ended_at`` at
its last stored sample) with metrics computed from the stored samples."""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

import numpy as np
from omniball.server.storage.writer import FLUSH_INTERVAL_S

from tests.serverproc import start_server, wait_for

LONG = {
    "waypoints": [{"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}, {"x_m": 6.0, "y_m": 0.0, "heading_deg": 0.0}]
}
#: The control process sends its rows to the server every 20 ms; a status is 20 ms old at most.
IN_FLIGHT_S = 0.05


def _stored(db: Path, run_id: int) -> tuple[str, np.ndarray]:
    """The run's status and the time column of its stored samples, read straight from the file."""
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        (status, cols) = conn.execute(
            "SELECT status, sample_columns_json FROM runs WHERE id = ?", (run_id,)
        ).fetchone()
        ncols = len(json.loads(cols))
        blobs = conn.execute(
            "SELECT data FROM samples WHERE run_id = ? ORDER BY chunk_index", (run_id,)
        ).fetchall()
    finally:
        conn.close()
    data = np.frombuffer(b"".join(bytes(b[0]) for b in blobs), dtype="<f8").reshape(-1, ncols)
    return str(status), data[:, 0].copy()


def test_sigkill_mid_run_loses_at_most_one_commit_interval(tmp_path: Path) -> None:
    srv = start_server(tmp_path, timeout_s=120.0)
    db = srv.db
    try:
        with srv.client(lease=True) as c:
            r = c.post("/api/runs", json=LONG)
            assert r.status_code == 201, r.text
            rid = r.json()["id"]
            # Poll until the run is well under way, then kill right after a status read.
            while True:
                st = c.get("/api/status").json()
                polled_at = time.monotonic()
                if st["active_run"] is not None and st["active_run"]["elapsed_s"] >= 2.0:
                    break
                time.sleep(0.02)
        # The control process sends a period's rows before its status: every row up to
        # ``polled_s`` had reached the sample writer when that status was read.
        polled_s = st["active_run"]["elapsed_s"]
        killed_s = polled_s + (time.monotonic() - polled_at)
        srv.kill()  # SIGKILL: no shutdown, no final commit
    finally:
        srv.stop()
    status, t = _stored(db, rid)
    assert status == "running"  # as the killed server left it
    print(
        f"SIGKILL {killed_s:.3f} s into the run: last stored sample {t[-1]:.3f} s, lost "
        f"{killed_s - float(t[-1]):.3f} s ({polled_s - float(t[-1]):.3f} s of rows the writer had)"
    )
    # What had reached the writer is stored but for one commit interval (a starved server
    # receives late too: that part is the pipe's, not the database's).
    assert polled_s - float(t[-1]) <= FLUSH_INTERVAL_S + IN_FLIGHT_S, (polled_s, float(t[-1]))
    assert len(t) > 150 and float(np.diff(t).max()) < 0.1  # committed rows have no hole

    again = start_server(tmp_path, db=db, timeout_s=120.0)
    try:
        with again.client() as c:
            run = c.get(f"/api/runs/{rid}").json()
            assert run["status"] == "interrupted"
            assert run["ended_at"] is not None
            assert abs(run["ended_at"] - (run["started_at"] + float(t[-1]))) < 1e-6
            m = run["metrics"]
            assert m["samples"] == len(t) and m["recorded_s"] == float(t[-1])
            assert 1.5 < m["duration_s"] <= float(t[-1])  # it was moving when it was killed
            assert m["planned_duration_s"] > m["duration_s"]
            assert m["rms_position_error_m"] >= 0.0 and "final_position_error_m" in m
            events = [e for e in c.get("/api/events").json() if e["run_id"] == rid]
            assert [e["detail"]["status"] for e in events][-1] == "interrupted"
            # A new run may start: the interrupted one no longer blocks the console.
            with again.client(lease=True) as owner:
                assert owner.post("/api/runs", json=LONG).status_code == 201
                assert wait_for(lambda: owner.get("/api/status").json()["active_run"] is not None, 5.0)
                owner.post(f"/api/runs/{rid + 1}/abort")
    finally:
        again.stop()
