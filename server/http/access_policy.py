"""The console's access policy: one pure decision for every HTTP request and websocket
handshake, on the API port (FastAPI, ``server/http/security.py``) and on the 3D page's port (viser,
``server/http/viser_guard.py``). No framework, clock or I/O here: the adapters turn their request
into an :class:`Incoming` and a :class:`Reply` back into their own response.

Rules, in order:

1. ``Host`` must name this console: the bound address, ``127.0.0.1``/``localhost``/``::1``,
   the local address the connection arrived on, or a name in ``allowed_hosts`` (DNS rebinding).
2. ``Origin``, when present, must be ``http(s)://<allowed host>:<port>`` with the port of the
   API, of the page, or of the connection itself; ``null`` and anything else are refused
   (cross-site requests and cross-site websocket hijacking).
3. A CORS preflight from the page's own origin is answered; nobody else gets CORS headers.
4. Off loopback the access token on every request: ``Authorization: Bearer``, the
   ``omniball_token`` cookie or ``?token=``. A valid ``?token=`` on a page GET sets the cookie
   and redirects to the URL without it; a browser without a token gets a login page.
5. Mutating methods take ``application/json`` only (a form or ``text/plain`` body cannot be
   sent cross-site without a preflight then).
"""

from __future__ import annotations

import hmac
import ipaddress
import json
from collections.abc import Mapping
from dataclasses import dataclass, replace
from urllib.parse import parse_qsl, unquote_plus, urlsplit

COOKIE_NAME = "omniball_token"
MUTATING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})
#: Request headers the page's own origin may send cross-port (the E-STOP overlay, lease header).
CORS_ALLOW_HEADERS = "Content-Type, Authorization, X-Control-Lease, X-Client-Id"
CORS_ALLOW_METHODS = "GET, POST, PUT, PATCH, DELETE"


@dataclass(frozen=True, slots=True)
class AccessConfig:
    """What the policy knows about this console. ``token`` is None on loopback (no token
    needed); ``page_port`` is None without the 3D page."""

    bound_host: str
    http_port: int
    page_port: int | None = None
    token: str | None = None
    extra_hosts: frozenset[str] = frozenset()

    def with_page_port(self, port: int | None) -> AccessConfig:
        return replace(self, page_port=port)


@dataclass(frozen=True, slots=True)
class Incoming:
    """One HTTP request or websocket handshake. ``headers`` has lower-case names; ``path`` is
    the raw (percent-encoded) path, ``query`` the raw query string without ``?``;
    ``local_host``/``local_port`` the address the connection arrived on."""

    method: str
    path: str
    query: str
    headers: Mapping[str, str]
    websocket: bool
    local_host: str
    local_port: int
    has_body: bool = False


@dataclass(frozen=True, slots=True)
class Allow:
    """Go on. ``cors_headers`` are added to the response (only for the page's own origin)."""

    cors_headers: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True, slots=True)
class Reply:
    """Answer here instead of the route: a refusal, a redirect, the login page or a preflight.
    ``body`` None means a JSON ``{"detail": reason}`` body."""

    status: int
    reason: str
    headers: tuple[tuple[str, str], ...] = ()
    body: bytes | None = None
    content_type: str = "application/json"

    def payload(self) -> tuple[bytes, str]:
        """The body bytes and their content type."""
        if self.body is not None:
            return self.body, self.content_type
        return json.dumps({"detail": self.reason}).encode(), "application/json"


Decision = Allow | Reply


def decide(cfg: AccessConfig, req: Incoming) -> Decision:
    """Apply the rules of the module docstring to one request."""
    hosts = allowed_hosts(cfg, req.local_host)
    host = host_name(req.headers.get("host"))
    if host is None or host not in hosts:
        shown = (req.headers.get("host") or "")[:80]
        return Reply(421, f"Host {shown!r} is not served here (add it with --allow-host NAME)")
    origin = req.headers.get("origin")
    page_origin = False
    if origin is not None:
        port = origin_port(origin, hosts)
        if port is None or port not in {cfg.http_port, cfg.page_port, req.local_port}:
            return Reply(403, f"Origin {origin[:80]!r} is not this console's page")
        page_origin = port == cfg.page_port and port != req.local_port
    cors = _cors_headers(origin) if origin is not None and page_origin else ()
    if req.method == "OPTIONS" and origin is not None and "access-control-request-method" in req.headers:
        if not page_origin:
            return Reply(403, f"cross-origin requests from {origin[:80]!r} are not allowed")
        return Reply(204, "preflight", headers=cors, body=b"")
    if cfg.token is not None:
        refused = _token_decision(cfg.token, req)
        if refused is not None:
            return refused
    if req.method in MUTATING:
        ctype = req.headers.get("content-type")
        media = ctype.split(";", 1)[0].strip().lower() if ctype is not None else None
        if (media is not None or req.has_body) and media != "application/json":
            return Reply(415, f"Content-Type {ctype!r}: {req.method} takes application/json only")
    return Allow(cors)


