"""URLs the browser can reach: the API's URLs re-pointed at the host name the browser used.

The service knows the API by the address it bound (``http://127.0.0.1:8000`` on loopback, and
also when bound to ``0.0.0.0``); a browser on another machine reached the page as, say,
``http://robot-lab.local:8080`` and must reach the API on that same host. Both ports are on one
machine, so only the host name changes; the scheme, port, path and query stay.
"""

from __future__ import annotations

from urllib.parse import urlsplit, urlunsplit

import viser


def host_from_header(host_header: str | None) -> str | None:
    """The host name of an HTTP ``Host`` header (``name``, ``name:port``, ``[v6]:port``), or None."""
    if not host_header:
        return None
    value = host_header.strip()
    if value.startswith("["):
        end = value.find("]")
        return value[1:end] if end > 1 else None
    name = value.rsplit(":", 1)[0] if value.count(":") == 1 else value
    return name or None


def as_seen_by(url: str, browser_host: str | None) -> str:
    """``url`` with its host name replaced by ``browser_host`` (unchanged when that is None)."""
    if not browser_host:
        return url
    parts = urlsplit(url)
    if parts.hostname is None:
        return url
    host = f"[{browser_host}]" if ":" in browser_host else browser_host
    netloc = f"{host}:{parts.port}" if parts.port is not None else host
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def remote_address(client: viser.ClientHandle) -> str | None:
    """The browser's IP address from viser's websocket connection (private in viser 1.1.1;
    None if it is not exposed, e.g. behind a proxy that hides it)."""
    try:
        conns = client._viser_server._websock_server._live_connections
        addr = conns[client.client_id].remote_address
    except (AttributeError, KeyError, TypeError):
        return None
    return str(addr[0]) if isinstance(addr, tuple) and addr else None


def browser_host(client: viser.ClientHandle) -> str | None:
    """The host name the browser reached the page by (its ``Host`` header; private in viser
    1.1.1; None if not exposed), so API URLs given to it point at the same machine."""
    try:
        conns = client._viser_server._websock_server._live_connections
        request = conns[client.client_id].request
        header = request.headers.get("Host") if request is not None else None
    except (AttributeError, KeyError, TypeError):
        return None
    return host_from_header(header if isinstance(header, str) else None)
