"""HTTP routes of the console (OpenAPI at /docs). State-changing routes need the control lease
(header ``X-Control-Lease``, issued by ``POST /api/control``, see ``omniball.server.http.control_routes``);
e-stop never does."""

from __future__ import annotations

import math
import time
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import PlainTextResponse
from omniball.planner.errors import InvalidParameter
from omniball.planner.params import MotionParams
from omniball.planner.plan import WaypointMode
from omniball.planner.waypoints import Waypoint
from omniball.server.console.service import ConsoleService
from omniball.server.export import columns_dict
from omniball.server.http.control_routes import LEASE_RESPONSES, Lease, LeaseHeader, caller, control_router
from omniball.server.http.errors import BODY_RESPONSES, NOT_FOUND, ErrorOut, FieldErrorsOut
from omniball.server.http.models import (
    ParamSetIn,
    ParamsIn,
    PathIn,
    PlanRequest,
    RecordId,
    RunRequest,
    WaypointIn,
)
from omniball.server.http.schemas import (
    EXPORT_CONTENT,
    ClearedOut,
    EstopOut,
    EventOut,
    ParamSetOut,
    PathOut,
    PlanOut,
    RunOut,
    RunStarted,
    SamplesOut,
    StatusOut,
)
from omniball.server.plan_json import plan_summary

router = APIRouter(prefix="/api")


def _svc(request: Request) -> ConsoleService:
    svc: ConsoleService = request.app.state.service
    return svc


def _waypoints(items: list[WaypointIn]) -> list[Waypoint]:
    return [Waypoint(w.x_m, w.y_m, math.radians(w.heading_deg)) for w in items]


def _params(p: ParamsIn) -> MotionParams:
    try:
        return MotionParams.from_json(p.model_dump())
    except InvalidParameter as exc:
        raise InvalidParameter(f"params.{exc.field}", exc.value, exc.rule) from None


def _pose(p: Any) -> dict[str, float] | None:
    if p is None:
        return None
    return {"x_m": p.x_m, "y_m": p.y_m, "heading_deg": math.degrees(p.heading_rad)}


def status_dict(svc: ConsoleService) -> dict[str, Any]:
    st = svc.status()
    return {
        "applied_duty": svc.applied_duty(),
        "link": st.link,
        "controller_state": st.controller,
        "mode": st.mode,
        "estopped": st.estopped,
        "pose": _pose(st.pose),
        "duty": list(st.duty),
        "active_run": None
        if st.run is None
        else {
            "id": st.run.run_id,
            "kind": st.run.kind,
            "elapsed_s": st.run.elapsed_s,
            "planned_s": st.run.planned_s,
            "planned_pose": _pose(st.run.planned_pose),
        },
        "owner": st.owner,
        "owner_since_s": st.owner_since_s,
        "link_stats": {
            "rtt_ms": st.rtt_ms,
            "crc_errors": st.crc_errors,
            "frames_sent": st.frames_sent,
            "frames_received": st.frames_received,
        },
        "last_run_id": st.last_run_id,
        "message": st.message,
    }


@router.get("/status", response_model=StatusOut)
async def get_status(request: Request) -> Response:
    """Link, controller state, mode, pose, active run and owner."""
    # The hottest route (pages and tools poll it): a read of cached values, so it runs on the
    # event loop rather than a worker thread, and skips re-validating its own dict against
    # StatusOut (the contract test checks the shape). A third less CPU per request, which
    # keeps the e-stop's turn in the queue short when many clients poll.
    return Response(orjson.dumps(status_dict(_svc(request))), media_type="application/json")


#: 422s of a plan beyond what this console's robot may do (``detail[0].loc`` names the field).
PLAN_REFUSALS: dict[int | str, dict[str, Any]] = {
    422: {"description": "a waypoint (loc body.waypoints.i) or a sample of the path (body.waypoints) "
          "outside the arena less the robot's radius, a plan longer than max_run_duration_s "
          "(body.duration_s) or one needing more than max_plan_samples samples (body.dt_s); "
          "or a malformed body", "model": FieldErrorsOut},
}  # fmt: skip


