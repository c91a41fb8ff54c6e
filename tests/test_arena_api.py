"""The arena and the plan caps through the real ``omniball serve`` (uvicorn on 127.0.0.1, the
simulated robot behind the emulator on a pty): refusals are 422s naming the field, before
anything moves or any sample array is allocated."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.serverproc import ServerProc, start_server

RADIUS = "the robot's 0.25 m radius"  # diamond-4: its balls 0.25 m from the centre


def _wp(x: float, y: float = 0.0) -> dict[str, float]:
    return {"x_m": x, "y_m": y, "heading_deg": 0.0}


def _zigzag(n: int) -> list[dict[str, float]]:
    """``n`` legs of 3 m back and forth on the x axis (4.1 s each at the paper's limits)."""
    return [_wp(3.0 * (i % 2)) for i in range(n + 1)]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    srv = start_server(tmp_path_factory.mktemp("arena"))
    yield srv
    assert srv.stop() == 0, srv.output()


def _refused(r: object, loc: list[str], msg: str) -> None:
    import httpx

    assert isinstance(r, httpx.Response)
    assert r.status_code == 422, r.text[:500]
    detail = r.json()["detail"][0]
    assert detail["loc"] == loc, detail
    assert msg in detail["msg"], detail


def _peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmHWM")


def test_a_run_with_a_waypoint_outside_the_arena_is_refused_before_moving(server: ServerProc) -> None:
    with contextlib.closing(server.client(lease=True)) as c:
        before = len(c.get("/api/runs").json())
        r = c.post("/api/runs", json={"waypoints": [_wp(0), _wp(3), _wp(100)]})
        _refused(r, ["body", "waypoints", "2"],
                 f"waypoint 2 (100.00, 0.00) m is outside the arena (±10 m less {RADIUS})")  # fmt: skip
        # Inside ±10 m, but the robot's footprint would not be.
        r = c.post("/api/runs", json={"waypoints": [_wp(0), _wp(9.9)]})
        _refused(r, ["body", "waypoints", "1"], "waypoint 1 (9.90, 0.00) m is outside the arena")
        # A stored path is checked the same way when it is run.
        p = c.post("/api/paths", json={"name": "too far", "waypoints": [_wp(0), _wp(0, -50)]})
        assert p.status_code == 201, p.text
        r = c.post("/api/runs", json={"path_id": p.json()["id"]})
        _refused(r, ["body", "waypoints", "1"], "waypoint 1 (0.00, -50.00) m is outside the arena")
        st = c.get("/api/status").json()
        assert st["mode"] == "idle" and st["active_run"] is None
        assert len(c.get("/api/runs").json()) == before  # nothing stored


def test_a_run_longer_than_max_run_duration_is_refused(server: ServerProc) -> None:
    with contextlib.closing(server.client(lease=True)) as c:
        before = len(c.get("/api/runs").json())
        r = c.post("/api/runs", json={"waypoints": _zigzag(80)})  # ~330 s
        _refused(r, ["body", "duration_s"], "longer than 300 s")
        assert c.get("/api/status").json()["mode"] == "idle"
        assert len(c.get("/api/runs").json()) == before


def test_plan_with_a_tiny_acceleration_is_refused_fast_and_small(server: ServerProc) -> None:
    """Today's main answered this with 1.6 GB of JSON and 4.5 GB of server memory."""
    params = {
        "linear": {"max_speed_m_s": 1.143, "accel_m_s2": 1e-9, "decel_m_s2": 0.95},
        "angular": {"max_speed_deg_s": 122.7, "accel_deg_s2": 43.82, "decel_deg_s2": 92.25},
    }
    with server.client(timeout=30.0) as c:
        t0 = time.monotonic()
        r = c.post("/api/plan", json={"waypoints": [_wp(0), _wp(3)], "params": params})
        elapsed = time.monotonic() - t0
        _refused(r, ["body", "duration_s"], "the plan lasts 77459.7 s, longer than 300 s")
        assert "max_run_duration_s" in r.text
    assert len(r.content) < 4096
    assert elapsed < 5.0  # a closed-form refusal; generous for a loaded 2-core machine
    assert _peak_rss_mb(server.proc.pid) < 1024.0


def test_plan_sample_cap_and_arena(server: ServerProc) -> None:
    with server.client() as c:
        # 60 legs (~246 s, under the duration cap) at 1 ms: ~246 000 samples > 200 000.
        r = c.post("/api/plan", json={"waypoints": _zigzag(60), "dt_ms": 1.0})
        _refused(r, ["body", "dt_s"], "needs more than 200000 samples (setting max_plan_samples)")
        ok = c.post("/api/plan", json={"waypoints": _zigzag(60), "dt_ms": 10.0, "samples": False})
        assert ok.status_code == 200, ok.text[:300]
        r = c.post("/api/plan", json={"waypoints": [_wp(0), _wp(0, 12)]})
        _refused(r, ["body", "waypoints", "1"], "waypoint 1 (0.00, 12.00) m is outside the arena")


def test_openapi_documents_the_refusals(server: ServerProc) -> None:
    with server.client() as c:
        spec = c.get("/openapi.json").json()
    for path in ("/api/plan", "/api/runs"):
        text = spec["paths"][path]["post"]["responses"]["422"]["description"]
        assert "arena" in text and "max_run_duration_s" in text and "max_plan_samples" in text
