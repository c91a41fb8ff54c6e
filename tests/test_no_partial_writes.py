"""A refused mutating request leaves the database as it was, and no read writes: the real
``omniball serve`` (uvicorn, the control process, the simulator on the pty, a real SQLite
file), the database compared row by row (``iterdump``) before and after each request."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.serverproc import ServerProc, start_server, wait_for

LINE = [{"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}, {"x_m": 1.0, "y_m": 0.0, "heading_deg": 0.0}]
#: Long enough to be in progress while the refusals below are sent (it is aborted after).
LONG = [{"x_m": x, "y_m": 0.0, "heading_deg": 0.0} for x in (0.0, 8.0, -8.0, 8.0, -8.0)]
FAR = [{"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}, {"x_m": 0.0, "y_m": 2.0, "heading_deg": 0.0}]


def dump(db: Path, *, samples: bool = True) -> list[str]:
    """Every schema statement and row of the file, as SQL (a read-only connection)."""
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        lines = list(conn.iterdump())
    finally:
        conn.close()
    return [x for x in lines if samples or not x.startswith('INSERT INTO "samples"')]


def counts(db: Path) -> dict[str, int]:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        names = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        return {n: int(conn.execute(f'SELECT COUNT(*) FROM "{n}"').fetchone()[0]) for n in names}
    finally:
        conn.close()


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    # No pose source: a closed-loop run is refused (422) after the request is parsed.
    proc = start_server(tmp_path_factory.mktemp("nopartial"), "--pose", "none", timeout_s=120.0)
    try:
        yield proc
    finally:
        proc.stop()


def _settled(db: Path) -> list[str]:
    """The dump once the file has stopped changing (a run's last samples commit after its end)."""
    last = dump(db)
    for _ in range(50):
        time.sleep(0.6)  # longer than the sample writer's commit interval
        now = dump(db)
        if now == last:
            return now
        last = now
    raise AssertionError("the database kept changing with the robot idle")


def _finish(c: httpx.Client, run_id: int) -> dict[str, Any]:
    assert wait_for(lambda: c.get(f"/api/runs/{run_id}").json()["status"] != "running", 30.0, 0.1)
    assert wait_for(lambda: c.get("/api/status").json()["mode"] == "idle", 10.0, 0.05)
    run: dict[str, Any] = c.get(f"/api/runs/{run_id}").json()
    return run


def _refusals_idle(c: httpx.Client, other: httpx.Client, deleted: int) -> list[tuple[str, str, Any, int]]:
    """(method, url, body, usual status) of requests refused while the robot is idle."""
    return [
        ("POST", "/api/runs", {"waypoints": FAR, "closed_loop": True}, 422),  # no pose
        ("POST", "/api/runs", {"waypoints": [*LINE, {"x_m": 50.0, "y_m": 0.0, "heading_deg": 0.0}]}, 422),
        ("POST", "/api/runs", {"path_id": 999}, 404),
        ("POST", "/api/runs", {"waypoints": FAR, "path_id": 1}, 422),
        ("POST", "/api/runs", {"waypoints": [], "mode": "stop"}, 422),
        ("POST", "/api/paths", {"name": "", "waypoints": LINE}, 422),
        ("PUT", f"/api/paths/{deleted}", {"name": "again", "waypoints": LINE}, 409),
        ("PUT", "/api/paths/999", {"name": "none", "waypoints": LINE}, 404),
        ("DELETE", f"/api/paths/{deleted}", None, 409),
        ("DELETE", "/api/paths/999", None, 404),
        ("POST", "/api/params", {"name": "bad", "params": {"linear": {"max_speed": -1}}}, 422),
        ("POST", "/api/params/999/activate", None, 404),
        ("POST", "/api/runs/1/abort", None, 409),  # not in progress
        ("POST", "/api/calibrations", {"executor": "sideways"}, 422),
        ("POST", "/api/calibrations", {"executor": "live"}, 409),  # no pose
    ]


def _send(c: httpx.Client, method: str, url: str, body: Any) -> httpx.Response:
    return c.request(method, url, json=body) if body is not None else c.request(method, url)


def test_refused_requests_leave_the_database_as_it_was(srv: ServerProc) -> None:
    with srv.client(lease=True, name="holder") as c, srv.client() as other:
        stored = c.post("/api/paths", json={"name": "kept", "waypoints": LINE}).json()["id"]
        gone = c.post("/api/paths", json={"name": "gone", "waypoints": LINE}).json()["id"]
        assert c.delete(f"/api/paths/{gone}").status_code == 204
        run = c.post("/api/runs", json={"path_id": stored})
        assert run.status_code == 201, run.text
        _finish(c, run.json()["id"])
        before, before_counts = _settled(srv.db), counts(srv.db)
        changed = []
        last = before  # each change is charged to the request that made it
        for method, url, body, status in _refusals_idle(c, other, gone):
            r = _send(c, method, url, body)
            # The exact code is the API contract's business (test_api); here: refused.
            assert 400 <= r.status_code < 500, (method, url, body, status, r.status_code, r.text)
            if (now := dump(srv.db)) != last:
                changed.append((method, url, body, sorted(set(now) ^ set(last))))
                last = now
        # Requests from a client without the control lease: refused before any write.
        for method, url, body in (
            ("POST", "/api/runs", {"waypoints": FAR}),
            ("POST", "/api/paths", {"name": "intruder", "waypoints": LINE}),
            ("PUT", f"/api/paths/{stored}", {"name": "intruder", "waypoints": LINE}),
            ("DELETE", f"/api/paths/{stored}", None),
            ("POST", "/api/params", {"name": "intruder", "params": c.get("/api/params").json()[0]["params"]}),
            ("POST", "/api/params/1/activate", None),
            ("POST", "/api/estop/clear", None),
            ("POST", "/api/control", {"name": "late"}),  # no takeover: 409, no ownership event
        ):
            r = _send(other, method, url, body)
            assert r.status_code in (403, 409), (method, url, r.status_code, r.text)
            if (now := dump(srv.db)) != last:
                changed.append((method, url, body, sorted(set(now) ^ set(last))))
                last = now
        time.sleep(0.5)  # events are written off the request's thread: give them time to land
        assert changed == []
        assert counts(srv.db) == before_counts
        assert dump(srv.db) == before


def test_refused_run_during_a_run_adds_no_path_or_run(srv: ServerProc) -> None:
    with srv.client(lease=True, name="holder") as c:
        stored = c.post("/api/paths", json={"name": "while busy", "waypoints": LINE}).json()["id"]
        r = c.post("/api/runs", json={"waypoints": LONG})
        assert r.status_code == 201, r.text
        rid = r.json()["id"]
        assert wait_for(lambda: c.get("/api/status").json()["active_run"] is not None, 5.0, 0.02)
        # Samples stream meanwhile; every other row must stay as it was.
        before = dump(srv.db, samples=False)
        # Waypoints no earlier request used: the old code stored them as a new ad-hoc path.
        fresh = [{**w, "y_m": w["y_m"] + 0.5} for w in FAR]
        refused = [
            ("POST", "/api/runs", {"waypoints": fresh}),
            ("POST", "/api/runs", {"path_id": stored}),
            ("POST", "/api/runs", {"waypoints": [*fresh, *LINE], "closed_loop": True}),
            ("POST", "/api/calibrations", {"executor": "virtual"}),
        ]
        changed = []
        last = before
        for method, url, body in refused:
            r = _send(c, method, url, body)
            assert r.status_code in (409, 422), (body, r.status_code, r.text)
            if (now := dump(srv.db, samples=False)) != last:
                changed.append((body, sorted(set(now) ^ set(last))))
                last = now
        assert c.get("/api/status").json()["active_run"]["id"] == rid, "the refusals ran out the run"
        assert changed == []
        assert c.post(f"/api/runs/{rid}/abort").status_code == 200
        assert _finish(c, rid)["status"] == "aborted"


def _openapi_gets(c: httpx.Client) -> list[str]:
    paths = c.get("/openapi.json").json()["paths"]
    return sorted(p for p, ops in paths.items() if "get" in ops)


def _concrete(template: str, ids: dict[str, int]) -> list[str]:
    """The template with each ``{name}`` as an existing id and as an id that does not exist."""
    out = []
    for value in ("known", 999):
        url = template
        for name, known in ids.items():
            url = url.replace("{" + name + "}", str(known if value == "known" else value))
        out.append(url)
    return out


def test_get_routes_never_write(srv: ServerProc) -> None:
    with srv.client(lease=True, name="reader setup") as c:
        path = c.post("/api/paths", json={"name": "read me", "waypoints": LINE}).json()["id"]
        run = c.post("/api/runs", json={"path_id": path})
        assert run.status_code == 201, run.text
        rid = run.json()["id"]
        _finish(c, rid)
        params = c.get("/api/params").json()[0]["id"]
        templates = _openapi_gets(c)
        _settled(srv.db)
    assert "/api/status" in templates and "/api/runs/{run_id}/samples" in templates
    ids = {"run_id": rid, "path_id": path, "param_set_id": params, "job_id": 1}
    urls = [u for t in templates for u in _concrete(t, ids)]
    urls += [f"/api/runs/{rid}/export?format=mcap", "/api/events?limit=5", "/api/runs?kind=jog"]
    before, before_counts = dump(srv.db), counts(srv.db)
    statuses: dict[str, int] = {}
    with srv.client() as reader:
        for _ in range(3):
            for url in urls:
                statuses[url] = reader.get(url).status_code
        # Polling as the page and the API clients do (issue 12: 10 link events a second).
        for _ in range(200):
            assert reader.get("/api/status").status_code == 200
    time.sleep(0.5)  # anything queued for the event thread has landed by now
    assert statuses["/api/status"] == 200 and statuses[f"/api/runs/{rid}/samples"] == 200
    assert counts(srv.db) == before_counts
    assert dump(srv.db) == before


def test_transaction_is_all_or_nothing(tmp_path: Path) -> None:
    """``Database.transaction()``: several repository calls commit together or not at all; a
    call that fails inside it is rolled back alone (a savepoint); reads on the same thread see
    the transaction's rows, other connections do not until it commits."""
    from omniball.server.storage import Conflict, open_database

    with open_database(tmp_path / "tx.db") as db:
        before = dump(db.path)
        with pytest.raises(RuntimeError), db.transaction():
            pv = db.create_path("first", LINE)
            assert db.get_path(pv.path_id).name == "first"  # this thread sees it
            assert counts(db.path)["paths"] == 0  # another connection does not
            db.start_run("plan", path_id=pv.path_id, sample_columns=["t_s"])
            raise RuntimeError("refused after two writes")
        assert dump(db.path) == before and db.running_run() is None
        with db.transaction():
            kept = db.create_path("kept", LINE)
            db.delete_path(kept.path_id)
            with pytest.raises(Conflict):
                db.delete_path(kept.path_id)  # already deleted: only this call rolls back
            db.update_path(db.create_path("other", LINE).path_id, "renamed", LINE)
        assert db.get_path(kept.path_id).deleted is True
        assert [(p.name, p.version) for p in db.list_paths()] == [("renamed", 2)]