@router.post("/plan", responses={200: {"model": PlanOut}, **BODY_RESPONSES, **PLAN_REFUSALS})
def post_plan(body: PlanRequest, request: Request) -> Response:
    """Plan waypoints; returns the segment table of ``omniball plan --json`` plus sampled arrays."""
    svc = _svc(request)
    params = _params(body.params) if body.params else None
    plan = svc.plan(
        _waypoints(body.waypoints), WaypointMode(body.mode), params=params, dt_s=body.dt_ms / 1000.0
    )
    out: dict[str, Any] = plan_summary(plan)
    if body.samples:
        out["arrays"] = {
            "t_s": plan.samples.t_s,
            "x_m": plan.samples.x_m,
            "y_m": plan.samples.y_m,
            "heading_deg": plan.samples.heading_rad * (180.0 / math.pi),
            "vx_m_s": plan.samples.vx_m_s,
            "vy_m_s": plan.samples.vy_m_s,
            "wz_deg_s": plan.samples.wz_rad_s * (180.0 / math.pi),
            "duty": plan.samples.duty,
            "saturated": plan.samples.saturated,
        }
    return Response(orjson.dumps(out, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")


# -- paths --------------------------------------------------------------------------------------


def _path_out(p: Any) -> dict[str, Any]:
    return {
        "id": p.path_id,
        "version": p.version,
        "name": p.name,
        "waypoints": p.waypoints,
        "created_at": p.created_at,
    }


#: 409 of a stored path that runs still refer to, or of another client holding control.
PATH_IN_USE: dict[int | str, dict[str, Any]] = {
    409: {"description": "another client holds control, or the path cannot be deleted", "model": ErrorOut},
}


#: The header of a 201: where the new record is.
CREATED = {"Location": {"description": "the new record's URL", "schema": {"type": "string"}}}


@router.get("/paths", response_model=list[PathOut])
def list_paths(request: Request) -> list[dict[str, Any]]:
    return [_path_out(p) for p in _svc(request).path_records()]


@router.post(
    "/paths",
    status_code=201,
    response_model=PathOut,
    responses={201: {"headers": CREATED}, **LEASE_RESPONSES, **BODY_RESPONSES},
)
def create_path(body: PathIn, request: Request, response: Response, client: Lease) -> dict[str, Any]:
    svc = _svc(request)
    info = svc.save_path(body.name, _waypoints(body.waypoints), client)
    response.headers["Location"] = f"/api/paths/{info.path_id}"
    return _path_out(svc.path_record(info.path_id))


@router.get("/paths/{path_id}", response_model=PathOut, responses=NOT_FOUND)
def get_path(path_id: RecordId, request: Request) -> dict[str, Any]:
    """The latest version; 404 once the path is deleted (its runs keep their copy)."""
    return _path_out(_svc(request).path_record(path_id))


@router.put(
    "/paths/{path_id}", response_model=PathOut, responses={**LEASE_RESPONSES, **NOT_FOUND, **BODY_RESPONSES}
)
def put_path(path_id: RecordId, body: PathIn, request: Request, client: Lease) -> dict[str, Any]:
    svc = _svc(request)
    svc.path_record(path_id)  # 404 before the lease's 409
    info = svc.save_path(body.name, _waypoints(body.waypoints), client, path_id=path_id)
    return _path_out(svc.path_record(info.path_id))


@router.delete(
    "/paths/{path_id}", status_code=204, responses={**LEASE_RESPONSES, **NOT_FOUND, **PATH_IN_USE}
)
def delete_path(path_id: RecordId, request: Request, client: Lease) -> Response:
    _svc(request).delete_path(path_id, client)
    return Response(status_code=204)


# -- parameter sets -----------------------------------------------------------------------------


def _ps_out(p: Any) -> dict[str, Any]:
    return {
        "id": p.id,
        "name": p.name,
        "params": p.params,
        "provenance": p.provenance.value,
        "calibration_id": p.calibration_id,
        "parent_id": p.parent_id,
        "created_at": p.created_at,
        "active": p.active,
    }


@router.get("/params", response_model=list[ParamSetOut])
def list_params(request: Request) -> list[dict[str, Any]]:
    return [_ps_out(p) for p in _svc(request).param_set_records()]


@router.post(
    "/params", status_code=201, response_model=ParamSetOut, responses={**LEASE_RESPONSES, **BODY_RESPONSES}
)
def create_params(body: ParamSetIn, request: Request, client: Lease) -> dict[str, Any]:
    """Store a new immutable version (never an overwrite); optionally activate it."""
    svc = _svc(request)
    params = _params(body.params)
    info = svc.save_params(params, body.name, client)
    if body.activate:
        svc.activate_params(info.param_set_id, client)
    return _ps_out(svc.param_set_record(info.param_set_id))


@router.post(
    "/params/{param_set_id}/activate",
    response_model=ParamSetOut,
    responses={**LEASE_RESPONSES, **NOT_FOUND},
)
def activate_params(param_set_id: RecordId, request: Request, client: Lease) -> dict[str, Any]:
    svc = _svc(request)
    svc.param_set_record(param_set_id)  # 404 before the lease's 409
    svc.activate_params(param_set_id, client)
    return _ps_out(svc.param_set_record(param_set_id))


# -- runs ---------------------------------------------------------------------------------------


def _run_out(r: Any) -> dict[str, Any]:
    return {
        "id": r.id,
        "kind": r.kind.value,
        "status": r.status.value,
        "started_at": r.started_at,
        "ended_at": r.ended_at,
        "path_id": r.path_id,
        "path_version": r.path_version,
        "param_set_id": r.param_set_id,
        "geometry_id": r.geometry_id,
        "metrics": r.metrics,
        "meta": r.meta,
    }


@router.post(
    "/runs",
    status_code=201,
    response_model=RunStarted,
    responses={201: {"headers": CREATED}, **LEASE_RESPONSES, **NOT_FOUND, **BODY_RESPONSES, **PLAN_REFUSALS},
)
def create_run(body: RunRequest, request: Request, response: Response, client: Lease) -> dict[str, Any]:
    """Start a run from ``waypoints`` or a stored ``path_id``, open loop (the paper's way) or
    ``closed_loop`` on the measured pose; 409 while another is running, 404 for an unknown
    or deleted ``path_id``."""
    svc = _svc(request)
    if body.path_id is not None:
        svc.path_record(body.path_id)  # 404 for an unknown or deleted path
    rid = svc.start_run(
        _waypoints(body.waypoints) if body.waypoints else [],
        WaypointMode(body.mode),
        client,
        path_id=body.path_id,
        closed_loop=body.closed_loop,
    )
    response.headers["Location"] = f"/api/runs/{rid}"
    return {"id": rid, "status": "running"}


@router.get("/runs", response_model=list[RunOut])
def list_runs(
    request: Request,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    kind: Annotated[str | None, Query(pattern="^(plan|jog|calibration|experiment)$")] = None,
) -> list[dict[str, Any]]:
    return [_run_out(r) for r in _svc(request).run_records(limit, kind)]


@router.get("/runs/{run_id}", response_model=RunOut, responses=NOT_FOUND)
def get_run(run_id: RecordId, request: Request) -> dict[str, Any]:
    return _run_out(_svc(request).run_record(run_id))


@router.get("/runs/{run_id}/samples", responses={200: {"model": SamplesOut}, **NOT_FOUND})
def get_samples(run_id: RecordId, request: Request) -> Response:
    """Stored samples, column-major; NaN (no measurement) is null."""
    table = _svc(request).samples(run_id)
    return Response(orjson.dumps(columns_dict(table)), media_type="application/json")


#: 409 of an abort: the run has ended, or another client holds control.
NOT_IN_PROGRESS: dict[int | str, dict[str, Any]] = {
    409: {"description": "the run is not in progress, or another client holds control", "model": ErrorOut},
}


@router.post("/runs/{run_id}/abort", responses={**NOT_FOUND, **LEASE_RESPONSES, **NOT_IN_PROGRESS})
def abort_run(run_id: RecordId, request: Request, client: Lease) -> RunStarted:
    _svc(request).abort_run(client, run_id)
    return RunStarted(id=run_id, status="aborting")


@router.get(
    "/runs/{run_id}/export",
    response_class=Response,
    responses={**EXPORT_CONTENT, **NOT_FOUND},
)
def export_run(
    run_id: RecordId, request: Request, format: Annotated[str, Query(pattern="^(csv|mcap)$")] = "csv"
) -> Response:
    """CSV, or MCAP on Foxglove's well-known schemas (``/tf``, ``/pose/*``, ``/scene``; the
    console's own channels as JSON with schemas) and the run's records as metadata."""
    data = _svc(request).export_run(run_id, format)
    name = f"omniball-run-{run_id}.{format}"
    headers = {"Content-Disposition": f'attachment; filename="{name}"'}
    if isinstance(data, str):
        return PlainTextResponse(data, media_type="text/csv", headers=headers)
    return Response(data, media_type="application/octet-stream", headers=headers)


# -- e-stop and control -------------------------------------------------------------------------


@router.post("/estop")
async def estop(request: Request, lease: LeaseHeader = None) -> EstopOut:
    """Zero duty and latched ESTOP to the controller; allowed for every client, with or
    without a lease (header ``X-Control-Lease`` only names who pressed it in the log).
    ``answered_ms``: the time this handler took, under the 100 ms the e-stop promises whatever
    else has failed (``ConsoleService.estop``). Async on purpose: served on the event loop, never
    queued behind the thread pool's other requests; it blocks the loop 50 ms at most."""
    t0 = time.monotonic()
    _svc(request).estop(caller(request, lease))
    return EstopOut(estopped=True, answered_ms=(time.monotonic() - t0) * 1e3)


@router.post("/estop/clear", responses=LEASE_RESPONSES)
def estop_clear(request: Request, client: Lease) -> ClearedOut:
    _svc(request).clear_estop(client)
    return ClearedOut(estopped=False)


@router.get("/events", response_model=list[EventOut])
def list_events(request: Request, limit: Annotated[int, Query(ge=1, le=10000)] = 200) -> list[dict[str, Any]]:
    return [
        {"id": e.id, "t": e.t, "kind": e.kind.value, "run_id": e.run_id, "detail": e.detail}
        for e in _svc(request).event_records(limit)
    ]


router.include_router(control_router)
