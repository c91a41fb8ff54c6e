"""Closed-loop runs and live calibration over HTTP: the real ``omniball serve`` (uvicorn on
127.0.0.1, the control loop in its child process, the simulator behind the pty, SQLite)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx

from tests.serverproc import start_server, wait_for

LINE = {
    "waypoints": [{"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}, {"x_m": 1.5, "y_m": 0.0, "heading_deg": 0.0}]
}


def _run_done(c: httpx.Client, run_id: int) -> dict[str, Any]:
    assert wait_for(lambda: c.get(f"/api/runs/{run_id}").json()["status"] != "running", 20.0, 0.1)
    body: dict[str, Any] = c.get(f"/api/runs/{run_id}").json()
    return body


def test_closed_loop_run_and_live_calibration_cancel(tmp_path: Path) -> None:
    srv = start_server(tmp_path)
    try:
        with srv.client(lease=True, timeout=30.0) as c:
            bad = c.post("/api/runs", json={**LINE, "closed_loop": "sometimes"})
            assert bad.status_code == 422 and "closed_loop" in bad.text
            assert c.get("/api/runs").json() == []  # a refused request writes nothing
            r = c.post("/api/runs", json={**LINE, "closed_loop": True})
            assert r.status_code == 201, r.text
            run = _run_done(c, r.json()["id"])
            assert run["status"] == "completed" and run["meta"]["closed_loop"] is True
            assert run["metrics"]["final_position_error_m"] <= 0.02, run["metrics"]
            assert abs(run["metrics"]["final_heading_error_deg"]) <= 1.0, run["metrics"]

            bad = c.post("/api/calibrations", json={"executor": "sideways"})
            assert bad.status_code == 422
            assert bad.json()["detail"][0]["loc"] == ["body", "executor"]
            body = {"executor": "live", "experiments": ["line3m"], "repeat": 1, "max_iterations": 1}
            r = c.post("/api/calibrations", json=body)
            assert r.status_code == 202, r.text
            job = r.json()["id"]
            # The robot itself drives the experiment: a run of the session streams.
            assert wait_for(lambda: c.get("/api/status").json()["active_run"] is not None, 15.0, 0.1)
            status = c.get("/api/status").json()
            assert status["active_run"]["kind"] == "calibration"
            assert c.post("/api/runs", json=LINE).status_code == 409  # the robot is busy
            assert c.post(f"/api/calibrations/{job}/cancel").status_code == 200
            state = lambda: c.get(f"/api/calibrations/{job}").json()["status"]  # noqa: E731
            assert wait_for(lambda: state() != "running", 15.0, 0.1)
            assert c.get(f"/api/calibrations/{job}").json()["status"] == "aborted"
            assert wait_for(lambda: c.get("/api/status").json()["mode"] == "idle", 5.0, 0.1)
            runs = c.get("/api/runs", params={"kind": "calibration"}).json()
            assert runs and runs[0]["status"] == "aborted"
    finally:
        srv.stop()


def test_live_calibration_needs_a_pose(tmp_path: Path) -> None:
    srv = start_server(tmp_path, "--pose", "none")
    try:
        with srv.client(lease=True) as c:
            r = c.post("/api/calibrations", json={"executor": "live"})
            assert r.status_code == 409 and "no measured pose" in r.text
            r = c.post("/api/runs", json={**LINE, "closed_loop": True})
            assert r.status_code == 422 and "needs a measured pose" in r.text
            assert c.get("/api/runs").json() == []
    finally:
        srv.stop()
