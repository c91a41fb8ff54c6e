"""The control lease over HTTP: ``POST /api/control`` issues a session secret and acquires the
lease, ``DELETE /api/control`` releases it, and :data:`Lease` is the dependency every
state-changing route declares.

The secret travels in header ``X-Control-Lease``. It is issued by the server, never chosen by
the client, and is never shown in status, events or run records (those carry the readable
``ClientInfo`` label: ``API client curl/8.5 (127.0.0.1)``).
"""

from __future__ import annotations

import re
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, HTTPException, Request, Response, Security
from fastapi.security import APIKeyHeader
from omniball.server.console.service import ConsoleService
from omniball.server.http.errors import BODY_RESPONSES, ErrorOut
from omniball.server.http.models import TakeControl
from omniball.server.http.schemas import LeaseOut
from omniball.web.service import ClientInfo, ClientKind, NotOwner, OwnerInfo

LEASE_HEADER = "X-Control-Lease"
NO_LEASE = (
    f"this request needs header {LEASE_HEADER} with a lease that holds control: "
    f'get one with POST /api/control (body {{"name"?: str, "takeover"?: bool}})'
)
#: OpenAPI documentation of the lease refusals, for ``responses=`` on each route.
LEASE_RESPONSES: dict[int | str, dict[str, Any]] = {
    403: {"description": f"missing or unknown {LEASE_HEADER} (the detail says how to get one), "
          "or a cross-site Origin",
          "model": ErrorOut},
    409: {"description": "another client holds control: 'control is held by X since T' or "
          "'control was taken by X at T' (or the robot is busy)", "model": ErrorOut},
}
_UNSAFE = re.compile(r"[^A-Za-z0-9 ._/()+;:,@-]")

#: The lease of a route open to everyone (e-stop, taking control): optional, any text (an
#: unknown one names no session).
LeaseHeader = Annotated[str | None, Header(alias=LEASE_HEADER)]
#: The lease of a state-changing route, as an OpenAPI security scheme (Authorize in /docs).
_LEASE_SCHEME = APIKeyHeader(
    name=LEASE_HEADER,
    scheme_name="ControlLease",
    description="the session secret from POST /api/control",
    auto_error=False,
)
#: Included by ``omniball.server.http.routes.router`` (prefix ``/api``).
control_router = APIRouter()


def _svc(request: Request) -> ConsoleService:
    svc: ConsoleService = request.app.state.service
    return svc


def api_client_info(request: Request, name: str | None = None) -> ClientInfo:
    """The readable identity of an API client: its own ``name``, else its User-Agent."""
    agent = _UNSAFE.sub("", request.headers.get("user-agent", ""))[:64].strip()
    address = request.client.host if request.client is not None else None
    return ClientInfo(name or agent or "without a name", ClientKind.API, address)


def require_lease(request: Request, lease: Annotated[str | None, Security(_LEASE_SCHEME)] = None) -> str:
    """The caller's session secret; 403 when the header is missing or names no session."""
    if not lease or not _svc(request).has_session(lease):
        raise HTTPException(403, detail=NO_LEASE)
    return lease


#: Declare ``client: Lease`` on a state-changing route; pass it on as the service's ``client``.
Lease = Annotated[str, Depends(require_lease)]


def caller(request: Request, lease: str | None) -> str:
    """For routes open to everyone (e-stop): the session if the header names one, else the
    caller's readable identity (logged with the event)."""
    if lease and _svc(request).has_session(lease):
        return lease
    return api_client_info(request).label


def owner_json(owner: OwnerInfo | None) -> dict[str, Any] | None:
    if owner is None:
        return None
    c = owner.client
    return {
        "label": c.label,
        "name": c.name,
        "kind": c.kind.value,
        "address": c.address,
        "since_s": owner.since_s,
    }


@control_router.post(
    "/control",
    response_model=LeaseOut,
    responses={
        **BODY_RESPONSES,
        403: {"description": f"{LEASE_HEADER} names no open session", "model": ErrorOut},
        409: {"description": "another client holds control and takeover is not true "
              "('control is held by X since T')", "model": ErrorOut},
    },
)
def take_control(body: TakeControl, request: Request, lease: LeaseHeader = None) -> dict[str, Any]:
    """Acquire the control lease: ``{"lease": secret, "owner": {...}}``. Without header
    ``X-Control-Lease`` a new session is issued (named ``name`` or by the User-Agent); with
    it, that session is reused. ``takeover: true`` takes control from another holder (the
    confirmation; logged with who took from whom); otherwise that is a 409."""
    svc = _svc(request)
    fresh = not lease
    if not lease:
        lease = svc.open_session(api_client_info(request, body.name))
    elif not svc.has_session(lease):
        raise HTTPException(403, detail=f"unknown {LEASE_HEADER}: POST /api/control without it for a new one")
    try:
        if body.takeover:
            svc.take_control(lease)
        else:
            svc.require_owner(lease)
    except NotOwner as exc:
        if fresh:
            svc.close_session(lease)
        raise HTTPException(409, detail=f'{exc}; send {{"takeover": true}} to take it over') from None
    return {"lease": lease, "owner": owner_json(svc.owner())}


@control_router.delete("/control", status_code=204, responses={403: LEASE_RESPONSES[403]})
def release_control(request: Request, client: Lease) -> Response:
    """Release the control lease and close this session: its secret is refused afterwards."""
    _svc(request).close_session(client)
    return Response(status_code=204)
