"""One mapping from the service's, the planner's and the storage's exceptions to HTTP answers,
installed on the app as Starlette exception handlers, so a route just calls the service; plus
the 422 of a malformed request and the 405 with every method of the path in ``Allow``.

Every error body is JSON ``{"detail": ...}``: a string, or for 422 FastAPI's list of
``{"loc", "msg", "type"}`` whose ``loc`` names the field (``["body", "waypoints", 2]``)."""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from omniball.planner.errors import InvalidParameter
from omniball.server.console.calibrations import NoSuchJob
from omniball.server.console.runs import FieldRejected
from omniball.server.http.security import ACCESS_RESPONSES
from omniball.server.storage import NotFound, StorageError
from omniball.web.service import Busy, NotOwner, Rejected, ServiceError, UnknownLease
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match


class ErrorOut(BaseModel):
    """An error: ``detail`` says what was refused and why."""

    detail: str


class FieldError(BaseModel):
    """One refused field: ``loc`` its place (``["body", "waypoints", 2]``), ``msg`` the rule."""

    loc: list[str | int]
    msg: str
    type: str
    input: Any = None


class FieldErrorsOut(BaseModel):
    """A 422: every refused field."""

    detail: list[FieldError]


def _doc(description: str) -> dict[str, Any]:
    return {"description": description, "model": ErrorOut}


#: ``responses=`` of every route: the access policy's refusals (``omniball.server.http.security``), JSON.
ACCESS_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {**doc, "model": ErrorOut} for code, doc in ACCESS_RESPONSES.items()
}
#: ``responses=`` of a route with a JSON body.
BODY_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: _doc("the body is not valid JSON text (e.g. not UTF-8)"),
}
#: ``responses=`` of a route whose path names a stored record.
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: _doc("no record with that id")}


def field_detail(field: str, msg: str) -> list[dict[str, Any]]:
    """A 422 ``detail`` naming ``field`` (``waypoints[2].x_m`` → ``["body", "waypoints", "2", "x_m"]``)."""
    loc = ["body", *field.replace("]", "").replace("[", ".").split(".")] if field else ["body"]
    return [{"loc": loc, "msg": msg, "type": "value_error"}]


def _as_text(status: int) -> Callable[[Request, Exception], Awaitable[JSONResponse]]:
    async def answer(_request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=status)

    return answer


async def _as_field(_request: Request, exc: Exception) -> JSONResponse:
    """A 422 naming the refused field (none for a plain Rejected)."""
    field = exc.field if isinstance(exc, InvalidParameter | FieldRejected) else ""
    return JSONResponse({"detail": field_detail(field, str(exc))}, status_code=422)


#: Every refusal of the service, the planner and storage by class, and its answer. Starlette
#: answers an error by the handler of the nearest class in its MRO, so a subclass listed here
#: gets its own answer (UnknownLease is a NotOwner, NoSuchJob a Rejected).
REFUSALS: tuple[tuple[type[Exception], Callable[[Request, Exception], Awaitable[JSONResponse]]], ...] = (
    (UnknownLease, _as_text(403)),
    (NotOwner, _as_text(409)),
    (Busy, _as_text(409)),
    (NoSuchJob, _as_text(404)),
    (FieldRejected, _as_field),
    (Rejected, _as_field),
    (ServiceError, _as_text(400)),
    (InvalidParameter, _as_field),
    (NotFound, _as_text(404)),
    (StorageError, _as_text(409)),  # Conflict, DatabaseInUse, a failed write
)


async def _validation_error(_request: Request, exc: Exception) -> JSONResponse:
    # The default handler echoes the input, which may hold NaN (not JSON) or a lone surrogate
    # (not UTF-8): name the field, the rule and a printable value instead.
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []
    detail = [
        {
            "loc": [_text(part) if isinstance(part, str) else part for part in e.get("loc", ())],
            "msg": _text(str(e.get("msg", ""))),
            "type": _text(str(e.get("type", ""))),
            "input": printable(e.get("input")),
        }
        for e in errors
    ]
    return JSONResponse({"detail": detail}, status_code=422)


#: The methods a 405's ``Allow`` may list.
_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


async def _method_not_allowed(request: Request, exc: Exception) -> JSONResponse:
    # Starlette's 405 lists the methods of the first route on the path only; a path served
    # by several routes (GET and POST /api/paths) allows all of theirs. Asked per method, as
    # included routers do not expose their routes' methods.
    routes = request.app.router.routes
    allowed = [
        m for m in _METHODS if any(r.matches({**request.scope, "method": m})[0] is Match.FULL for r in routes)
    ]
    headers = {"Allow": ", ".join(allowed)} if allowed else None
    detail = exc.detail if isinstance(exc, StarletteHTTPException) else "Method Not Allowed"
    return JSONResponse({"detail": detail}, status_code=405, headers=headers)


def _text(value: str) -> str:
    """``value`` encodable as UTF-8: a lone surrogate becomes its escape (``\\ud800``)."""
    return value.encode("utf-8", "backslashreplace").decode("utf-8")


def printable(value: object) -> object:
    """A JSON-safe, short form of a refused input."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, str):
        return _text(value[:200])
    if isinstance(value, int | float | bool) or value is None:
        return value
    text = _text(repr(value))
    return text if len(text) <= 200 else text[:200] + "…"


def install_error_handlers(app: FastAPI) -> None:
    """Answer every refusal of the service layer and every malformed request as documented."""
    for exc_class, answer in REFUSALS:
        app.add_exception_handler(exc_class, answer)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(405, _method_not_allowed)
