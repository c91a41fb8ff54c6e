"""The access policy in front of the Foxglove SDK's WebSocket server.

The SDK's server (Rust) has no hook for its HTTP handshake, so it listens on a loopback port of
its own and :class:`GuardedPort` listens on the console's Foxglove port: it reads each
connection's HTTP request head, runs the console's access policy on it (Host, Origin, token off
loopback: the same ``decide`` as the API and the 3D page) and answers a refusal itself; an
admitted connection is handed to the SDK (head included, so the SDK does the websocket
handshake) and its bytes are copied both ways in 64 KiB reads, not message by message, so
the relay costs little CPU and adds no per-message wait. Foxglove's own web app
(``FOXGLOVE_APP_ORIGINS``) is the one foreign page allowed to connect: the bridge is
read-only (the SDK server advertises no client publish, parameters or services). A client
that does not offer the subprotocol ``foxglove.sdk.v1`` gets HTTP 400, as from the SDK itself.

The SDK's own port (a free one, on 127.0.0.1) is not guarded: it is announced nowhere, but a
process on this machine that scans loopback ports can read the stream there.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import threading
from collections.abc import Callable
from dataclasses import replace

from omniball.server.http.access_policy import Decision, Incoming, Reply
from omniball.server.startup_errors import port_in_use

SUBPROTOCOL = "foxglove.sdk.v1"
#: Origins of Foxglove's web app, allowed beside the console's own pages.
FOXGLOVE_APP_ORIGINS = frozenset({"https://app.foxglove.dev"})
Policy = Callable[[Incoming], Decision]
#: The longest request head read (request line and headers) and how long a client may take.
HEAD_MAX_BYTES = 16 * 1024
HEAD_TIMEOUT_S = 10.0
_CHUNK = 1 << 16


def foxglove_policy(policy: Policy) -> Policy:
    """``policy`` with Foxglove's web app treated as a client without an Origin (so it passes the
    Host and token rules, and only those) and the subprotocol required."""

    def decide(req: Incoming) -> Decision:
        offered = {p.strip() for p in req.headers.get("sec-websocket-protocol", "").split(",")}
        if not req.websocket or SUBPROTOCOL not in offered:
            return Reply(400, f"this port serves Foxglove over the websocket subprotocol {SUBPROTOCOL}")
        if req.headers.get("origin") in FOXGLOVE_APP_ORIGINS:
            req = replace(req, headers={k: v for k, v in req.headers.items() if k != "origin"})
        return policy(req)

    return decide


def parse_head(raw: bytes, local_host: str, local_port: int) -> Incoming | None:
    """The policy's view of an HTTP/1.x request head (ending in a blank line); None if malformed."""
    lines = raw.decode("latin-1").split("\r\n")
    parts = lines[0].split(" ")
    if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
        return None
    method, target, _ = parts
    headers: dict[str, str] = {}
    for line in lines[1:]:
        if not line:
            break
        name, sep, value = line.partition(":")
        if not sep or not name.strip() or name != name.strip():
            return None
        key, value = name.lower(), value.strip()
        joiner = "; " if key == "cookie" else ", "
        headers[key] = headers[key] + joiner + value if key in headers else value
    path, _, query = target.partition("?")
    return Incoming(
        method=method.upper(),
        path=path or "/",
        query=query,
        headers=headers,
        websocket=headers.get("upgrade", "").lower() == "websocket",
        local_host=local_host,
        local_port=local_port,
    )


def http_reply(reply: Reply) -> bytes:
    """A refusal as a complete HTTP/1.1 response that closes the connection."""
    body, ctype = reply.payload()
    try:
        phrase = http.HTTPStatus(reply.status).phrase
    except ValueError:
        phrase = "Refused"
    head = [f"HTTP/1.1 {reply.status} {phrase}", *(f"{k}: {v}" for k, v in reply.headers)]
    if body or reply.status not in (204, 303):
        head.append(f"Content-Type: {ctype}")
    head += [f"Content-Length: {len(body)}", "Connection: close", "", ""]
    return "\r\n".join(head).encode("latin-1") + body


async def _pump(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
    with contextlib.suppress(OSError, asyncio.IncompleteReadError):
        while data := await src.read(_CHUNK):
            dst.write(data)
            await dst.drain()


async def _close(writer: asyncio.StreamWriter) -> None:
    writer.close()
    with contextlib.suppress(OSError):
        await writer.wait_closed()


class GuardedPort:
    """Listens on ``(host, port)`` (port 0: any free one) on a thread of its own and relays each
    admitted connection to the SDK's server on ``127.0.0.1:upstream_port``."""

    def __init__(self, policy: Policy, host: str, port: int, upstream_port: int) -> None:
        self._policy = foxglove_policy(policy)
        self._host, self._port = host, port
        self._upstream_port = upstream_port
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.Server | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.port = port

    def start(self) -> None:
        """Bind and serve; raises StartupError (``foxglove_port``) when the port is taken."""
        self._thread = threading.Thread(target=self._run, name="omniball-foxglove-guard", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            err = self._error
            if isinstance(err, OSError):
                raise port_in_use("foxglove_port", self._host, self._port) from None
            raise err

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._open())
        except BaseException as exc:  # handed to start()
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            loop.close()

    async def _open(self) -> None:
        self._server = await asyncio.start_server(self._handle, self._host, self._port, limit=HEAD_MAX_BYTES)
        self.port = int(self._server.sockets[0].getsockname()[1])

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
        except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, OSError):
            await _close(writer)
            return
        local = writer.get_extra_info("sockname") or ("", 0)
        req = parse_head(head, str(local[0]), int(local[1]))
        decision = self._policy(req) if req is not None else Reply(400, "malformed request")
        if isinstance(decision, Reply):
            with contextlib.suppress(OSError):
                writer.write(http_reply(decision))
                await writer.drain()
            await _close(writer)
            return
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self._upstream_port)
        except OSError:
            with contextlib.suppress(OSError):
                writer.write(http_reply(Reply(503, "the Foxglove bridge is not running")))
            await _close(writer)
            return
        up_writer.write(head)  # the SDK answers the handshake itself
        tasks = {asyncio.create_task(_pump(reader, up_writer)), asyncio.create_task(_pump(up_reader, writer))}
        _done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in pending:
            t.cancel()
        await asyncio.gather(*pending, return_exceptions=True)
        await _close(up_writer)
        await _close(writer)

    def stop(self) -> None:
        loop, server = self._loop, self._server
        if loop is None or server is None or loop.is_closed():
            return

        async def close() -> None:
            server.close()
            for task in asyncio.all_tasks():  # open relays: the clients are disconnected
                if task is not asyncio.current_task():
                    task.cancel()
            loop.stop()

        with contextlib.suppress(RuntimeError):
            asyncio.run_coroutine_threadsafe(close(), loop)
        if self._thread is not None:
            self._thread.join(5.0)