def allowed_hosts(cfg: AccessConfig, local_host: str) -> frozenset[str]:
    """The host names a request may use here (normalised as :func:`host_name` does)."""
    names = {cfg.bound_host, local_host, *LOOPBACK_NAMES, *cfg.extra_hosts}
    return frozenset(n for n in (_normalise(x) for x in names) if n)


def host_name(value: str | None) -> str | None:
    """The host part of a ``Host`` header (``name``, ``name:port``, ``[v6]:port``), normalised;
    None when missing or malformed."""
    if not value:
        return None
    value = value.strip()
    if value.startswith("["):
        name, sep, rest = value[1:].partition("]")
        if not sep or (rest and not (rest.startswith(":") and _is_port(rest[1:]))):
            return None
        return _normalise(name) or None
    name, sep, port = value.rpartition(":")
    if not sep:
        name = value
    elif not _is_port(port):
        return None
    return _normalise(name) or None


def origin_port(origin: str, hosts: frozenset[str]) -> int | None:
    """The port of an ``http(s)://host[:port]`` origin whose host is in ``hosts``, else None."""
    try:
        parts = urlsplit(origin)
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in ("http", "https") or parts.path or parts.query or parts.username:
        return None
    if parts.hostname is None or _normalise(parts.hostname) not in hosts:
        return None
    return port if port is not None else (443 if parts.scheme == "https" else 80)


def presented_tokens(req: Incoming) -> tuple[str | None, str | None, str | None]:
    """(bearer, cookie, query) tokens the request carries."""
    auth = req.headers.get("authorization", "")
    bearer = auth[7:].strip() if auth[:7].lower() == "bearer " else None
    cookie = None
    for part in req.headers.get("cookie", "").split(";"):
        name, sep, value = part.strip().partition("=")
        if sep and name == COOKIE_NAME:
            cookie = value.strip().strip('"')
    query = next((v for k, v in parse_qsl(req.query, keep_blank_values=True) if k == "token"), None)
    return bearer, cookie, query


def token_ok(expected: str, presented: str | None) -> bool:
    return presented is not None and hmac.compare_digest(expected.encode(), presented.encode())


def cookie_header(token: str) -> str:
    """The ``Set-Cookie`` value that keeps the token in the browser (per host: both ports)."""
    return f"{COOKIE_NAME}={token}; HttpOnly; SameSite=Strict; Path=/"


def _token_decision(token: str, req: Incoming) -> Reply | None:
    bearer, cookie, query = presented_tokens(req)
    if token_ok(token, query) and req.method == "GET" and not req.websocket:
        rest = "&".join(s for s in req.query.split("&") if s and unquote_plus(s.split("=", 1)[0]) != "token")
        # "/" + the path without leading slashes: "//host/..." would redirect to another site.
        location = "/" + req.path.lstrip("/") + (f"?{rest}" if rest else "")
        return Reply(
            303,
            "token accepted; it is kept in a cookie",
            headers=(("Location", location), ("Set-Cookie", cookie_header(token))),
            body=b"",
        )
    if any(token_ok(token, t) for t in (bearer, cookie, query)):
        return None
    wrong = any(t is not None for t in (bearer, cookie, query))
    reason = "wrong access token" if wrong else "access token required"
    reason += " (Authorization: Bearer <token>, the omniball_token cookie or ?token=)"
    challenge = (("WWW-Authenticate", "Bearer"),)
    if req.method == "GET" and not req.websocket and "text/html" in req.headers.get("accept", ""):
        page = login_page(wrong)
        return Reply(401, reason, headers=challenge, body=page, content_type="text/html; charset=utf-8")
    return Reply(401, reason, headers=challenge)


def login_page(wrong: bool) -> bytes:
    """A small page whose form GETs the same URL with ``?token=``."""
    note = "<p><b>That token is wrong.</b></p>" if wrong else ""
    text = (
        "<!doctype html><html><head><meta charset='utf-8'><title>omniball: access token</title></head>"
        "<body style='font-family:sans-serif;max-width:28em;margin:4em auto'>"
        "<h1>omniball console</h1><p>This console is reachable from the network, so it needs its "
        "access token. <code>omniball serve</code> prints a link with it at start; the token is "
        "also stored next to the database (<code>*.token</code>).</p>"
        f"{note}<form method='get'><label>Access token <input name='token' type='password' "
        "autocomplete='current-password' autofocus required></label> <button>Open</button></form>"
        "</body></html>"
    )
    return text.encode()


def _cors_headers(origin: str) -> tuple[tuple[str, str], ...]:
    return (
        ("Access-Control-Allow-Origin", origin),
        ("Access-Control-Allow-Credentials", "true"),
        ("Access-Control-Allow-Methods", CORS_ALLOW_METHODS),
        ("Access-Control-Allow-Headers", CORS_ALLOW_HEADERS),
        ("Access-Control-Max-Age", "600"),
        ("Vary", "Origin"),
    )


def _is_port(text: str) -> bool:
    return text.isdigit() and len(text) <= 5


def _normalise(name: str) -> str:
    """Lower case, no brackets or trailing dot; IPv4-mapped IPv6 as IPv4."""
    name = name.strip().strip("[]").rstrip(".").lower()
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        return name
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        return str(ip.ipv4_mapped)
    return str(ip)
