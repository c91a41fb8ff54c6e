"""The whole console on emulated RoboClaws (``serve --robot sim --controller roboclaw``: two
addresses, 0x80 and 0x81, four motors, in the simulator's own process over its Unix socket):
a run, jog with the dead-man, e-stop, and the serial timeout stopping the motors when the host
goes silent. One server for the module."""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from omniball.drivers.sim.sim_process import SharedPose
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.sync.connection import Connection

from tests.serverproc import ROOT, ServerProc, start_server, wait_for

LINE = [{"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}, {"x_m": 0.4, "y_m": 0.0, "heading_deg": 0.0}]
SOCKET_RE = re.compile(r"robot:\s+sim \(emulated RoboClaws\) on unix://(\S+)/controller\.sock")
CONTROL_RE = re.compile(r"omniball control process \(pid (\d+)\)")


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    server = start_server(tmp_path_factory.mktemp("roboclaw-console"), "--controller", "roboclaw")
    yield server
    assert server.stop() == 0, server.output()


def _lease(c: httpx.Client) -> dict[str, str]:
    r = c.post("/api/control", json={"takeover": True})
    assert r.status_code == 200, r.text
    lease = r.json().get("lease")
    return {"X-Control-Lease": lease} if lease else {}


def _jog_url(srv: ServerProc, headers: dict[str, str]) -> str:
    lease = headers.get("X-Control-Lease")
    return f"ws://127.0.0.1:{srv.http_port}/api/jog" + (f"?lease={lease}" if lease else "")


def _drain(ws: Connection) -> None:
    """Read (and drop) the jog socket's replies until it closes."""

    def run() -> None:
        with contextlib.suppress(ConnectionClosed):
            while True:
                ws.recv()

    threading.Thread(target=run, daemon=True).start()


@contextlib.contextmanager
def _jogging(ws: Connection, vx_m_s: float) -> Iterator[None]:
    """Jog messages at 20 Hz (the dead-man's 200 ms never runs out) while the block runs."""
    stop = threading.Event()

    def jog() -> None:
        while not stop.is_set():
            ws.send(json.dumps({"vx": vx_m_s, "vy": 0.0, "wz": 0.0}))
            time.sleep(0.05)

    jogger = threading.Thread(target=jog, daemon=True)
    jogger.start()
    try:
        yield
    finally:
        stop.set()
        jogger.join()


def _applied_moving(c: httpx.Client, above: float) -> bool:
    return any(abs(d) > above for d in c.get("/api/status").json()["applied_duty"])


def test_a_run_moves_the_robot_on_roboclaws(srv: ServerProc) -> None:
    assert "RoboClaw emulator + plant" in srv.output()
    with srv.client() as c:
        h = _lease(c)
        r = c.post("/api/runs", json={"waypoints": LINE}, headers=h)
        assert r.status_code in (200, 201), r.text
        run_id = int(r.json()["id"])
        assert wait_for(lambda: c.get(f"/api/runs/{run_id}").json()["status"] != "running", 30.0)
        run = c.get(f"/api/runs/{run_id}").json()
        assert run["status"] == "completed", run
        assert run["metrics"]["final_position_error_m"] < 0.1
        st = c.get("/api/status").json()
        assert st["pose"]["x_m"] > 0.3  # it drove the 0.4 m line
        t = c.get(f"/api/runs/{run_id}/samples").json()["data"]["t_s"]
    steps = [b - a for a, b in itertools.pairwise(t)]
    err_ms = sorted(abs(s - 0.01) * 1e3 for s in steps)
    print(
        "loop period error over RoboClaw 115200, 4 motors on 0x80/0x81: "
        f"median {statistics.median(err_ms):.2f} ms, p99 {err_ms[int(0.99 * (len(err_ms) - 1))]:.2f} ms, "
        f"max {err_ms[-1]:.2f} ms ({len(steps)} periods)"
    )


def test_jog_with_the_deadman_then_estop(srv: ServerProc) -> None:
    with srv.client() as c:
        h = _lease(c)
        with connect(_jog_url(srv, h)) as ws:
            _drain(ws)
            with _jogging(ws, 0.2):
                # Applied duty is read back from the RoboClaws (ReadPWMs), round robin.
                assert wait_for(lambda: _applied_moving(c, 0.02), 10.0)
                assert c.get("/api/status").json()["mode"] == "jog"
            # Quiet: the dead-man stops it.
            assert wait_for(lambda: all(d == 0 for d in c.get("/api/status").json()["applied_duty"]), 3.0)
            with _jogging(ws, 0.2):  # e-stop while the operator keeps jogging
                assert wait_for(lambda: _applied_moving(c, 0.02), 10.0)
                assert c.post("/api/estop", json={}).status_code == 200
                assert wait_for(lambda: c.get("/api/status").json()["controller_state"] == "ESTOP", 2.0)
                assert c.get("/api/status").json()["estopped"]
                assert wait_for(lambda: not _applied_moving(c, 0.0), 2.0)
                time.sleep(0.3)
                assert not _applied_moving(c, 0.0)  # latched: the jog messages drive nothing
        assert c.post("/api/estop/clear", json={}, headers=h).status_code == 200
        assert wait_for(lambda: not c.get("/api/status").json()["estopped"], 5.0)


def test_serial_timeout_stops_the_motors_when_the_host_goes_silent(srv: ServerProc) -> None:
    """Freeze the control process mid-jog (SIGSTOP): the RoboClaws hear nothing, stop at their
    200 ms serial timeout, and the plant (in the simulator process) comes to rest; when the host
    wakes the driver latches LINK and the console reports the fault."""
    sock_dir, control = SOCKET_RE.search(srv.output()), CONTROL_RE.search(srv.output())
    assert sock_dir is not None and control is not None, srv.output()
    pose = SharedPose(Path(sock_dir.group(1)) / "pose")
    pid = int(control.group(1))
    with srv.client() as c:
        h = _lease(c)
        with connect(_jog_url(srv, h)) as ws:
            _drain(ws)
            with _jogging(ws, 0.3):
                assert wait_for(lambda: _applied_moving(c, 0.05), 10.0)
                time.sleep(0.5)  # at speed
                os.kill(pid, signal.SIGSTOP)  # mid-jog: the last message is under 50 ms old
            try:
                t_stop = time.monotonic()
                x0 = pose.true_pose().x_m
                time.sleep(0.7)  # timeout 0.2 s + the plant's deceleration from 0.3 m/s
                x1 = pose.true_pose().x_m
                time.sleep(0.4)
                x2 = pose.true_pose().x_m
            finally:
                os.kill(pid, signal.SIGCONT)
            # Without the timeout it would go on at 0.3 m/s: 0.12 m in the last 0.4 s.
            assert abs(x2 - x1) < 0.005, (x0, x1, x2, time.monotonic() - t_stop)
            # No new jog message: one would start a new session, which clears the fault and arms.
            ok = wait_for(lambda: c.get("/api/status").json()["controller_state"] == "FAULT", 5.0)
            assert ok, c.get("/api/status").json()
        jog = c.get("/api/runs", params={"kind": "jog"}).json()[0]
        assert wait_for(lambda: c.get(f"/api/runs/{jog['id']}").json()["status"] == "faulted", 5.0), jog
        message = str(c.get("/api/status").json()["message"])
        assert "faults LINK" in message, message
    pose.close()


def test_a_paper_experiment_live_on_roboclaws(tmp_path: Path) -> None:
    """``omniball experiment rotate90 --live --controller roboclaw``: the paper's 90° turn in real
    time on emulated RoboClaws; the atom preset's heading error is within the paper's band
    (4 ± 1.2°, three sigma). A baud RoboClaw packet serial does not use is refused for it."""
    cmd = [sys.executable, "-m", "omniball.server.cli", "experiment", "rotate90", "--repeat", "1", "--live"]
    cmd += ["--controller", "roboclaw", "--db", str(tmp_path / "exp.db")]
    bad = subprocess.run([*cmd, "--baud", "9600"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "baud = 9600: RoboClaw packet serial" in bad.stderr, bad.stderr
    out = subprocess.run([*cmd, "--json"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert abs(result["heading_error_deg"]["mean"]) < 4 + 3 * 1.2, result
    assert result["position_error_m"]["mean"] < 0.1, result
