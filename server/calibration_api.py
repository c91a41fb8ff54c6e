"""HTTP surface of the Table I calibration loop: start a job, poll its progress, then accept
(activate) or reject the parameter set it produced.

Calibration runs the experiments on the simulated robot's virtual clock (``server.calibration``)
and stores its sessions and runs in the console's database; on ``--robot serial`` it is
refused until experiments can drive the live robot.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import asdict
from typing import Annotated, Any

from fastapi import APIRouter, Body, Header, HTTPException, Request

from planner.errors import InvalidParameter
from server.calibration import (
    CalibrationProgress,
    CalibrationResult,
    accept_calibration,
    config_from_json,
    reject_calibration,
    run_calibration,
)
from server.hardware import load_truth
from server.service import ConsoleService
from server.settings import RobotKind
from web.service import ServiceError

calibration_router = APIRouter(prefix="/api/calibrations")
ClientId = Annotated[str, Header(alias="X-Client-Id", max_length=64, pattern=r"^[A-Za-z0-9_.:-]+$")]


class _Job:
    def __init__(self, job_id: int) -> None:
        self.job_id = job_id
        self.status = "running"
        self.progress: CalibrationProgress | None = None
        self.result: CalibrationResult | None = None
        self.error: str | None = None
        self.decision: str | None = None
        self.cancel = threading.Event()

    def to_json(self) -> dict[str, Any]:
        prog = asdict(self.progress) if self.progress is not None else None
        if prog is not None:
            prog["stage"] = str(prog["stage"])
        return {
            "id": self.job_id,
            "status": self.status,
            "session_id": self.progress.session_id if self.progress else None,
            "progress": prog,
            "result": self.result.to_json() if self.result is not None else None,
            "error": self.error,
            "decision": self.decision,
        }


class CalibrationJobs:
    """At most one calibration at a time, in a thread of its own."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._jobs: dict[int, _Job] = {}
        self._ids = itertools.count(1)

    def running(self) -> _Job | None:
        with self._lock:
            return next((j for j in self._jobs.values() if j.status == "running"), None)

    def get(self, job_id: int) -> _Job:
        with self._lock:
            job = self._jobs.get(job_id)
        if job is None:
            raise HTTPException(404, detail=f"calibration job {job_id} not found")
        return job

    def start(self, svc: ConsoleService, body: dict[str, Any]) -> _Job:
        if svc.settings.robot is not RobotKind.SIM:
            raise HTTPException(409, detail="calibration runs on the simulated robot only (--robot sim)")
        try:
            config = config_from_json(body, load_truth(svc.settings))
        except InvalidParameter as exc:
            raise HTTPException(
                422, detail=[{"loc": ["body", exc.field], "msg": str(exc), "type": "value_error"}]
            ) from None
        with self._lock:
            if any(j.status == "running" for j in self._jobs.values()):
                raise HTTPException(409, detail="a calibration is already running")
            if svc.host.snapshot().run_id is not None:
                raise HTTPException(409, detail="a run is in progress; calibrate when the robot is idle")
            job = _Job(next(self._ids))
            self._jobs[job.job_id] = job

        def progress(p: CalibrationProgress) -> None:
            job.progress = p

        def work() -> None:
            try:
                job.result = run_calibration(svc.db, config, progress, cancelled=job.cancel.is_set)
                job.status = job.result.outcome.value
            except Exception as exc:
                job.status, job.error = "failed", f"{type(exc).__name__}: {exc}"

        threading.Thread(target=work, name=f"omniball-calibration-{job.job_id}", daemon=True).start()
        return job


def _jobs(request: Request) -> CalibrationJobs:
    jobs: CalibrationJobs | None = getattr(request.app.state, "calibrations", None)
    if jobs is None:
        jobs = request.app.state.calibrations = CalibrationJobs()
    return jobs


def _owner(request: Request, client: str) -> ConsoleService:
    svc: ConsoleService = request.app.state.service
    try:
        svc._require_owner(client)
    except ServiceError as exc:
        raise HTTPException(409, detail=str(exc)) from None
    return svc


@calibration_router.post("", status_code=202)
def start_calibration(
    request: Request,
    body: Annotated[dict[str, Any], Body()] = {},  # noqa: B006 - FastAPI copies it
    client: ClientId = "api",
) -> dict[str, Any]:
    """Start the loop. Body keys (all optional): ``experiments``, ``repeat``, ``probe_repeat``,
    ``max_iterations``, ``threshold_cm``, ``threshold_deg``, ``seed``, ``geometry``, ``name``."""
    svc = _owner(request, client)
    return _jobs(request).start(svc, body).to_json()


@calibration_router.get("/{job_id}")
def get_calibration(job_id: int, request: Request) -> dict[str, Any]:
    """Progress (iteration, stage, runs done, residual, limits) and, when done, the diff."""
    return _jobs(request).get(job_id).to_json()


@calibration_router.post("/{job_id}/cancel")
def cancel_calibration(job_id: int, request: Request, client: ClientId = "api") -> dict[str, Any]:
    _owner(request, client)
    job = _jobs(request).get(job_id)
    job.cancel.set()
    return job.to_json()


@calibration_router.post("/{job_id}/{decision}")
def decide_calibration(
    job_id: int, decision: str, request: Request, client: ClientId = "api"
) -> dict[str, Any]:
    """``accept`` activates the new parameter set; ``reject`` leaves it inactive."""
    if decision not in ("accept", "reject"):
        raise HTTPException(404, detail=f"unknown action {decision!r}: accept or reject")
    svc = _owner(request, client)
    job = _jobs(request).get(job_id)
    if job.result is None:
        raise HTTPException(409, detail=f"calibration {job_id} is {job.status}; nothing to decide")
    if job.decision is not None:
        raise HTTPException(409, detail=f"calibration {job_id} was already {job.decision}")
    try:
        if decision == "accept":
            accept_calibration(svc.db, job.result)
        else:
            reject_calibration(svc.db, job.result)
    except InvalidParameter as exc:
        raise HTTPException(409, detail=str(exc)) from None
    job.decision = decision + "ed"
    return job.to_json()
