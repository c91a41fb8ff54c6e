"""The control lease is issued by the server (issue 11, §1): a secret per client session,
never a name the client chose. Through the real ``omniball serve`` on 127.0.0.1, the
simulated robot behind its pty, and (last test) two headless Chromium pages.

On the old code a copied owner name (``X-Client-Id: viser-0``) or ``?client=alice`` on the
jog socket was enough to move the robot; here each is refused."""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from omniball.server.console.ownership import NotOwnerError, Ownership, UnknownLeaseError
from omniball.web.service import ClientInfo, ClientKind
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from tests.serverproc import LEASE, ServerProc, start_server, tls, wait_for

ROOT = Path(__file__).resolve().parent.parent
LINE = json.loads((ROOT / "examples" / "line_3m.json").read_text())["waypoints"]
HMS = r"\d\d:\d\d:\d\d"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    srv = start_server(tmp_path_factory.mktemp("lease"), timeout_s=120.0)
    yield srv
    assert srv.stop() == 0, srv.output()


def _idle(c: httpx.Client) -> bool:
    st = c.get("/api/status").json()
    return bool(st["active_run"] is None and st["mode"] == "idle")


def _abort_any(c: httpx.Client) -> None:
    """Leave the robot idle for the next test (abort a run a test started by mistake)."""
    st = c.get("/api/status").json()
    if st["active_run"] is not None:
        c.post(f"/api/runs/{st['active_run']['id']}/abort")
    assert wait_for(lambda: _idle(c), 30.0, 0.1)


def test_copied_owner_name_gives_nothing(server: ServerProc) -> None:
    with server.client(lease=True, name="alice") as alice, server.client() as mallory:
        secret = alice.headers[LEASE]
        st = mallory.get("/api/status").json()
        # Status shows a readable owner and since when, never the secret.
        assert st["owner"] == "API client alice (127.0.0.1)", st
        assert isinstance(st["owner_since_s"], float) and abs(st["owner_since_s"] - time.time()) < 60
        assert secret not in mallory.get("/api/status").text
        assert secret not in mallory.get("/api/events?limit=1000").text
        # Copying what status shows, as the old X-Client-Id or as a lease, gives nothing.
        for headers in ({"X-Client-Id": st["owner"]}, {LEASE: st["owner"]}, {"X-Client-Id": "api"}, {}):
            r = mallory.post("/api/runs", json={"waypoints": LINE}, headers=headers)
            assert r.status_code == 403, (headers, r.status_code, r.text)
            assert "POST /api/control" in r.json()["detail"] and LEASE in r.json()["detail"]
            path = mallory.post("/api/paths", json={"name": "m", "waypoints": LINE}, headers=headers)
            assert path.status_code == 403
        assert _idle(mallory), mallory.get("/api/status").json()
        # The owner's own secret works.
        r = alice.post("/api/paths", json={"name": "alice's line", "waypoints": LINE})
        assert r.status_code == 201, r.text
        _abort_any(alice)


def test_jog_socket_refuses_a_chosen_or_made_up_identity(server: ServerProc) -> None:
    ws_base = f"ws://127.0.0.1:{server.http_port}/api/jog"
    with server.client(lease=True, name="jogger") as owner:
        for query in ("?client=alice", "?client=viser-0", "?lease=made-up", "?lease=", ""):
            with pytest.raises(InvalidStatus) as refused:
                with connect(ws_base + query, open_timeout=5):
                    pass
            assert refused.value.response.status_code == 403, query
        with pytest.raises(InvalidStatus):
            with connect(ws_base, additional_headers={LEASE: "made-up"}, open_timeout=5):
                pass
        assert _idle(owner)
        # The holder's own lease opens the socket and jogs (header or query).
        with connect(ws_base + "?lease=" + owner.headers[LEASE], open_timeout=5) as ws:
            ws.send(json.dumps({"vx": 0.2, "vy": 0.0, "wz": 0.0}))
            assert json.loads(ws.recv(timeout=5)) == {"ok": True}
            ws.send(json.dumps({"vx": 0.0, "vy": 0.0, "wz": 0.0}))
            ws.recv(timeout=5)
        assert wait_for(lambda: _idle(owner), 20.0, 0.1)


