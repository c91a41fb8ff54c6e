"""``/api/calibrations``: the Table I loop over HTTP (real uvicorn, real SQLite file)."""

from __future__ import annotations

from pathlib import Path

from tests.serverproc import start_server, wait_for


def test_calibration_job_progress_result_and_accept(tmp_path: Path) -> None:
    srv = start_server(tmp_path)
    try:
        with srv.client(lease=True, timeout=30.0) as c:
            bad = c.post("/api/calibrations", json={"repeat": -3})
            assert bad.status_code == 422 and "repeat" in bad.text
            r = c.post("/api/calibrations", json={"repeat": 2, "max_iterations": 3})
            assert r.status_code == 202, r.text
            job = r.json()["id"]
            assert c.post("/api/calibrations", json={}).status_code == 409  # one at a time
            seen: list[dict[str, object]] = []

            def done() -> bool:
                body = c.get(f"/api/calibrations/{job}").json()
                if body["progress"]:
                    seen.append(body["progress"])
                return bool(body["status"] != "running")

            assert wait_for(done, 120.0, 0.2)
            body = c.get(f"/api/calibrations/{job}").json()
            assert body["status"] in ("converged", "stable", "max_iterations"), body
            assert seen and seen[-1]["runs_done"] >= 1
            result = body["result"]
            assert result["new_param_set_id"] is not None and result["diff"]
            before = next(p for p in c.get("/api/params").json() if p["active"])
            acc = c.post(f"/api/calibrations/{job}/accept")
            assert acc.status_code == 200 and acc.json()["decision"] == "accepted"
            after = next(p for p in c.get("/api/params").json() if p["active"])
            assert after["id"] == result["new_param_set_id"] != before["id"]
            assert after["provenance"] == "calibration"
            assert c.post(f"/api/calibrations/{job}/reject").status_code == 409  # decided already
            runs = c.get("/api/runs", params={"limit": 1000}).json()
            assert any(r["kind"] in ("calibration", "experiment") for r in runs)
    finally:
        srv.stop()
