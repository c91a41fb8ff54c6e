"""Websockets: ``/api/telemetry`` (status at 30 Hz, orjson) and ``/api/jog`` (teleop input).

Host, Origin and (off loopback) the access token are checked before the handshake by the
access middleware (``server/http/security.py``), as for every route.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import orjson
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from omniball.server.console.service import ConsoleService
from omniball.server.http.routes import status_dict
from omniball.web.service import ServiceError

ws_router = APIRouter()
TELEMETRY_HZ = 30.0


def _svc(ws: WebSocket) -> ConsoleService:
    svc: ConsoleService = ws.app.state.service
    return svc


@ws_router.websocket("/api/telemetry")
async def telemetry(ws: WebSocket) -> None:
    await ws.accept()
    svc = _svc(ws)
    period = 1.0 / TELEMETRY_HZ
    next_t = time.monotonic()
    try:
        while True:
            payload = await asyncio.to_thread(status_dict, svc)
            await ws.send_bytes(orjson.dumps(payload))
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
    except (WebSocketDisconnect, RuntimeError):
        return


def _client_for(ws: WebSocket, svc: ConsoleService) -> str | None:
    """The session secret from ``?lease=`` or header ``X-Control-Lease``, if the server
    issued it (``POST /api/control`` or a page session); None otherwise."""
    lease = ws.query_params.get("lease") or ws.headers.get("x-control-lease")
    return lease if lease and svc.has_session(lease) else None


@ws_router.websocket("/api/jog")
async def jog(ws: WebSocket) -> None:
    """Text messages ``{"vx","vy","wz"}`` each in [-1, 1] (scaled by the jog limits). 200 ms
    after the last message was received (or when the socket closes) the control loop stops the
    robot as hard as an e-stop does, whatever the message rate; see ``_jog_messages``."""
    svc = _svc(ws)
    client = _client_for(ws, svc)
    if client is None:
        await ws.close(code=4403, reason="unknown lease: get one with POST /api/control")
        return
    await ws.accept()
    try:
        await _jog_messages(ws, svc, client)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        svc.jog_release(client)


def _parse_jog(raw: str) -> tuple[float, float, float]:
    """``(vx, vy, wz)`` of one jog message; ValueError naming the rule otherwise."""
    msg = orjson.loads(raw)
    vals = [msg.get(k, 0.0) for k in ("vx", "vy", "wz")] if isinstance(msg, dict) else None
    if vals is None or not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in vals
    ):
        raise ValueError("expected {'vx','vy','wz'} numbers in [-1, 1]")
    return float(vals[0]), float(vals[1]), float(vals[2])


async def _jog_messages(ws: WebSocket, svc: ConsoleService, client: str) -> None:
    """Receive jog input until the socket closes; forward only the newest message.

    Each message is stamped with ``time.monotonic()`` as it is received and the control loop's
    dead-man counts from that stamp. Receiving goes on while a forward is in flight (it runs in
    a worker thread), so a backlog is drained and coalesced rather than applied late: an invalid
    message is answered at once, a valid one when it is forwarded; one superseded before it was
    forwarded gets no answer. A binary frame closes the socket with 1003 (unsupported data).
    """
    newest: list[tuple[float, float, float, float]] = []
    ready = asyncio.Event()
    closing = False

    async def forward() -> None:
        while True:
            await ready.wait()
            ready.clear()
            if closing or not newest:
                return
            vx, vy, wz, stamp = newest.pop()
            try:
                await asyncio.to_thread(svc.jog, vx, vy, wz, client, received_s=stamp)
                reply = '{"ok":true}'
            except ServiceError as exc:
                reply = orjson.dumps({"ok": False, "error": str(exc)}).decode()
            await ws.send_text(reply)

    task = asyncio.create_task(forward())
    try:
        while not task.done():
            msg = await ws.receive()
            stamp = time.monotonic()
            if msg["type"] == "websocket.disconnect":
                return
            text = msg.get("text")
            if text is None:
                await ws.close(code=1003, reason="jog messages are JSON text")
                return
            try:
                vals = _parse_jog(text)
            except ValueError as exc:
                await ws.send_text(orjson.dumps({"ok": False, "error": str(exc)}).decode())
                continue
            newest[:] = [(*vals, stamp)]
            ready.set()
            # A backlog is already queued, so the next receive would not yield: hand the loop
            # to the forwarder now, or a flood keeps the newest input from the control loop
            # until the dead-man fires.
            await asyncio.sleep(0)
        task.result()  # the forwarder stopped on an error (the socket went away): raise it
    finally:
        # Let a forward in flight finish before the caller releases the jog, so a late input
        # cannot land after the release.
        closing = True
        ready.set()
        with contextlib.suppress(Exception):
            await task