def test_second_client_without_takeover_gets_409_and_cannot_run(server: ServerProc) -> None:
    with server.client(lease=True, name="alice") as alice, server.client() as bob:
        r = bob.post("/api/control", json={"name": "bob"})
        assert r.status_code == 409, r.text
        detail = r.json()["detail"]
        assert re.search(rf"control is held by API client alice \(127\.0\.0\.1\) since {HMS}", detail), detail
        assert "takeover" in detail
        assert "lease" not in r.json()
        assert bob.post("/api/runs", json={"waypoints": LINE}).status_code == 403
        assert _idle(bob)
        assert bob.get("/api/status").json()["owner"] == "API client alice (127.0.0.1)"
        # E-stop needs no lease, and the log names who pressed it (never a secret).
        assert bob.post("/api/estop", json={}).status_code == 200
        estops = [e for e in bob.get("/api/events").json() if e["kind"] == "estop"]
        assert estops and estops[-1]["detail"]["client"].startswith("API client python-httpx/")
        assert bob.post("/api/estop/clear", json={}).status_code == 403
        assert alice.post("/api/estop/clear", json={}).status_code == 200


def test_takeover_moves_control_and_the_old_lease_gets_409(server: ServerProc) -> None:
    with server.client(lease=True, name="alice") as alice, server.client() as bob:
        r = bob.post("/api/control", json={"name": "bob", "takeover": True})
        assert r.status_code == 200, r.text
        bob.headers[LEASE] = r.json()["lease"]
        assert r.json()["owner"]["label"] == "API client bob (127.0.0.1)"
        assert r.json()["owner"]["kind"] == "api"
        assert bob.get("/api/status").json()["owner"] == "API client bob (127.0.0.1)"
        # The old lease is still a session, but control was taken from it.
        for call in (
            lambda: alice.post("/api/runs", json={"waypoints": LINE}),
            lambda: alice.post("/api/paths", json={"name": "a", "waypoints": LINE}),
            lambda: alice.post("/api/calibrations", json={}),
        ):
            r = call()
            assert r.status_code == 409, r.text
            taken = rf"control was taken by API client bob \(127\.0\.0\.1\) at {HMS}"
            assert re.fullmatch(taken, r.json()["detail"]), r.text
        assert _idle(alice)
        owner_events = [e for e in alice.get("/api/events").json() if e["kind"] == "ownership"]
        assert owner_events[-1]["detail"] == {
            "from": "API client alice (127.0.0.1)",
            "to": "API client bob (127.0.0.1)",
            "why": "takeover",
        }
        # Re-posting with its own header reuses alice's session: still 409 without takeover.
        again = alice.post("/api/control", json={})
        assert again.status_code == 409 and "bob" in again.json()["detail"]
        assert alice.headers[LEASE] not in alice.get("/api/events?limit=1000").text


def test_delete_releases_and_the_secret_is_dead(server: ServerProc) -> None:
    with server.client(lease=True, name="alice") as alice, server.client(lease=True, name="bob") as bob:
        old = bob.headers[LEASE]
        assert bob.delete("/api/control").status_code == 204
        assert bob.get("/api/status").json()["owner"] is None
        events = [e for e in bob.get("/api/events").json() if e["kind"] == "ownership"]
        assert events[-1]["detail"] == {"from": "API client bob (127.0.0.1)", "to": None, "why": "released"}
        assert bob.post("/api/runs", json={"waypoints": LINE}).status_code == 403
        assert bob.delete("/api/control").status_code == 403
        assert bob.post("/api/control", json={}).status_code == 403  # a dead secret is not revived
        # alice, whose control bob had taken, gets it back with her own session.
        r = alice.post("/api/control", json={})
        assert r.status_code == 200 and r.json()["lease"] == alice.headers[LEASE] != old
        assert alice.get("/api/status").json()["owner"] == "API client alice (127.0.0.1)"


def test_lease_statuses_are_documented(server: ServerProc) -> None:
    with server.client() as c:
        paths = c.get("/openapi.json").json()["paths"]
    for path, method in (
        ("/api/runs", "post"),
        ("/api/paths", "post"),
        ("/api/params/{param_set_id}/activate", "post"),
        ("/api/estop/clear", "post"),
        ("/api/calibrations", "post"),
        ("/api/control", "post"),
    ):
        assert {"403", "409"} <= set(paths[path][method]["responses"]), (path, method)
    assert "403" in paths["/api/control"]["delete"]["responses"]


# -- the lease itself, on fake clocks -------------------------------------------------------------


