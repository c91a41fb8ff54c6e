"""Access control: loopback needs nothing; on any other address every state-changing request
and every websocket needs the access token (``Authorization: Bearer …`` or ``?token=``).
Websockets also check ``Origin``. CORS is off (no CORS middleware is installed)."""

from __future__ import annotations

import hmac
import os
import secrets
from collections.abc import Awaitable, Callable
from pathlib import Path

from fastapi import Request, WebSocket
from fastapi.responses import JSONResponse, Response

from server.settings import Settings


def load_or_create_token(path: Path) -> tuple[str, bool]:
    """The access token stored at ``path`` (0600), created on first start. Returns (token, created)."""
    if path.exists():
        return path.read_text(encoding="utf-8").strip(), False
    token = secrets.token_urlsafe(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(token + "\n")
    return token, True


def _presented(headers: dict[str, str] | object, query: dict[str, str] | object) -> str | None:
    auth = getattr(headers, "get", lambda _k: None)("authorization")
    if isinstance(auth, str) and auth.lower().startswith("bearer "):
        return auth[7:].strip()
    tok = getattr(query, "get", lambda _k: None)("token")
    return tok if isinstance(tok, str) else None


def _token_ok(expected: str | None, presented: str | None) -> bool:
    if expected is None:
        return True
    return presented is not None and hmac.compare_digest(expected, presented)


def allowed_origins(settings: Settings, extra: list[str]) -> set[str]:
    hosts = {settings.host}
    if settings.is_loopback:
        hosts |= {"127.0.0.1", "localhost"}
    ports = {settings.http_port, settings.viser_port}
    out = {f"http://{h}:{p}" for h in hosts for p in ports}
    return out | set(extra)


def install(app: object, settings: Settings, token: str | None) -> None:
    """Attach the token check to ``app`` (a FastAPI app)."""
    from fastapi import FastAPI

    assert_app: FastAPI = app  # type: ignore[assignment]
    assert_app.state.token = token
    assert_app.state.origins = allowed_origins(settings, [])

    @assert_app.middleware("http")
    async def check_token(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Response:
        if request.method in ("POST", "PUT", "DELETE", "PATCH") and not _token_ok(
            request.app.state.token, _presented(request.headers, request.query_params)
        ):
            return JSONResponse(
                {"detail": "access token required (Authorization: Bearer <token>)"}, status_code=401
            )
        return await call_next(request)


async def ws_allowed(ws: WebSocket) -> bool:
    """Check Origin and token before accepting; closes the socket (4403/4401) when refused."""
    origin = ws.headers.get("origin")
    if origin is not None and origin not in ws.app.state.origins:
        await ws.close(code=4403, reason="origin not allowed")
        return False
    if not _token_ok(ws.app.state.token, _presented(ws.headers, ws.query_params)):
        await ws.close(code=4401, reason="access token required")
        return False
    return True
