"""HTTP surface of the Table I calibration loop: start a job, poll its progress, then accept
(activate) or reject the parameter set it produced.

Calibration runs the experiments on the simulated robot's virtual clock or, with
``"executor": "live"`` (the default on ``--robot serial``), on the console's robot in real
time (``omniball.server.calibration.jobs``); sessions and runs are stored in the console's database.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Path, Request
from omniball.server.console.service import ConsoleService
from omniball.server.http.control_routes import LEASE_RESPONSES, Lease
from omniball.server.http.errors import BODY_RESPONSES, ErrorOut
from omniball.server.http.models import CalibrationIn, RecordId

calibration_router = APIRouter(prefix="/api/calibrations")


def _svc(request: Request) -> ConsoleService:
    svc: ConsoleService = request.app.state.service
    return svc


#: A calibration job's id (jobs are numbered from 1 in each server process).
JobId = RecordId
NO_JOB: dict[int | str, dict[str, Any]] = {404: {"description": "no such calibration job", "model": ErrorOut}}
#: 409: a job cannot start or be decided now (the detail says why), or another client holds control.
REFUSED: dict[int | str, dict[str, Any]] = {
    409: {"description": "another client holds control; a calibration or a run is in progress; "
          "live without a measured pose; or the job cannot be decided", "model": ErrorOut},
}  # fmt: skip


@calibration_router.post("", status_code=202, responses={**LEASE_RESPONSES, **BODY_RESPONSES, **REFUSED})
def start_calibration(
    request: Request, client: Lease, body: Annotated[CalibrationIn | None, Body()] = None
) -> dict[str, Any]:
    """Start the loop (202: it runs on; poll ``GET /api/calibrations/{id}``). Every key of the
    body is optional; no body: the defaults."""
    svc = _svc(request)
    given = body.model_dump(exclude_none=True) if body is not None else {}
    return svc.calibration_job(svc.start_calibration(given, client))


@calibration_router.get("/{job_id}", responses=NO_JOB)
def get_calibration(job_id: JobId, request: Request) -> dict[str, Any]:
    """Progress (iteration, stage, runs done, residual, limits) and, when done, the diff."""
    return _svc(request).calibration_job(job_id)


@calibration_router.post("/{job_id}/cancel", responses={**LEASE_RESPONSES, **NO_JOB})
def cancel_calibration(job_id: JobId, request: Request, client: Lease) -> dict[str, Any]:
    svc = _svc(request)
    svc.cancel_calibration(job_id, client)
    return svc.calibration_job(job_id)


@calibration_router.post("/{job_id}/{decision}", responses={**LEASE_RESPONSES, **NO_JOB, **REFUSED})
def decide_calibration(
    job_id: JobId,
    decision: Annotated[Literal["accept", "reject"], Path(description="accept or reject")],
    request: Request,
    client: Lease,
) -> dict[str, Any]:
    """``accept`` activates the new parameter set; ``reject`` leaves it inactive."""
    svc = _svc(request)
    svc.decide_calibration(job_id, decision == "accept", client)
    return svc.calibration_job(job_id)
