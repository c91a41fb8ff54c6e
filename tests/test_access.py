"""Access control through the real ``omniball serve``: the API port and the 3D page's (viser)
port answer only through one policy (``server/http/access_policy.py``). Each test replays an attack
that worked on a287ffb: cross-site websocket hijacking of the viser port, cross-site
``text/plain`` POSTs, a forged ``Host`` (DNS rebinding), and, off loopback, unauthenticated
reads and page loads."""

from __future__ import annotations

import json
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from omniball.planner.params import ATOM_GEN2
from omniball.server.http.access_policy import AccessConfig, Allow, Decision, Incoming, Reply, decide
from omniball.server.http.viser_guard import ViserGuardError, guarded_start
from omniball.server.storage import Provenance, open_database
from websockets.sync.client import connect

from tests.serverproc import ServerProc, start_server, tls

VISER_PROTOCOL = "viser-v1.1.1"
EVIL = "http://evil.example"
RUN_BODY = {"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}, {"x_m": 0.5, "y_m": 0, "heading_deg": 0}]}


def raw_handshake(port: int, path: str, headers: dict[str, str], host: str = "127.0.0.1") -> tuple[int, str]:
    """Send a websocket upgrade with exactly these headers (``Host`` included); return the
    status code and the reply head. 101 means the socket was accepted."""
    lines = [
        f"GET {path} HTTP/1.1",
        "Upgrade: websocket",
        "Connection: Upgrade",
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version: 13",
        f"Sec-WebSocket-Protocol: {VISER_PROTOCOL}",
        *(f"{k}: {v}" for k, v in headers.items()),
    ]
    with socket.create_connection((host, port), timeout=10.0) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = sock.recv(4096)
            if not chunk:
                break
            head += chunk
    text = head.decode("latin-1")
    return int(text.split(" ", 2)[1]), text


def lan_ip() -> str | None:
    """This machine's non-loopback address (no packet is sent), or None."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))
            ip = str(s.getsockname()[0])
    except OSError:
        return None
    return None if ip.startswith("127.") else ip


def seed_two_param_sets(db: Path) -> None:
    """Param set 1 active, 2 inactive: an attacker's ``activate`` of 2 would show."""
    store = open_database(db)
    try:
        store.create_param_set("factory", ATOM_GEN2.to_json(), Provenance.FACTORY, activate=True)
        store.create_param_set("other", ATOM_GEN2.to_json(), Provenance.MANUAL)
    finally:
        store.close()


@pytest.fixture(scope="module")
def lo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    """The console on loopback with the page, answering also to ``console.example``."""
    tmp = tmp_path_factory.mktemp("access-lo")
    seed_two_param_sets(tmp / "lo.db")
    srv = start_server(tmp, "--allow-host", "console.example", db=tmp / "lo.db", viser=True, timeout_s=180.0)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def wide(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    """The console bound to 0.0.0.0 with the page: the token is needed everywhere."""
    tmp = tmp_path_factory.mktemp("access-wide")
    srv = start_server(tmp, db=tmp / "wide.db", host="0.0.0.0", viser=True, timeout_s=180.0)
    yield srv
    srv.stop()


# ----- cross-site websocket hijacking of the page's port


def test_viser_websocket_refuses_a_foreign_origin_on_loopback(lo: ServerProc) -> None:
    status, head = raw_handshake(lo.viser_port, "/", {"Host": f"127.0.0.1:{lo.viser_port}", "Origin": EVIL})
    assert status == 403, head
    for origin in (
        "null",
        f"http://127.0.0.1.evil.example:{lo.viser_port}",
        f"http://127.0.0.1:{lo.viser_port + 1}",
    ):
        status, head = raw_handshake(
            lo.viser_port, "/", {"Host": f"127.0.0.1:{lo.viser_port}", "Origin": origin}
        )
        assert status == 403, (origin, head)
    # The page's own origin still connects and gets viser's messages.
    with connect(
        f"ws://127.0.0.1:{lo.viser_port}/",
        origin=f"http://127.0.0.1:{lo.viser_port}",  # type: ignore[arg-type]
        subprotocols=[VISER_PROTOCOL],  # type: ignore[list-item]
    ) as ws:
        assert ws.recv(timeout=10.0)


def test_viser_websocket_refuses_a_foreign_origin_off_loopback(wide: ServerProc) -> None:
    token = wide.token
    assert token
    for addr in ("127.0.0.1", *([ip] if (ip := lan_ip()) else [])):
        host = f"{addr}:{wide.viser_port}"
        # Even with the token (a cookie the browser would attach), a foreign page is refused.
        hdrs = {"Host": host, "Origin": EVIL, "Cookie": f"omniball_token={token}"}
        status, head = raw_handshake(wide.viser_port, "/", hdrs, host=addr)
        assert status == 403, head
        hdrs = {"Host": host, "Origin": f"http://{host}", "Cookie": f"omniball_token={token}"}
        status, head = raw_handshake(wide.viser_port, "/", hdrs, host=addr)
        assert status == 101, head


# ----- cross-site form POSTs (text/plain, no preflight)


def test_cross_site_text_plain_posts_are_refused_and_change_nothing(lo: ServerProc) -> None:
    with lo.client() as c:
        assert c.post("/api/estop").status_code == 200  # bodyless POST, no Content-Type: allowed
        assert c.get("/api/status").json()["estopped"] is True
        for path in (
            "/api/estop/clear",
            "/api/params/1/activate",
            "/api/params/2/activate",
            "/api/calibrations",
        ):
            hdrs = {"Content-Type": "text/plain", "Origin": EVIL}
            r = c.post(path, content='{"executor": "virtual"}', headers=hdrs)
            assert r.status_code == 403 and "Origin" in r.json()["detail"], (path, r.text)
            # The same body without an Origin (a careless client): JSON only.
            r = c.post(path, content='{"executor": "virtual"}', headers={"Content-Type": "text/plain"})
            assert r.status_code == 415 and "application/json" in r.json()["detail"], (path, r.text)
            r = c.post(path, content=b'{"executor": "virtual"}')  # a body with no Content-Type
            assert r.status_code == 415, (path, r.text)
        assert c.get("/api/status").json()["estopped"] is True
        active = [p["id"] for p in c.get("/api/params").json() if p["active"]]
        assert active == [1]
        assert c.get("/api/calibrations/1").status_code == 404


def test_json_with_charset_passes_the_policy(lo: ServerProc) -> None:
    with lo.client() as c:
        r = c.post(
            "/api/plan",
            content=json.dumps(
                {
                    "waypoints": [
                        {"x_m": 0, "y_m": 0, "heading_deg": 0},
                        {"x_m": 1, "y_m": 0, "heading_deg": 0},
                    ]
                }
            ),
            headers={"Content-Type": "application/json; charset=utf-8"},
        )
        assert r.status_code == 200, r.text


# ----- DNS rebinding: a forged Host


def test_forged_host_is_refused_on_http_api_ws_and_viser(lo: ServerProc) -> None:
    with lo.client() as c:
        runs_before = c.get("/api/runs").json()
        for method, path in (("GET", "/api/status"), ("GET", "/docs"), ("POST", "/api/runs")):
            r = c.request(
                method,
                path,
                headers={"Host": "evil.example"},
                json=RUN_BODY if method == "POST" else None,
            )
            assert r.status_code == 421 and "evil.example" in r.json()["detail"], (path, r.text)
        assert c.get("/api/runs").json() == runs_before
        evil = {"Host": f"evil.example:{lo.viser_port}"}
        r = httpx.get(f"http://127.0.0.1:{lo.viser_port}/", headers=evil, verify=tls())
        assert r.status_code == 421
    for port, path in ((lo.http_port, "/api/telemetry"), (lo.http_port, "/api/jog"), (lo.viser_port, "/")):
        status, head = raw_handshake(port, path, {"Host": f"evil.example:{port}"})
        assert status == 421, (path, head)
        status, head = raw_handshake(port, path, {})  # no Host at all (uvicorn itself says 400)
        assert status in (400, 421), (path, head)
    # A name given with --allow-host is served, on both ports.
    with httpx.Client(
        base_url=lo.base, headers={"Host": f"console.example:{lo.http_port}"}, verify=tls()
    ) as c:
        assert c.get("/api/status").status_code == 200
        origin = f"http://console.example:{lo.viser_port}"
        assert c.post("/api/estop", headers={"Origin": origin}).status_code == 200
    status, head = raw_handshake(
        lo.viser_port,
        "/",
        {"Host": f"console.example:{lo.viser_port}", "Origin": f"http://console.example:{lo.viser_port}"},
    )
    assert status == 101, head


# ----- CORS: the page's own origin only (the pinned E-STOP overlay posts cross-port)


def test_cors_allows_exactly_the_page_origin_with_credentials(lo: ServerProc) -> None:
    page = f"http://127.0.0.1:{lo.viser_port}"
    pre = {"Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "content-type"}
    with lo.client() as c:
        r = c.options("/api/estop", headers={"Origin": page, **pre})
        assert r.status_code == 204
        assert r.headers["access-control-allow-origin"] == page
        assert r.headers["access-control-allow-credentials"] == "true"
        assert "content-type" in r.headers["access-control-allow-headers"].lower()
        r = c.post("/api/estop", headers={"Origin": page, "Content-Type": "application/json"}, content="{}")
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == page
        for other in (EVIL, f"http://127.0.0.1:{lo.http_port}", "null"):
            r = c.options("/api/estop", headers={"Origin": other, **pre})
            assert "access-control-allow-origin" not in r.headers, other
            r = c.get("/api/status", headers={"Origin": other})
            assert "access-control-allow-origin" not in r.headers, other
        assert "access-control-allow-origin" not in c.get("/api/status").headers


# ----- off loopback: the token on every door, kept in a cookie


def test_off_loopback_everything_needs_the_token(wide: ServerProc) -> None:
    token = wide.token
    assert token
    v = f"http://127.0.0.1:{wide.viser_port}"
    for url in (
        wide.base + "/api/status",
        wide.base + "/docs",
        wide.base + "/openapi.json",
        wide.base + "/api/runs",
        v + "/",
        v + "/index.html",
    ):
        r = httpx.get(url, verify=tls())
        assert r.status_code == 401, url
        wrong = {"Cookie": "omniball_token=wrong"}
        assert httpx.get(url, headers=wrong, verify=tls()).status_code == 401, url
        bearer = {"Authorization": f"Bearer {token}"}
        assert httpx.get(url, headers=bearer, verify=tls()).status_code == 200, url
    assert httpx.post(wide.base + "/api/estop", verify=tls()).status_code == 401
    for port, path in ((wide.http_port, "/api/telemetry"), (wide.viser_port, "/")):
        status, head = raw_handshake(port, path, {"Host": f"127.0.0.1:{port}"})
        assert status == 401, (path, head)
        status, head = raw_handshake(port, f"{path}?token={token}", {"Host": f"127.0.0.1:{port}"})
        assert status == 101, (path, head)


def test_off_loopback_browser_gets_a_login_page(wide: ServerProc) -> None:
    r = httpx.get(f"http://127.0.0.1:{wide.viser_port}/", headers={"Accept": "text/html,*/*"}, verify=tls())
    assert r.status_code == 401
    assert r.headers["content-type"].startswith("text/html")
    assert "<form method='get'" in r.text and "name='token'" in r.text


def test_token_link_sets_a_strict_cookie_that_opens_both_ports(wide: ServerProc) -> None:
    token = wide.token
    assert token
    assert f"?token={token}" in wide.output()  # the link is printed at start
    addrs = ["127.0.0.1", *([ip] if (ip := lan_ip()) else [])]
    for addr in addrs:
        page = f"http://{addr}:{wide.viser_port}"
        r = httpx.get(f"{page}/?token={token}&x=1", headers={"Accept": "text/html"}, verify=tls())
        assert r.status_code == 303, r.text
        assert r.headers["location"] == "/?x=1"
        cookie = r.headers["set-cookie"]
        assert cookie.startswith(f"omniball_token={token};")
        assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and "Path=/" in cookie
        jar = {"Cookie": f"omniball_token={token}"}
        index = httpx.get(page + "/", headers=jar, verify=tls())
        assert index.status_code == 200 and "<html" in index.text.lower()
        # The page's websocket connects with the cookie alone, and so does the API's.
        with connect(
            f"ws://{addr}:{wide.viser_port}/",
            origin=page,  # type: ignore[arg-type]
            subprotocols=[VISER_PROTOCOL],  # type: ignore[list-item]
            additional_headers=jar,
        ) as ws:
            assert ws.recv(timeout=10.0)
        with connect(
            f"ws://{addr}:{wide.http_port}/api/telemetry",
            origin=page,  # type: ignore[arg-type]
            additional_headers=jar,
        ) as ws:
            assert "link" in json.loads(ws.recv(timeout=10.0))
        # The same cookie opens the API port (cookies are per host, not per port).
        api = f"http://{addr}:{wide.http_port}/api/status"
        assert httpx.get(api, headers=jar, verify=tls()).status_code == 200


def test_token_link_is_printed_at_every_start(tmp_path: Path) -> None:
    first = start_server(tmp_path, host="0.0.0.0", timeout_s=180.0)
    try:
        token = first.token
        assert token and f"?token={token}" in first.output()
    finally:
        first.stop()
    second = start_server(tmp_path, db=first.db, host="0.0.0.0", timeout_s=180.0)
    try:
        assert second.token == token
        assert f"?token={token}" in second.output()
    finally:
        second.stop()


def test_openapi_documents_the_access_refusals(lo: ServerProc) -> None:
    spec = httpx.get(lo.base + "/openapi.json", verify=tls()).json()
    post = spec["paths"]["/api/estop/clear"]["post"]["responses"]
    assert {"401", "403", "415"} <= set(post)


# ----- the viser adapter is pinned: it must fail loudly when viser changes


def test_guard_puts_the_policy_in_front_of_a_real_viser_server() -> None:
    import viser

    servers: list[viser.ViserServer] = []

    def refuse_all(req: Incoming) -> Decision:
        seen.append(req)
        return Reply(403, "refused by test")

    seen: list[Incoming] = []
    guarded_start(
        lambda: servers.append(viser.ViserServer(host="127.0.0.1", port=0, verbose=False)), refuse_all
    )
    try:
        port = servers[0].get_port()
        r = httpx.get(f"http://127.0.0.1:{port}/", verify=tls())
        assert r.status_code == 403 and r.json()["detail"] == "refused by test"
        status, _ = raw_handshake(port, "/", {"Host": f"127.0.0.1:{port}"})
        assert status == 403
        assert [s.websocket for s in seen] == [False, True]
        assert seen[0].local_port == port and seen[0].headers["host"] == f"127.0.0.1:{port}"
    finally:
        servers[0].stop()


def test_guard_refuses_another_viser_version_before_anything_listens(monkeypatch: pytest.MonkeyPatch) -> None:
    import viser

    started: list[int] = []
    monkeypatch.setattr(viser, "__version__", "1.2.0")
    with pytest.raises(ViserGuardError, match=r"viser 1\.2\.0 is installed"):
        guarded_start(lambda: started.append(1), lambda _req: Allow())
    assert started == []


def test_guard_refuses_when_its_wrapper_was_not_called() -> None:
    # E.g. a viser that no longer serves through websockets.asyncio.server.serve.
    with pytest.raises(ViserGuardError, match="did not get installed"):
        guarded_start(lambda: None, lambda _req: Allow())


def test_serve_exits_2_with_one_line_when_the_page_cannot_be_guarded(tmp_path: Path) -> None:
    import subprocess
    import sys

    from tests.serverproc import ROOT, free_port

    http_port, viser_port = free_port(), free_port()
    code = (
        "import sys, viser; viser.__version__ = '1.2.0'; from omniball.server.cli import main; "
        f"sys.exit(main(['serve', '--db', {str(tmp_path / 'v.db')!r}, '--http-port', '{http_port}', "
        f"'--viser-port', '{viser_port}']))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stdout + out.stderr
    errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "viser 1.2.0" in errors[0], out.stderr
    assert "Traceback" not in out.stderr


# ----- the pure policy


def _req(**kw: object) -> Incoming:
    base: dict[str, object] = {
        "method": "GET",
        "path": "/api/status",
        "query": "",
        "headers": {"host": "127.0.0.1:8000"},
        "websocket": False,
        "local_host": "127.0.0.1",
        "local_port": 8000,
    }
    base.update(kw)
    return Incoming(**base)  # type: ignore[arg-type]


CFG = AccessConfig(bound_host="127.0.0.1", http_port=8000, page_port=8080)


@pytest.mark.parametrize(
    ("host", "ok"),
    [
        ("127.0.0.1:8000", True),
        ("localhost:8000", True),
        ("LOCALHOST.", True),
        ("[::1]:8000", True),
        ("console.example:8000", True),
        ("evil.example:8000", False),
        ("127.0.0.1.evil.example", False),
        ("[::1", False),
        ("127.0.0.1:80x", False),
        ("", False),
    ],
)
def test_host_allow_list(host: str, ok: bool) -> None:
    cfg = AccessConfig(bound_host="127.0.0.1", http_port=8000, extra_hosts=frozenset({"console.example"}))
    d = decide(cfg, _req(headers={"host": host}))
    assert isinstance(d, Allow) is ok, d


def test_bound_to_all_addresses_the_arrival_address_is_allowed() -> None:
    cfg = AccessConfig(bound_host="0.0.0.0", http_port=8000, page_port=8080)
    lan = {"host": "192.168.1.5:8000", "origin": "http://192.168.1.5:8080"}
    assert isinstance(decide(cfg, _req(headers=lan, local_host="192.168.1.5")), Allow)
    assert isinstance(decide(cfg, _req(headers=lan, local_host="::ffff:192.168.1.5")), Allow)
    assert isinstance(decide(cfg, _req(headers=lan, local_host="10.0.0.7")), Reply)


@pytest.mark.parametrize(
    ("origin", "ok"),
    [
        ("http://127.0.0.1:8080", True),
        ("https://localhost:8080", True),
        ("http://127.0.0.1:8000", True),
        ("http://127.0.0.1", False),
        ("http://127.0.0.1:9999", False),
        ("null", False),
        ("http://evil.example:8080", False),
        ("file://", False),
        ("http://user@127.0.0.1:8080", False),
        ("http://127.0.0.1:8080/path", False),
    ],
)
def test_origin_must_be_this_consoles(origin: str, ok: bool) -> None:
    d = decide(CFG, _req(headers={"host": "127.0.0.1:8000", "origin": origin}))
    assert isinstance(d, Allow) is ok, d
    if not ok:
        assert isinstance(d, Reply) and d.status == 403


@pytest.mark.parametrize(
    ("ctype", "body", "status"),
    [
        (None, False, None),
        ("application/json", True, None),
        ("Application/JSON; charset=utf-8", True, None),
        ("text/plain", True, 415),
        ("application/x-www-form-urlencoded", True, 415),
        ("multipart/form-data; boundary=x", True, 415),
        ("text/plain", False, 415),
        (None, True, 415),
    ],
)
def test_mutating_requests_take_json_only(ctype: str | None, body: bool, status: int | None) -> None:
    headers = {"host": "127.0.0.1:8000", **({"content-type": ctype} if ctype else {})}
    for method in ("POST", "PUT", "PATCH", "DELETE"):
        d = decide(CFG, _req(method=method, headers=headers, has_body=body))
        assert (d.status if isinstance(d, Reply) else None) == status, (method, ctype, body)


def test_token_sources_and_the_redirect() -> None:
    cfg = AccessConfig(bound_host="0.0.0.0", http_port=8000, page_port=8080, token="s3cret")
    h = {"host": "127.0.0.1:8080"}
    assert isinstance(decide(cfg, _req(headers={**h, "authorization": "Bearer s3cret"})), Allow)
    assert isinstance(decide(cfg, _req(headers={**h, "cookie": "a=b; omniball_token=s3cret"})), Allow)
    assert isinstance(decide(cfg, _req(headers=h, query="token=s3cret", websocket=True)), Allow)
    assert isinstance(decide(cfg, _req(method="POST", headers=h, query="token=s3cret")), Allow)
    red = decide(cfg, _req(path="/a%20b", headers=h, query="x=1&token=s3cret&y=%26"))
    assert isinstance(red, Reply) and red.status == 303
    assert dict(red.headers)["Location"] == "/a%20b?x=1&y=%26"
    red2 = decide(cfg, _req(path="//evil.example/x", headers=h, query="token=s3cret"))
    assert isinstance(red2, Reply) and dict(red2.headers)["Location"] == "/evil.example/x"
    assert dict(red.headers)["Set-Cookie"] == "omniball_token=s3cret; HttpOnly; SameSite=Strict; Path=/"
    for bad in ({"authorization": "Bearer nope"}, {"cookie": "omniball_token=s3cre"}, {}):
        d = decide(cfg, _req(headers={**h, **bad}))
        assert isinstance(d, Reply) and d.status == 401 and d.content_type == "application/json"
    login = decide(cfg, _req(headers={**h, "accept": "text/html"}))
    assert isinstance(login, Reply) and login.status == 401 and login.content_type.startswith("text/html")
    # The CORS preflight carries no credentials: answered for the page, before the token.
    pre = {
        "host": "127.0.0.1:8000",
        "origin": "http://127.0.0.1:8080",
        "access-control-request-method": "POST",
    }
    d = decide(cfg, _req(method="OPTIONS", headers=pre))
    assert isinstance(d, Reply) and d.status == 204
    assert ("Access-Control-Allow-Origin", "http://127.0.0.1:8080") in d.headers


# ----- a real browser off loopback: login, cookie, page and its websocket


@pytest.mark.browser
def test_browser_opens_the_token_link_and_the_page_connects(wide: ServerProc) -> None:
    playwright_sync = pytest.importorskip("playwright.sync_api")
    from tests.test_browser import CHROMIUM, CHROMIUM_ARGS, deprioritise_browsers

    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (run .ci/ensure-chromium)")
    token = wide.token
    assert token
    page_url = f"http://127.0.0.1:{wide.viser_port}/"
    with playwright_sync.sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        ctx = pw.chromium.launch_persistent_context(
            profile,
            executable_path=str(CHROMIUM),
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 960, "height": 600},
        )
        try:
            deprioritise_browsers()
            page = ctx.new_page()
            page.set_default_timeout(90_000)
            r = page.goto(page_url)
            assert r is not None and r.status == 401
            page.locator("input[name=token]").fill(token)
            viser_ws = f"ws://127.0.0.1:{wide.viser_port}"
            with page.expect_websocket(lambda ws: ws.url.startswith(viser_ws), timeout=90_000) as opened:
                page.get_by_role("button", name="Open").click()
            # The page's websocket, opened with the cookie alone, carries viser's messages.
            opened.value.wait_for_event("framereceived", timeout=90_000)
            assert not opened.value.is_closed()
            page.wait_for_url(page_url)
            (cookie,) = [c for c in ctx.cookies() if c["name"] == "omniball_token"]
            assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and cookie["value"] == token
            assert "token=" not in page.url
            assert page.evaluate("() => document.cookie") == ""  # HttpOnly: not readable by scripts
        finally:
            ctx.close()


def test_allowed_hosts_setting_from_toml_env_and_flags(tmp_path: Path) -> None:
    from omniball.server.settings import SettingsError, load_settings

    toml = tmp_path / "c.toml"
    toml.write_text('allowed_hosts = ["Console.Example.", "[fe80::1]"]\n')
    assert load_settings({}, env={}, config=str(toml)).allowed_hosts == ("console.example", "fe80::1")
    env = {"OMNIBALL_ALLOWED_HOSTS": "a.example, 10.0.0.5"}
    assert load_settings({}, env=env).allowed_hosts == ("a.example", "10.0.0.5")
    assert load_settings({"allowed_hosts": ["b.example"]}, env=env).allowed_hosts == ("b.example",)
    for bad in ("http://x.example", "x.example:8000", "a/b", "bad host"):
        with pytest.raises(SettingsError, match="allowed_hosts"):
            load_settings({"allowed_hosts": [bad]}, env={})


@pytest.mark.browser
def test_a_browser_on_another_address_reaches_the_api_where_it_found_the_page(wide: ServerProc) -> None:
    """Bound to 0.0.0.0 the service knows the API as 127.0.0.1; a browser that reached the page
    by the machine's LAN address must get its jog socket and E-STOP on that address (the
    cookie carries the token there; no token in any URL), and the pinned E-STOP must work."""
    playwright_sync = pytest.importorskip("playwright.sync_api")
    from tests.test_browser import CHROMIUM, CHROMIUM_ARGS, deprioritise_browsers

    ip = lan_ip()
    if ip is None:
        pytest.skip("this machine has no non-loopback address")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (run .ci/ensure-chromium)")
    token = wide.token
    assert token
    with playwright_sync.sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        ctx = pw.chromium.launch_persistent_context(
            profile, executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 960, "height": 600},
        )
        try:
            deprioritise_browsers()
            page = ctx.new_page()
            page.set_default_timeout(90_000)
            jog_prefix = f"ws://{ip}:{wide.http_port}/api/jog?lease="
            with page.expect_websocket(lambda ws: ws.url.startswith(jog_prefix), timeout=90_000) as jog:
                page.goto(f"http://{ip}:{wide.viser_port}/?token={token}")
            assert "token=" not in jog.value.url
            page.wait_for_function("() => !!window.__omniballEstop", timeout=90_000)
            page.wait_for_timeout(1000)
            assert not jog.value.is_closed()  # the API accepted it: right host, cookie token
            with page.expect_response(lambda r: r.url == f"http://{ip}:{wide.http_port}/api/estop") as resp:
                page.get_by_role("button", name="Emergency stop (pinned)").click()
            assert resp.value.status == 200
            auth = {"Authorization": f"Bearer {token}"}
            with wide.client(headers=auth) as c:
                assert c.get("/api/status").json()["estopped"] is True
        finally:
            ctx.close()
