"""HTTP surface of the Table I calibration loop: start a job, poll its progress, then accept
(activate) or reject the parameter set it produced.

Calibration runs the experiments on the simulated robot's virtual clock or, with
``"executor": "live"`` (the default on ``--robot serial``), on the console's robot in real
time (``server.calibration_jobs``); sessions and runs are stored in the console's database.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, HTTPException, Request

from planner.errors import InvalidParameter
from server.api import service_errors
from server.api_control import LEASE_RESPONSES, Lease
from server.calibration_jobs import CalibrationJob, CalibrationJobs, CalibrationRefused
from server.service import ConsoleService
from web.service import ServiceError

calibration_router = APIRouter(prefix="/api/calibrations")


def _jobs(request: Request) -> CalibrationJobs:
    svc: ConsoleService = request.app.state.service
    return svc.calibrations


def _owner(request: Request, client: str) -> ConsoleService:
    svc: ConsoleService = request.app.state.service
    try:
        svc._require_owner(client)
    except ServiceError as exc:
        raise service_errors(exc) from None
    return svc


def _get(request: Request, job_id: int) -> CalibrationJob:
    job = _jobs(request).get(job_id)
    if job is None:
        raise HTTPException(404, detail=f"calibration job {job_id} not found")
    return job


@calibration_router.post("", status_code=202, responses=LEASE_RESPONSES)
def start_calibration(
    request: Request,
    client: Lease,
    body: Annotated[dict[str, Any], Body()] = {},  # noqa: B006 - FastAPI copies it
) -> dict[str, Any]:
    """Start the loop. Body keys (all optional): ``executor`` (``virtual`` | ``live``),
    ``experiments``, ``repeat``, ``probe_repeat``, ``max_iterations``, ``threshold_cm``,
    ``threshold_deg``, ``seed``, ``geometry``, ``name``."""
    svc = _owner(request, client)
    try:
        job = svc.calibrations.start(svc.settings, svc.db, svc.host, body, svc.live_executor_factory(client))
        return job.to_json()
    except CalibrationRefused as exc:
        raise HTTPException(exc.status, detail=exc.detail) from None


@calibration_router.get("/{job_id}")
def get_calibration(job_id: int, request: Request) -> dict[str, Any]:
    """Progress (iteration, stage, runs done, residual, limits) and, when done, the diff."""
    return _get(request, job_id).to_json()


@calibration_router.post("/{job_id}/cancel", responses=LEASE_RESPONSES)
def cancel_calibration(job_id: int, request: Request, client: Lease) -> dict[str, Any]:
    _owner(request, client)
    job = _get(request, job_id)
    job.cancel.set()
    return job.to_json()


@calibration_router.post("/{job_id}/{decision}", responses=LEASE_RESPONSES)
def decide_calibration(job_id: int, decision: str, request: Request, client: Lease) -> dict[str, Any]:
    """``accept`` activates the new parameter set; ``reject`` leaves it inactive."""
    if decision not in ("accept", "reject"):
        raise HTTPException(404, detail=f"unknown action {decision!r}: accept or reject")
    svc = _owner(request, client)
    job = _get(request, job_id)
    try:
        svc.decide_calibration(job_id, decision == "accept", client)
    except (ServiceError, InvalidParameter) as exc:
        raise HTTPException(409, detail=str(exc)) from None
    return job.to_json()
