"""Websockets: ``/api/telemetry`` (status at 30 Hz, orjson) and ``/api/jog`` (teleop input).

Both check ``Origin`` (CORS does not cover websockets) and, off loopback, the access token.
"""

from __future__ import annotations

import asyncio
import math
import time

import orjson
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from server.api import status_dict
from server.security import ws_allowed
from server.service import ConsoleService
from web.service import ServiceError

ws_router = APIRouter()
TELEMETRY_HZ = 30.0


def _svc(ws: WebSocket) -> ConsoleService:
    svc: ConsoleService = ws.app.state.service
    return svc


@ws_router.websocket("/api/telemetry")
async def telemetry(ws: WebSocket) -> None:
    if not await ws_allowed(ws):
        return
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
    client = ws.query_params.get("client", "api")
    key = ws.query_params.get("key")
    # A page client must prove it is that client: the key is bound to it by the server.
    if client.startswith("viser-") and (key is None or not svc.check_client_key(client, key)):
        return None
    if len(client) > 64:
        return None
    return client


@ws_router.websocket("/api/jog")
async def jog(ws: WebSocket) -> None:
    """Messages ``{"vx","vy","wz"}`` each in [-1, 1] (scaled by the jog limits). Silence for
    250 ms ramps the robot to zero (in the control loop); closing the socket does too."""
    if not await ws_allowed(ws):
        return
    svc = _svc(ws)
    client = _client_for(ws, svc)
    if client is None:
        await ws.close(code=4403, reason="bad client key")
        return
    await ws.accept()
    try:
        while True:
            raw = await ws.receive_text()
            try:
                msg = orjson.loads(raw)
                vals = [msg.get(k, 0.0) for k in ("vx", "vy", "wz")] if isinstance(msg, dict) else None
                if vals is None or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in vals
                ):
                    raise ValueError("expected {'vx','vy','wz'} numbers in [-1, 1]")
                svc.jog(float(vals[0]), float(vals[1]), float(vals[2]), client)
                await ws.send_text('{"ok":true}')
            except (ValueError, orjson.JSONDecodeError, ServiceError) as exc:
                await ws.send_text(orjson.dumps({"ok": False, "error": str(exc)}).decode())
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        svc.jog_release(client)
