"""Jog over the websocket, the deadman, SIGKILL recovery, and access control off loopback."""

from __future__ import annotations

import json
import math
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from omniball.server.storage import open_database
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from tests.serverproc import LEASE, ServerProc, start_server, wait_for

ROOT = Path(__file__).resolve().parent.parent


def _pose(c: httpx.Client) -> dict[str, float]:
    p: dict[str, float] = c.get("/api/status").json()["pose"]
    return p


def _mean_pose(c: httpx.Client, n: int = 10) -> tuple[float, float]:
    xs, ys = [], []
    for _ in range(n):
        p = _pose(c)
        xs.append(p["x_m"])
        ys.append(p["y_m"])
        time.sleep(0.04)  # the camera runs at 30 Hz: one new frame each
    return sum(xs) / n, sum(ys) / n


@pytest.fixture(scope="module")
def page_console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    """The console on loopback with the page, for the jog test and the origin test (a server
    start costs seconds of CPU on a 2-core machine)."""
    srv = start_server(tmp_path_factory.mktemp("jog"), viser=True, timeout_s=90.0)
    yield srv
    assert srv.stop() == 0, srv.output()


def test_jog_moves_and_deadman_stops(page_console: ServerProc) -> None:
    srv = page_console
    with srv.client(lease=True) as c, connect(
        f"ws://127.0.0.1:{srv.http_port}/api/jog?lease={c.headers[LEASE]}"
    ) as ws:
        assert wait_for(lambda: _pose(c) is not None, 3.0)
        start = _pose(c)
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            ws.send(json.dumps({"vx": 1.0, "vy": 0.0, "wz": 0.0}))
            assert json.loads(ws.recv())["ok"] is True
            time.sleep(0.05)
        moved = _pose(c)
        assert moved["x_m"] - start["x_m"] > 0.2  # forward at up to 0.5 m/s with 0.65 m/s² ramp
        st = c.get("/api/status").json()
        assert st["mode"] == "jog" and st["active_run"]["kind"] == "jog"
        # Silence: the deadman (200 ms) zeroes the command at once, as an e-stop does; the
        # robot then stops at its own deceleration (0.5 m/s / 0.95 m/s² ≈ 0.53 s).
        silent_at = time.monotonic()
        assert wait_for(lambda: all(d == 0.0 for d in c.get("/api/status").json()["duty"]), 2.0)
        stopped_after = time.monotonic() - silent_at
        assert stopped_after < 0.25 + 0.53 + 0.3
        # At rest by then: the mean of ten camera poses (σ 5 mm each) does not move.
        time.sleep(max(0.0, silent_at + 0.25 + 0.53 + 0.3 - time.monotonic()))
        a = _mean_pose(c)
        time.sleep(0.3)
        b = _mean_pose(c)
        assert math.hypot(b[0] - a[0], b[1] - a[1]) < 0.01
        bad = {"vx": 2.0, "vy": 0, "wz": 0}
        ws.send(json.dumps(bad))
        reply = json.loads(ws.recv())
        assert reply["ok"] is False and "vx" in reply["error"]

    # The jog session is stored as a run of kind jog with samples.
    def jog_done() -> bool:
        runs = c.get("/api/runs", params={"kind": "jog"}).json()
        return bool(runs) and runs[0]["status"] == "completed"

    with srv.client() as c:
        assert wait_for(jog_done, 6.0)
        run = c.get("/api/runs", params={"kind": "jog"}).json()[0]
        assert c.get(f"/api/runs/{run['id']}/samples").json()["count"] > 100


def test_sigkill_mid_run_then_restart_marks_interrupted(tmp_path: Path) -> None:
    srv = start_server(tmp_path)
    waypoints = json.loads((ROOT / "examples" / "line_3m.json").read_text())["waypoints"]
    with srv.client(lease=True) as c:
        run_id = c.post("/api/runs", json={"waypoints": waypoints}).json()["id"]
    time.sleep(2.0)
    killed_at = 2.0
    srv.kill()
    srv2 = start_server(tmp_path, db=srv.db)
    try:
        with srv2.client() as c:
            run = c.get(f"/api/runs/{run_id}").json()
            assert run["status"] == "interrupted"
            n = c.get(f"/api/runs/{run_id}/samples").json()["count"]
        # 100 Hz; commits at least every 0.5 s, so at most ~0.6 s is lost.
        assert n >= (killed_at - 0.7) * 100, n
        assert n <= (killed_at + 0.5) * 100
    finally:
        srv2.stop()
    db = open_database(srv.db)
    try:
        assert db.get_run(run_id).status.value == "interrupted"
    finally:
        db.close()


def _lan_ip() -> str | None:
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))
            ip = str(s.getsockname()[0])
    except OSError:
        return None
    return None if ip.startswith("127.") else ip


def test_token_required_off_loopback(tmp_path: Path) -> None:
    srv = start_server(tmp_path, host="0.0.0.0")
    try:
        token_file = srv.db.with_suffix(".token")
        assert token_file.stat().st_mode & 0o777 == 0o600
        token = token_file.read_text().strip()
        assert token in srv.output()  # printed once at first start
        with srv.client() as c:
            assert c.get("/api/status").status_code == 401  # reads need the token too (issue 11)
            assert c.get("/api/status", headers={"Authorization": f"Bearer {token}"}).status_code == 200
            assert c.post("/api/estop/clear").status_code == 401
            assert c.post("/api/plan", json={}).status_code == 401
            ok = c.post("/api/control", json={}, headers={"Authorization": f"Bearer {token}"})
            assert ok.status_code == 200
            assert (
                c.post("/api/control", json={}, headers={"Authorization": "Bearer wrong"}).status_code == 401
            )
        with pytest.raises(InvalidStatus):
            with connect(f"ws://127.0.0.1:{srv.http_port}/api/telemetry"):
                pass
        with connect(f"ws://127.0.0.1:{srv.http_port}/api/telemetry?token={token}") as ws:
            assert "link" in json.loads(ws.recv())
    finally:
        srv.stop()


def test_websocket_origin_checked(page_console: ServerProc) -> None:
    # With the page: its origin is the one foreign origin allowed (none with --no-viser).
    srv = page_console
    with pytest.raises(InvalidStatus):
        with connect(f"ws://127.0.0.1:{srv.http_port}/api/telemetry", origin="http://evil.example"):  # type: ignore[arg-type]
            pass
    with connect(
        f"ws://127.0.0.1:{srv.http_port}/api/telemetry", origin=f"http://127.0.0.1:{srv.viser_port}"
    ) as ws:  # type: ignore[arg-type]
        msg = json.loads(ws.recv())
        assert msg["link"] == "connected"
    with pytest.raises(InvalidStatus):
        with connect(f"ws://127.0.0.1:{srv.http_port}/api/jog?client=viser-1&key=forged"):
            pass
