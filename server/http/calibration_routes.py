"""HTTP surface of the Table I calibration loop: start a job, poll its progress, then accept
(activate) or reject the parameter set it produced.

Calibration runs the experiments on the simulated robot's virtual clock or, with
``"executor": "live"`` (the default on ``--robot serial``), on the console's robot in real
time (``omniball.server.calibration.jobs``); sessions and runs are stored in the console's database.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, HTTPException, Path, Request
from omniball.planner.errors import InvalidParameter
from omniball.server.calibration.jobs import CalibrationJob, CalibrationJobs, CalibrationRefused
from omniball.server.console.service import ConsoleService
from omniball.server.http.control_routes import LEASE_RESPONSES, Lease
from omniball.server.http.errors import BODY_RESPONSES, ErrorOut
from omniball.server.http.models import CalibrationIn, RecordId
from omniball.web.service import ServiceError

calibration_router = APIRouter(prefix="/api/calibrations")


def _jobs(request: Request) -> CalibrationJobs:
    svc: ConsoleService = request.app.state.service
    return svc.calibrations


#: A calibration job's id (jobs are numbered from 1 in each server process).
JobId = RecordId
NO_JOB: dict[int | str, dict[str, Any]] = {404: {"description": "no such calibration job", "model": ErrorOut}}
#: 409: a job cannot start or be decided now (the detail says why), or another client holds control.
REFUSED: dict[int | str, dict[str, Any]] = {
    409: {"description": "another client holds control; a calibration or a run is in progress; "
          "live without a measured pose; or the job cannot be decided", "model": ErrorOut},
}  # fmt: skip


def _owner(request: Request, client: str) -> ConsoleService:
    svc: ConsoleService = request.app.state.service
    svc._require_owner(client)  # NotOwner: 409 (server.http.errors)
    return svc


def _get(request: Request, job_id: int) -> CalibrationJob:
    job = _jobs(request).get(job_id)
    if job is None:
        raise HTTPException(404, detail=f"calibration job {job_id} not found")
    return job


@calibration_router.post("", status_code=202, responses={**LEASE_RESPONSES, **BODY_RESPONSES, **REFUSED})
def start_calibration(
    request: Request, client: Lease, body: Annotated[CalibrationIn | None, Body()] = None
) -> dict[str, Any]:
    """Start the loop (202: it runs on; poll ``GET /api/calibrations/{id}``). Every key of the
    body is optional; no body: the defaults."""
    svc = _owner(request, client)
    given = body.model_dump(exclude_none=True) if body is not None else {}
    try:
        job = svc.calibrations.start(svc.settings, svc.db, svc.host, given, svc.live_executor_factory(client))
        return job.to_json()
    except CalibrationRefused as exc:
        raise HTTPException(exc.status, detail=exc.detail) from None


@calibration_router.get("/{job_id}", responses=NO_JOB)
def get_calibration(job_id: JobId, request: Request) -> dict[str, Any]:
    """Progress (iteration, stage, runs done, residual, limits) and, when done, the diff."""
    return _get(request, job_id).to_json()


@calibration_router.post("/{job_id}/cancel", responses={**LEASE_RESPONSES, **NO_JOB})
def cancel_calibration(job_id: JobId, request: Request, client: Lease) -> dict[str, Any]:
    _owner(request, client)
    job = _get(request, job_id)
    job.cancel.set()
    return job.to_json()


@calibration_router.post("/{job_id}/{decision}", responses={**LEASE_RESPONSES, **NO_JOB, **REFUSED})
def decide_calibration(
    job_id: JobId,
    decision: Annotated[Literal["accept", "reject"], Path(description="accept or reject")],
    request: Request,
    client: Lease,
) -> dict[str, Any]:
    """``accept`` activates the new parameter set; ``reject`` leaves it inactive."""
    svc = _owner(request, client)
    job = _get(request, job_id)
    try:
        svc.decide_calibration(job_id, decision == "accept", client)
    except (ServiceError, InvalidParameter) as exc:
        raise HTTPException(409, detail=str(exc)) from None
    return job.to_json()
