"""Access control on the API port: the access token file and a pure ASGI middleware that runs
:func:`omniball.server.http.access_policy.decide` on every ``http`` and ``websocket`` scope before any route.
A refused websocket gets an HTTP error during the handshake (never accepted). The 3D page's
port runs the same policy through ``server/http/viser_guard.py``."""

from __future__ import annotations

import os
import secrets
import threading
from collections.abc import Awaitable, Callable, MutableMapping
from pathlib import Path
from typing import Any

from omniball.server.errors import StartupError
from omniball.server.http.access_policy import AccessConfig, Allow, Decision, Incoming, Reply, decide
from omniball.server.settings import Settings

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: The shortest access token accepted from a token file (a created one has 43).
_MIN_TOKEN_CHARS = 16

#: OpenAPI ``responses`` every route may give because of the access policy.
ACCESS_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"description": "Off loopback: the access token is missing or wrong"},
    403: {"description": "Origin is not this console's page (cross-site request)"},
    415: {"description": "A mutating request whose body or Content-Type is not application/json"},
    421: {"description": "Host is not this console's (DNS rebinding); see --allow-host"},
}


def load_or_create_token(path: Path) -> tuple[str, bool]:
    """The access token stored at ``path`` (0600), created on first start. Returns (token, created).

    Raises StartupError naming ``token_file`` when the file cannot be read or created, or holds
    no usable token (fewer than 16 characters)."""
    try:
        if path.exists():
            token = path.read_text(encoding="utf-8").strip()
            if len(token) < _MIN_TOKEN_CHARS or not token.isprintable() or " " in token:
                raise StartupError(
                    f"token_file = {str(path)!r}: holds no usable token (at least {_MIN_TOKEN_CHARS} "
                    "printable characters, no spaces); delete it to have a new one created"
                )
            return token, False
        token = secrets.token_urlsafe(32)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(token + "\n")
    except FileExistsError:
        raise StartupError(
            f"token_file = {str(path)!r}: cannot create the access token: "
            f"{str(path.parent)!r} is not a folder"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise StartupError(
            f"token_file = {str(path)!r}: cannot read or create the access token: {why}"
        ) from None
    return token, True


class AccessPolicy:
    """The console's :class:`AccessConfig`, shared by both ports. Thread-safe: the config is
    immutable and replaced whole (the page's port is known only once viser has bound it)."""

    def __init__(self, config: AccessConfig) -> None:
        self._config = config
        self._lock = threading.Lock()

    @classmethod
    def from_settings(cls, settings: Settings, token: str | None) -> AccessPolicy:
        return cls(
            AccessConfig(
                bound_host=settings.host,
                http_port=settings.http_port,
                page_port=settings.viser_port if settings.viser else None,
                token=None if settings.is_loopback else token,
                extra_hosts=frozenset(settings.allowed_hosts),
            )
        )

    @property
    def config(self) -> AccessConfig:
        return self._config

    def set_page_port(self, port: int | None) -> None:
        with self._lock:
            self._config = self._config.with_page_port(port)

    def decide(self, req: Incoming) -> Decision:
        return decide(self._config, req)


class AccessMiddleware:
    """Pure ASGI middleware: the policy first, then the app (routes, docs, websockets)."""

    def __init__(self, app: ASGIApp, policy: AccessPolicy) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        decision = self.policy.decide(incoming_from_asgi(scope))
        if isinstance(decision, Reply):
            if scope["type"] == "http":
                await _send_http(send, decision)
            else:
                await _refuse_websocket(scope, send, decision)
            return
        if scope["type"] == "http" and decision.cors_headers:
            send = _with_headers(send, decision)
        await self.app(scope, receive, send)


def incoming_from_asgi(scope: Scope) -> Incoming:
    """The policy's view of an ASGI ``http``/``websocket`` scope."""
    headers: dict[str, str] = {}
    for raw_name, raw_value in scope.get("headers", []):
        name = raw_name.decode("latin-1").lower()
        value = raw_value.decode("latin-1")
        sep = "; " if name == "cookie" else ", "
        headers[name] = headers[name] + sep + value if name in headers else value
    server = scope.get("server") or ("", 0)
    raw_path = scope.get("raw_path")
    path = raw_path.decode("latin-1") if isinstance(raw_path, bytes) else str(scope.get("path", "/"))
    length = headers.get("content-length", "0").strip()
    has_body = "transfer-encoding" in headers or (length not in ("", "0"))
    websocket = scope["type"] == "websocket"
    return Incoming(
        method="GET" if websocket else str(scope.get("method", "GET")).upper(),
        path=path,
        query=bytes(scope.get("query_string", b"")).decode("latin-1"),
        headers=headers,
        websocket=websocket,
        local_host=str(server[0]),
        local_port=int(server[1] or 0),
        has_body=has_body,
    )


def _encoded(reply: Reply) -> tuple[bytes, list[tuple[bytes, bytes]]]:
    body, ctype = reply.payload()
    headers = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in reply.headers]
    if body or reply.status not in (204, 303):
        headers.append((b"content-type", ctype.encode("latin-1")))
    headers.append((b"content-length", str(len(body)).encode()))
    return body, headers


async def _send_http(send: Send, reply: Reply) -> None:
    body, headers = _encoded(reply)
    await send({"type": "http.response.start", "status": reply.status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def _refuse_websocket(scope: Scope, send: Send, reply: Reply) -> None:
    # An HTTP answer during the handshake (the socket is never accepted); servers without the
    # websocket.http.response extension answer a pre-accept close with 403.
    if "websocket.http.response" in scope.get("extensions", {}):
        body, headers = _encoded(reply)
        await send({"type": "websocket.http.response.start", "status": reply.status, "headers": headers})
        await send({"type": "websocket.http.response.body", "body": body})
        return
    await send({"type": "websocket.close", "code": 1008, "reason": reply.reason[:120]})


def _with_headers(send: Send, decision: Allow) -> Send:
    extra = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in decision.cors_headers]

    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.start":
            message = dict(message)
            message["headers"] = [*message.get("headers", []), *extra]
        await send(message)

    return wrapped


def install(app: Any, policy: AccessPolicy) -> None:
    """Put the access middleware in front of every route of ``app`` (a FastAPI app)."""
    app.state.access = policy
    app.add_middleware(AccessMiddleware, policy=policy)
