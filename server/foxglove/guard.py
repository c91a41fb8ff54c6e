"""The access policy in front of the Foxglove SDK's WebSocket server.

The SDK's server (Rust) has no hook for its HTTP handshake, so it listens on a loopback port of
its own and :class:`GuardedPort` listens on the console's Foxglove port: every handshake goes
through the console's access policy (Host, Origin, token off loopback: the same
``decide`` as the API and the 3D page, via ``viser_guard.chain``), then the connection is
relayed to the SDK message for message. Foxglove's own web app (``FOXGLOVE_APP_ORIGINS``) is the one
foreign page allowed to connect: the bridge is read-only (the SDK server advertises no client
publish, parameters or services). A client that does not offer the subprotocol
``foxglove.sdk.v1`` gets HTTP 400, as from the SDK itself.

The SDK's own port (a free one, on 127.0.0.1) is not guarded: it is announced nowhere, but a
process on this machine that scans loopback ports can read the stream there.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from dataclasses import replace

from omniball.server.http.access_policy import Decision, Incoming, Reply
from omniball.server.http.viser_guard import chain
from omniball.server.startup_errors import port_in_use
from websockets.asyncio.client import ClientConnection, connect
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.typing import Subprotocol

SUBPROTOCOL = "foxglove.sdk.v1"
_SUBPROTOCOL = Subprotocol(SUBPROTOCOL)
#: Origins of Foxglove's web app, allowed beside the console's own pages.
FOXGLOVE_APP_ORIGINS = frozenset({"https://app.foxglove.dev"})
Policy = Callable[[Incoming], Decision]
#: The largest message a client may send (its subscribe/unsubscribe requests are small JSON);
#: what the SDK sends to it (a scene, a schema) is not limited.
CLIENT_MAX_BYTES = 1 << 20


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


async def _pump(src: ServerConnection | ClientConnection, dst: ServerConnection | ClientConnection) -> None:
    async for message in src:
        await dst.send(message)


class GuardedPort:
    """Listens on ``(host, port)`` (port 0: any free one) on a thread of its own and relays each
    admitted connection to the SDK's server on ``127.0.0.1:upstream_port``."""

    def __init__(self, policy: Policy, host: str, port: int, upstream_port: int) -> None:
        self._policy = foxglove_policy(policy)
        self._host, self._port = host, port
        self._upstream = f"ws://127.0.0.1:{upstream_port}"
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: Server | None = None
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
        self._server = await serve(
            self._relay,
            self._host,
            self._port,
            process_request=chain(self._policy, None),
            subprotocols=[_SUBPROTOCOL],
            compression=None,
            max_size=CLIENT_MAX_BYTES,
        )
        sock = next(iter(self._server.sockets))
        self.port = int(sock.getsockname()[1])

    async def _relay(self, client: ServerConnection) -> None:
        try:
            async with connect(
                self._upstream,
                subprotocols=[_SUBPROTOCOL],
                compression=None,
                max_size=None,
                open_timeout=5,
            ) as upstream:
                tasks = {
                    asyncio.create_task(_pump(client, upstream)),
                    asyncio.create_task(_pump(upstream, client)),
                }
                _done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                for t in pending:
                    t.cancel()
                for t in pending:
                    with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                        await t
        except (OSError, ConnectionClosed, InvalidHandshake, TimeoutError):
            pass  # either side went away: the other is closed with it

    def stop(self) -> None:
        loop, server = self._loop, self._server
        if loop is None or server is None or loop.is_closed():
            return

        async def close() -> None:
            server.close()
            await server.wait_closed()
            loop.stop()

        with contextlib.suppress(RuntimeError):
            asyncio.run_coroutine_threadsafe(close(), loop)
        if self._thread is not None:
            self._thread.join(5.0)
