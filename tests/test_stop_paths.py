"""The stop paths always work (issue 11, section 3), through the real ``omniball serve``.

- the jog dead-man counts from the last message *received*, whatever the rate, and stops as
  hard as an e-stop; a binary frame closes the jog socket with 1003;
- one console per database: a second ``serve`` on the same file is refused and touches nothing;
- e-stop answers within 100 ms and zeroes the duty with the bookkeeping broken (a run record
  changed under the console, the database locked, the control process hung), and SIGINT still
  stops the server;
- an e-stopped run's record covers the settle period;
- ``status()`` writes nothing; a link loss is logged once down and once up.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from omniball.server.app import open_console
from omniball.server.console.service import ConsoleService
from omniball.server.control.hosts import ThreadHost
from omniball.server.control.jog import JOG_DEADMAN_S
from omniball.server.control.loop import SETTLE_S
from omniball.server.settings import Settings
from omniball.server.storage import EventKind, open_database
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.sync.connection import Connection

from tests.serverproc import ROOT, ServerProc, free_port, start_server, wait_for

LINE = json.loads((ROOT / "examples" / "line_3m.json").read_text())["waypoints"]
#: Latency allowance on a loaded 2-core machine: message to server, server to loop, one tick.
MARGIN_S = 0.1
#: After a flood, also the backlog the server has not yet read from its socket when the client
#: goes quiet (the stamp is taken when a message is read): 130 ms measured at load average 40.
FLOOD_MARGIN_S = 0.25
#: The e-stop's promise, measured in the server (the handler's ``answered_ms``) ...
ESTOP_DEADLINE_S = 0.1
#: ... and the round trip seen by the test's client, with margin for scheduling on a 2-core
#: machine shared with other test runs (main took 10 s and answered 500).
ESTOP_CLIENT_DEADLINE_S = 0.5
#: Start-up of the real server on a machine shared with other test runs.
START_S = 120.0


@pytest.fixture(scope="module")
def shared(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    """One console for the tests that need no fresh one (a server start costs seconds of CPU on
    a 2-core machine): each leaves it idle and not e-stopped. The tests that break its
    bookkeeping or its control process start their own."""
    srv = start_server(tmp_path_factory.mktemp("stop-paths"), timeout_s=START_S)
    yield srv
    assert srv.stop() == 0, srv.output()


def _lease(c: httpx.Client) -> str | None:
    """Take control (over from an earlier test's client on a shared console); the
    server-issued lease secret where the console issues one."""
    r = c.post("/api/control", json={"takeover": True})
    assert r.status_code == 200, r.text
    lease = r.json().get("lease")
    return str(lease) if lease else None


def _headers(lease: str | None) -> dict[str, str]:
    return {"X-Control-Lease": lease} if lease else {}


def _jog_url(srv: ServerProc, lease: str | None) -> str:
    return f"ws://127.0.0.1:{srv.http_port}/api/jog" + (f"?lease={lease}" if lease else "")


def _samples(c: httpx.Client, run_id: int) -> dict[str, list[float | None]]:
    data: dict[str, list[float | None]] = c.get(f"/api/runs/{run_id}/samples").json()["data"]
    return data


def _drain(ws: Connection) -> threading.Thread:
    def run() -> None:
        try:
            while True:
                ws.recv()
        except ConnectionClosed:
            pass

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def _start_run(c: httpx.Client, lease: str | None) -> int:
    r = c.post("/api/runs", json={"waypoints": LINE}, headers=_headers(lease))
    assert r.status_code in (200, 201), r.text
    run_id = int(r.json()["id"])
    assert wait_for(lambda: any(abs(d) > 0.05 for d in c.get("/api/status").json()["duty"]), 5.0)
    return run_id


def _run_status(c: httpx.Client, run_id: int) -> str:
    return str(c.get(f"/api/runs/{run_id}").json()["status"])


# -- jog dead-man ---------------------------------------------------------------------------


def _jog_and_go_quiet(srv: ServerProc, flood: bool) -> tuple[float, float, int]:
    """Prime a jog at 2 % (opens the run and arms), then at T_a switch to full speed: 20 Hz for
    1.5 s, or 5000 messages in 2 s; go quiet at T_last. Returns (T_a, T_last, run id)."""
    with srv.client() as c:
        lease = _lease(c)
        with connect(_jog_url(srv, lease)) as ws:
            _drain(ws)
            slow = json.dumps({"vx": 0.02, "vy": 0.0, "wz": 0.0})
            for _ in range(10):
                ws.send(slow)
                time.sleep(0.05)
            fast = json.dumps({"vx": 1.0, "vy": 0.0, "wz": 0.0})
            t_a = time.monotonic()
            t_last = t_a
            if flood:
                for burst in range(200):  # 25 messages every 10 ms
                    for _ in range(25):
                        t_last = time.monotonic()
                        ws.send(fast)
                    time.sleep(max(0.0, t_a + 0.01 * (burst + 1) - time.monotonic()))
            else:
                while time.monotonic() - t_a < 1.5:
                    t_last = time.monotonic()
                    ws.send(fast)
                    time.sleep(0.05)
            time.sleep(1.2)  # quiet with the socket open: only the dead-man stops the robot
        runs = c.get("/api/runs", params={"kind": "jog"}).json()
        assert wait_for(lambda: _run_status(c, runs[0]["id"]) != "running", 8.0)
        time.sleep(1.0)  # the sample writer commits at least every 0.5 s
        return t_a, t_last, int(runs[0]["id"])


@pytest.mark.parametrize("flood", [False, True], ids=["20Hz", "flood-5000-in-2s"])
def test_jog_deadman_counts_from_the_last_message_received_and_stops_at_once(
    shared: ServerProc, flood: bool
) -> None:
    srv = shared
    t_a, t_last, run_id = _jog_and_go_quiet(srv, flood)
    with srv.client() as c:
        s = _samples(c, run_id)
    t = [float(v or 0.0) for v in s["t_s"]]
    vx = [float(v or 0.0) for v in s["cmd_vx_m_s"]]
    # The switch to full speed: the first tick whose command exceeds the 2 % prime (0.01 m/s).
    i_a = next(i for i, v in enumerate(vx) if v > 0.015)
    # The final stop: the tick from which the command stays zero, and the start of the
    # decrease that led there (the same tick when the command steps to zero).
    i_zero = next((i for i in range(len(vx)) if all(v == 0.0 for v in vx[i:])), len(vx))
    assert 0 < i_zero < len(vx), "the stored command never came back to zero"
    i_down = i_zero
    while i_down > 0 and vx[i_down - 1] > vx[i_down]:
        i_down -= 1
    i_peak = max(range(len(vx)), key=lambda i: vx[i])
    stalls = sum(1 for i in range(i_a, i_zero) if vx[i] == 0.0 and vx[i - 1] > 0.0)
    quiet = t_last - t_a  # the same interval on the loop's clock, up to the message latencies
    ramp_start = t[i_down] - t[i_a] - quiet
    at_zero = t[i_zero] - t[i_a] - quiet
    print(
        f"flood={flood}: after the last message the ramp starts at {ramp_start * 1e3:.0f} ms, "
        f"zero at {at_zero * 1e3:.0f} ms ({stalls} stops while input flowed)"
    )
    assert vx[i_peak] > 0.3  # it did drive at the jog speed
    # (It may stop earlier: on a host so loaded that input reaches the loop more than 250 ms
    # after it was received, that input is stale and the dead-man holds the robot.)
    margin = FLOOD_MARGIN_S if flood else MARGIN_S
    assert ramp_start <= JOG_DEADMAN_S + margin, ramp_start
    # Stopped as an e-stop stops: the command is zero on the tick the dead-man fires.
    assert at_zero <= JOG_DEADMAN_S + margin, at_zero
    assert t[i_zero] - t[i_down] < 0.015


def test_binary_frame_on_the_jog_socket_closes_it_with_1003(shared: ServerProc) -> None:
    srv = shared
    with srv.client() as c:
        lease = _lease(c)
    with connect(_jog_url(srv, lease)) as ws:
        ws.send(b"\x00\x01binary")
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=5)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1003, info.value


# -- one console per database -----------------------------------------------------------------


def _keep_jogging(ws: Connection, stop: threading.Event) -> None:
    turn = json.dumps({"vx": 0.0, "vy": 0.0, "wz": 0.2})  # turning on the spot, 12 °/s
    while not stop.wait(0.1):
        ws.send(turn)


def test_a_second_console_on_the_same_database_is_refused_and_touches_nothing(shared: ServerProc) -> None:
    srv = shared
    stop = threading.Event()
    # The earlier tests' records on this console: the refused one must not touch them either.
    with srv.client() as c:
        earlier = {int(r["id"]): r["status"] for r in c.get("/api/runs", params={"limit": 1000}).json()}
    assert "running" not in earlier.values(), earlier
    try:
        with srv.client() as c, connect(_jog_url(srv, _lease(c))) as ws:
            # A live run for as long as the second console takes to start: a jog session.
            _drain(ws)
            jogger = threading.Thread(target=_keep_jogging, args=(ws, stop), daemon=True)
            jogger.start()
            assert wait_for(lambda: c.get("/api/status").json()["mode"] == "jog", 10.0)
            run_id = int(c.get("/api/runs", params={"kind": "jog"}).json()[0]["id"])
            args = [sys.executable, "-m", "omniball.server.cli", "serve", "--db", str(srv.db), "--no-viser"]
            args += ["--http-port", str(free_port()), "--viser-port", str(free_port())]
            pipe = subprocess.PIPE
            second = subprocess.Popen(args, cwd=ROOT, stdout=pipe, stderr=pipe, text=True)
            try:
                out, err = second.communicate(timeout=START_S)
            except subprocess.TimeoutExpired:
                second.kill()
                out, err = second.communicate()
                pytest.fail(f"the second console did not refuse: {out} {err}")
            assert second.returncode == 2, (out, err)
            lines = [ln for ln in (out + err).splitlines() if ln.strip()]
            assert len(lines) == 1 and "in use" in lines[0], lines

            # The first console's jog goes on (a session that idles 2 s, when input reaches the
            # loop stale on a loaded host, ends and the next input opens another), ends
            # normally, and no record was touched: none is `interrupted`.
            def statuses() -> list[str]:
                runs = c.get("/api/runs", params={"kind": "jog"}).json()
                return [r["status"] for r in runs if int(r["id"]) not in earlier]

            assert wait_for(lambda: "running" in statuses(), 3.0), statuses()
            stop.set()
            jogger.join()
            assert wait_for(lambda: "running" not in statuses(), 10.0), statuses()
            assert set(statuses()) == {"completed"}, statuses()
            assert c.get(f"/api/runs/{run_id}/samples").json()["count"] > 100
            assert c.get("/api/status").json()["mode"] == "idle"
            now = {int(r["id"]): r["status"] for r in c.get("/api/runs", params={"limit": 1000}).json()}
            assert {k: now.get(k) for k in earlier} == earlier, now
    finally:
        stop.set()


# -- e-stop whatever else has failed -----------------------------------------------------------


def _estop_in_time(c: httpx.Client) -> None:
    """POST /api/estop: 200, answered in the server within 100 ms and seen by the client soon."""
    t0 = time.monotonic()
    r = c.post("/api/estop", json={})
    took = time.monotonic() - t0
    assert r.status_code == 200, (r.status_code, took, r.text)
    answered_ms = float(r.json()["answered_ms"])
    print(f"e-stop: answered in {took * 1e3:.1f} ms, {answered_ms:.1f} ms of it in the server")
    assert answered_ms < ESTOP_DEADLINE_S * 1e3, answered_ms
    assert took < ESTOP_CLIENT_DEADLINE_S, took


def _applied_zero(c: httpx.Client) -> bool:
    st = c.get("/api/status").json()
    applied = st["applied_duty"]
    return (
        bool(st["estopped"])
        and all(d == 0.0 for d in st["duty"])
        and (applied is None or all(d == 0.0 for d in applied))
    )


def test_estop_with_the_run_record_changed_under_the_console(tmp_path: Path) -> None:
    # What a second console did: the live run marked `interrupted`, so closing it is a Conflict.
    srv = start_server(tmp_path, timeout_s=START_S)
    try:
        with srv.client() as c:
            lease = _lease(c)
            run_id = _start_run(c, lease)
            with sqlite3.connect(srv.db) as other:
                other.execute("UPDATE runs SET status = 'interrupted' WHERE id = ?", (run_id,))
            _estop_in_time(c)
            assert wait_for(lambda: _applied_zero(c), 1.0)
            # The failed bookkeeping did not freeze the console: status moves on to idle, a
            # second e-stop is answered as fast, clearing and a new run work.
            assert wait_for(lambda: c.get("/api/status").json()["mode"] == "idle", 5.0)
            _estop_in_time(c)
            assert c.post("/api/estop/clear", json={}, headers=_headers(lease)).status_code == 200
            second = _start_run(c, lease)
            assert c.post("/api/estop", json={}).status_code == 200
            assert wait_for(lambda: _run_status(c, second) == "estopped", 5.0)
    finally:
        t0 = time.monotonic()
        assert srv.stop() == 0  # SIGINT still stops it
        assert time.monotonic() - t0 < 10.0


def test_estop_with_the_database_locked(tmp_path: Path) -> None:
    srv = start_server(tmp_path, timeout_s=START_S)
    other = sqlite3.connect(srv.db, timeout=0.1, isolation_level=None)
    try:
        with srv.client() as c:
            lease = _lease(c)
            _start_run(c, lease)
            c.get("/api/status")  # a warm connection: the timing is the server's
            other.execute("BEGIN EXCLUSIVE")  # every write of the console now waits, then fails
            _estop_in_time(c)
            assert wait_for(lambda: _applied_zero(c), 1.0)
            assert wait_for(lambda: c.get("/api/status").json()["mode"] == "idle", 5.0)
            _estop_in_time(c)
    finally:
        other.rollback() if other.in_transaction else None
        other.close()
        assert srv.stop() == 0


def _spawned_children(pid: int) -> list[int]:
    kids: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        kids += [int(k) for k in text]
    return [k for k in kids if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes()]


def _alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_estop_with_the_control_process_hung(tmp_path: Path) -> None:
    srv = start_server(tmp_path, timeout_s=START_S)
    stopped: list[int] = []
    try:
        with srv.client() as c:
            lease = _lease(c)
            _start_run(c, lease)
            c.get("/api/status")
            stopped = _spawned_children(srv.proc.pid)
            assert stopped
            for k in stopped:
                os.kill(k, signal.SIGSTOP)  # hung: it reads no command and sends no status
            _estop_in_time(c)
            # It could not confirm, so it is stopped, and status says so.
            assert wait_for(lambda: not any(_alive(k) for k in stopped), 5.0)
            st = c.get("/api/status").json()
            assert st["estopped"] and all(d == 0.0 for d in st["duty"]) and st["link"] == "disconnected", st
            _estop_in_time(c)
    finally:
        for k in stopped:
            with contextlib.suppress(ProcessLookupError):
                os.kill(k, signal.SIGCONT)
        assert srv.stop() == 0


# -- e-stop settle recorded ------------------------------------------------------------------


def test_an_estopped_run_records_the_settle_period_with_zero_duty(shared: ServerProc) -> None:
    srv = shared
    with srv.client() as c:
        lease = _lease(c)
        run_id = _start_run(c, lease)
        time.sleep(1.0)  # moving at speed
        assert c.post("/api/estop", json={}).status_code == 200
        try:
            assert wait_for(lambda: _run_status(c, run_id) == "estopped", 10.0)
            time.sleep(1.0)  # the sample writer commits at least every 0.5 s
            s = _samples(c, run_id)
            run = c.get(f"/api/runs/{run_id}").json()
        finally:  # the shared console is left as found: not e-stopped
            assert c.post("/api/estop/clear", json={}, headers=_headers(lease)).status_code == 200
    t = [float(v or 0.0) for v in s["t_s"]]
    duty_cols = [k for k in s if k.startswith("duty_")]
    zero = [all(s[k][i] == 0.0 for k in duty_cols) for i in range(len(t))]
    moving = max(i for i in range(len(t)) if not zero[i])
    i_stop = moving + 1  # the e-stop tick: the first with zero duty after the motion
    assert i_stop < len(t), "the record ends on the last tick with duty"
    print(f"recorded {t[-1] - t[i_stop]:.2f} s after the e-stop tick")
    assert all(zero[i_stop:])
    assert t[-1] - t[i_stop] >= SETTLE_S
    assert run["status"] == "estopped" and run["metrics"], run


# -- status from a cache; link events once ---------------------------------------------------


@pytest.fixture
def console(tmp_path: Path) -> Iterator[ConsoleService]:
    settings = Settings(db=str(tmp_path / "svc.db"), control="thread").validated()
    db = open_database(settings.db)
    svc = open_console(settings, db, api_base="http://127.0.0.1:1")
    assert isinstance(svc.host, ThreadHost)
    svc.start()
    try:
        yield svc
    finally:
        svc.close()
        db.close()


def _poll(svc: ConsoleService, stop: threading.Event, errors: list[Any]) -> None:
    while not stop.wait(0.05):  # 20 Hz
        try:
            svc.status()
        except Exception as exc:
            errors.append(exc)


def _link_events(svc: ConsoleService) -> list[str]:
    return [
        e.kind.value
        for kind in (EventKind.LINK_UP, EventKind.LINK_DOWN)
        for e in svc.db.list_events(limit=100, kind=kind)
    ]


def test_status_writes_nothing_and_a_link_loss_is_logged_once(console: ConsoleService) -> None:
    svc = console
    assert isinstance(svc.host, ThreadHost)
    firmware = svc.host.hardware.firmware
    assert firmware is not None
    stop, errors = threading.Event(), list[Any]()
    pollers = [threading.Thread(target=_poll, args=(svc, stop, errors)) for _ in range(4)]
    for p in pollers:
        p.start()
    try:
        time.sleep(2.0)
        assert _link_events(svc) == []
        firmware.unplug()
        assert wait_for(lambda: svc.status().link != "connected", 3.0)
        time.sleep(1.0)
        firmware.replug()
        assert wait_for(lambda: svc.status().link == "connected", 10.0)
        assert wait_for(lambda: len(_link_events(svc)) >= 2, 3.0), _link_events(svc)
        time.sleep(1.0)
    finally:
        stop.set()
        for p in pollers:
            p.join()
    assert not errors
    assert sorted(_link_events(svc)) == ["link_down", "link_up"], _link_events(svc)
    # And a read itself touches no storage: status() with the database closed still answers.
    svc.db.close()
    assert svc.status().link == "connected"