def test_ownership_keys_on_secrets_and_lapses_after_30_s() -> None:
    now, wall = [0.0], [1_000_000.0]
    events: list[tuple[str | None, str | None, str]] = []
    lease = Ownership(
        lambda a, b, why: events.append((a.label if a else None, b.label if b else None, why)),
        clock=lambda: now[0],
        wall=lambda: wall[0],
    )
    a = lease.open(ClientInfo("browser 1", ClientKind.PAGE, "127.0.0.1"))
    b = lease.open(ClientInfo("bob", ClientKind.API, "10.0.0.2"))
    assert a != b and len(a) >= 40 and "browser" not in a
    with pytest.raises(UnknownLeaseError):
        lease.require("browser 1 (127.0.0.1)")
    with pytest.raises(UnknownLeaseError):
        lease.take("browser 1")
    lease.require(a)
    owner = lease.owner()
    assert owner is not None and owner.client.label == "browser 1 (127.0.0.1)" and owner.since_s == wall[0]
    with pytest.raises(NotOwnerError, match=r"held by browser 1 \(127\.0\.0\.1\) since"):
        lease.require(b)
    now[0] += 29.0
    with pytest.raises(NotOwnerError):
        lease.require(b)
    now[0] += 31.0  # a's lease lapsed after 30 s of silence: the next command takes it
    lease.require(b)
    assert lease.is_owner(b) and not lease.is_owner(a)
    wall[0] += 5
    lease.take(a)
    taken = lease.taken_from(b)
    assert taken is not None and taken.by.label == "browser 1 (127.0.0.1)" and taken.at_s == wall[0]
    with pytest.raises(NotOwnerError, match=r"taken by browser 1 \(127\.0\.0\.1\) at"):
        lease.require(b)
    lease.close(a)  # closing releases
    assert lease.owner() is None and lease.taken_from(b) is None
    with pytest.raises(UnknownLeaseError):
        lease.require(a)
    assert events == [
        (None, "browser 1 (127.0.0.1)", "acquired"),
        ("browser 1 (127.0.0.1)", "API client bob (10.0.0.2)", "acquired"),
        ("API client bob (10.0.0.2)", "browser 1 (127.0.0.1)", "takeover"),
        ("browser 1 (127.0.0.1)", None, "released"),
    ]


# -- the page: takeover asks first, and the previous owner is told ------------------------------


@pytest.mark.browser
def test_page_takeover_asks_and_tells_the_previous_owner(tmp_path: Path) -> None:
    from tests.test_browser import CHROMIUM, Browser, playwright_sync

    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (run .ci/ensure-chromium)")
    srv = start_server(tmp_path, "--robot", "sim", viser=True, timeout_s=180.0)
    try:
        with playwright_sync.sync_playwright() as pw:
            # Two browsers, as two operators have (a background tab would not render).
            a, b = Browser(pw), Browser(pw)
            try:
                # Generous waits: on a loaded 2-core machine software WebGL is slow to start.
                first, second = a.open_console(srv, 300_000), b.open_console(srv, 300_000)
                _takeover_between_two_pages(srv, first, second, tmp_path)
            finally:
                a.close()
                b.close()
    finally:
        assert srv.stop() == 0, srv.output()


def _owner(srv: ServerProc) -> str | None:
    owner: str | None = httpx.get(srv.base + "/api/status", timeout=5.0, verify=tls()).json()["owner"]
    return owner


def _takeover_between_two_pages(srv: ServerProc, first: Any, second: Any, shots: Path) -> None:
    first.get_by_role("button", name="Take control").click()
    first.get_by_role("button", name="Release control").wait_for()
    assert wait_for(lambda: _owner(srv) is not None, 10.0)
    holder = _owner(srv)
    assert holder is not None and re.fullmatch(r"browser \d+ \(127\.0\.0\.1\)", holder), holder

    take = second.get_by_role("button", name="Take control")
    # Cancel leaves control where it is.
    take.click()
    dialog = second.get_by_role("dialog")
    dialog.get_by_text(re.compile(rf"{re.escape(holder)} holds control since {HMS}\. Take over\?")).wait_for()
    second.screenshot(path=str(shots / "takeover-modal.png"))
    dialog.get_by_role("button", name="Cancel").click()
    dialog.wait_for(state="hidden")
    time.sleep(1.0)
    assert _owner(srv) == holder
    assert first.get_by_role("button", name="Release control").is_visible()
    # Take over moves it, and the first page is told who took it and when.
    take.click()
    second.get_by_role("dialog").get_by_role("button", name="Take over").click()
    second.get_by_role("button", name="Release control").wait_for()
    assert wait_for(lambda: _owner(srv) not in (None, holder), 10.0)
    taker = _owner(srv)
    assert taker is not None and re.fullmatch(r"browser \d+ \(127\.0\.0\.1\)", taker) and taker != holder
    notice = first.locator(".mantine-Notification-root").filter(has_text="Control taken")
    notice.get_by_text(re.compile(rf"Control taken by {re.escape(taker)} at {HMS}")).wait_for()
    first.get_by_text(re.compile(rf"Control taken by {re.escape(taker)} at {HMS}")).last.wait_for()
    first.get_by_role("button", name="Take control").wait_for()
    first.screenshot(path=str(shots / "takeover-notice.png"))
    events = httpx.get(srv.base + "/api/events", timeout=5.0, verify=tls()).json()
    moves = [e["detail"] for e in events if e["kind"] == "ownership" and e["detail"]["why"] == "takeover"]
    assert moves == [{"from": holder, "to": taker, "why": "takeover"}], moves
