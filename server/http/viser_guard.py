"""The access policy on the 3D page's port: a narrow adapter, pinned to viser 1.1.1.

viser has no public hook for its HTTP requests or its websocket handshake. Its background
thread (``viser/infra/_infra.py``, ``_background_worker``) calls
``websockets.asyncio.server.serve(ws_handler, ..., process_request=viser_http_server)``, and
``process_request`` runs for every HTTP request *and* every websocket upgrade on that port.
:func:`guarded_start` replaces ``websockets.asyncio.server.serve`` only while the page's
``ViserServer`` is being built (construction blocks until the port is bound), and only for
viser's own handler puts :meth:`AccessPolicy.decide` in front of viser's ``process_request``.
If viser is not the pinned version, or the wrapper was not called, the page does not start.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from typing import Any

from omniball.server.http.access_policy import Decision, Incoming, Reply

PINNED_VISER = "1.1.1"
#: The handler viser passes to ``serve``: a closure in ``_background_worker``.
_HANDLER_MODULE = "viser.infra._infra"
_HANDLER_QUALNAME_END = "._background_worker.<locals>.ws_handler"

Policy = Callable[[Incoming], Decision]


class ViserGuardError(RuntimeError):
    """The access check cannot be put in front of viser; the page must not start."""


class GuardState:
    """How many viser servers got the policy installed during the guarded start."""

    def __init__(self) -> None:
        self.installed = 0
        self._lock = threading.Lock()

    def mark(self) -> None:
        with self._lock:
            self.installed += 1


def check_pinned_viser() -> None:
    """Raise :class:`ViserGuardError` unless the installed viser is the one the adapter knows."""
    import viser
    import websockets.asyncio.server as wss
    from viser.infra import _infra

    if viser.__version__ != PINNED_VISER:
        raise ViserGuardError(
            f"viser {viser.__version__} is installed; the page's access check is written for "
            f"viser {PINNED_VISER} (server/http/viser_guard.py)"
        )
    if getattr(_infra, "websockets", None) is None or not hasattr(wss, "serve"):
        raise ViserGuardError(
            "viser no longer serves through websockets.asyncio.server; cannot guard the page"
        )


def is_viser_handler(handler: object) -> bool:
    return getattr(handler, "__module__", None) == _HANDLER_MODULE and str(
        getattr(handler, "__qualname__", "")
    ).endswith(_HANDLER_QUALNAME_END)


@contextlib.contextmanager
def _wrapped_serve(policy: Policy, state: GuardState) -> Iterator[None]:
    import websockets.asyncio.server as wss

    original = wss.serve

    def serve(handler: Any, *args: Any, **kwargs: Any) -> Any:
        if is_viser_handler(handler):
            kwargs["process_request"] = chain(policy, kwargs.get("process_request"))
            state.mark()
        return original(handler, *args, **kwargs)

    wss.serve = serve  # type: ignore[misc,assignment]
    try:
        yield
    finally:
        wss.serve = original  # type: ignore[misc]


def guarded_start(start: Callable[[], None], policy: Policy) -> None:
    """Run ``start`` (which builds the page's ``ViserServer``) with the policy on its port.
    Raises :class:`ViserGuardError` when viser is not the pinned version (before anything
    listens) or when the policy did not get installed (``start`` has then run: the caller
    stops the page)."""
    check_pinned_viser()
    state = GuardState()
    with _wrapped_serve(policy, state):
        start()
    if state.installed < 1:
        raise ViserGuardError(
            "the access check did not get installed on the viser port (viser changed?); not serving the page"
        )


def chain(policy: Policy, inner: Callable[..., Any] | None) -> Callable[..., Any]:
    """``process_request`` for websockets: the policy, then viser's own handler."""

    def process_request(connection: Any, request: Any) -> Any:
        decision = policy(incoming_from_websockets(connection, request))
        if isinstance(decision, Reply):
            return _response(decision)
        return inner(connection, request) if inner is not None else None

    return process_request


def incoming_from_websockets(connection: Any, request: Any) -> Incoming:
    """The policy's view of a ``websockets`` request (always a GET: websockets parses no other)."""
    headers: dict[str, str] = {}
    for name in {k.lower() for k in request.headers}:
        sep = "; " if name == "cookie" else ", "
        headers[name] = sep.join(request.headers.get_all(name))
    path, _, query = str(request.path).partition("?")
    local = connection.local_address or ("", 0)
    return Incoming(
        method="GET",
        path=path or "/",
        query=query,
        headers=headers,
        websocket=headers.get("upgrade", "").lower() == "websocket",
        local_host=str(local[0]),
        local_port=int(local[1]),
    )


def _response(reply: Reply) -> Any:
    import http

    from websockets.datastructures import Headers
    from websockets.http11 import Response

    body, ctype = reply.payload()
    headers = Headers()
    for k, v in reply.headers:
        headers[k] = v
    if body or reply.status not in (204, 303):
        headers["Content-Type"] = ctype
    headers["Content-Length"] = str(len(body))
    headers["Connection"] = "close"
    try:
        phrase = http.HTTPStatus(reply.status).phrase
    except ValueError:
        phrase = "Refused"
    return Response(reply.status, phrase, headers, body)
