"""Calibration jobs: at most one Table I loop at a time, in a thread, with its progress kept
for the API and the page (both reach it through ``omniball.server.console.calibrations``).

A job runs on the simulated robot's virtual clock (``executor: "virtual"``, the default with
``--robot sim``: minutes of runs in seconds) or on the console's robot in real time
(``"live"``, the default with ``--robot serial``; needs a measured pose)."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable
from dataclasses import asdict
from enum import Enum
from typing import Any

from omniball.planner.arena import Arena
from omniball.planner.errors import InvalidParameter
from omniball.server.calibration.config import CalibrationProgress, CalibrationResult, config_from_json
from omniball.server.calibration.procedure import run_calibration
from omniball.server.control.hardware import load_truth
from omniball.server.control.hosts import ControlHost
from omniball.server.lab.executors import Executor, LockstepExecutor
from omniball.server.settings import RobotKind, Settings
from omniball.server.storage import Database
from omniball.web.service import Busy


class JobState(Enum):
    """Where a job's thread is."""

    RUNNING = "running"
    FINISHED = "finished"  # the loop returned a result (its outcome says how it ended)
    FAILED = "failed"  # the loop raised; ``error`` says what


class CalibrationJob:
    def __init__(self, job_id: int) -> None:
        self.job_id = job_id
        self.state = JobState.RUNNING
        self.progress: CalibrationProgress | None = None
        self.result: CalibrationResult | None = None
        self.error: str | None = None
        self.decision: str | None = None
        self.cancel = threading.Event()
        self.history: dict[int, dict[str, Any]] = {}

    @property
    def status(self) -> str:
        """The API's ``status``: "running", "failed", or the finished loop's outcome."""
        if self.state is JobState.FINISHED and self.result is not None:
            return self.result.outcome.value
        return self.state.value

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
            "history": [v for _, v in sorted(self.history.items()) if "residual_m" in v],
        }


class CalibrationJobs:
    """At most one calibration at a time, in a thread of its own."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._jobs: dict[int, CalibrationJob] = {}
        self._ids = itertools.count(1)

    def running(self) -> CalibrationJob | None:
        with self._lock:
            return next((j for j in self._jobs.values() if j.state is JobState.RUNNING), None)

    def get(self, job_id: int) -> CalibrationJob | None:
        with self._lock:
            return self._jobs.get(job_id)

    def latest(self) -> CalibrationJob | None:
        with self._lock:
            return self._jobs[max(self._jobs)] if self._jobs else None

    def start(
        self,
        settings: Settings,
        db: Database,
        host: ControlHost,
        body: dict[str, Any],
        live: Callable[[Callable[[], bool]], Executor],
    ) -> CalibrationJob:
        """Start a job. InvalidParameter (naming the body's key) for a bad config or executor;
        Busy when it cannot start now. ``live(cancelled)`` makes the executor for
        ``"executor": "live"``."""
        body = dict(body)
        sim = settings.robot is RobotKind.SIM
        target = body.pop("executor", "virtual" if sim else "live")
        if target not in ("virtual", "live"):
            raise InvalidParameter("executor", target, "must be 'virtual' or 'live'")
        if target == "virtual" and not sim:
            raise InvalidParameter("executor", target, "the virtual clock needs --robot sim; use 'live'")
        if target == "live" and host.snapshot().measured_pose is None:
            raise Busy(f"executor = 'live': no measured pose (--pose {settings.pose}); calibration needs one")
        config = config_from_json(body, load_truth(settings) if target == "virtual" else None)
        with self._lock:
            if any(j.state is JobState.RUNNING for j in self._jobs.values()):
                raise Busy("a calibration is already running")
            if host.snapshot().run_id is not None:
                raise Busy("a run is in progress; calibrate when the robot is idle")
            job = CalibrationJob(next(self._ids))
            self._jobs[job.job_id] = job

        def progress(p: CalibrationProgress) -> None:
            job.progress = p
            # One point per iteration for the convergence chart: the limits the iteration
            # ran with (its first report; its last one already carries the updated set) and
            # its newest residual.
            point = job.history.setdefault(p.iteration, {"iteration": p.iteration, "params": p.params})
            if p.residual_m is not None:
                point["residual_m"], point["residual_deg"] = p.residual_m, p.residual_deg

        def work() -> None:
            try:
                truth = config.truth
                arena = Arena(settings.arena_half_size_m)
                executor = LockstepExecutor(truth, arena) if truth is not None else live(job.cancel.is_set)
                job.result = run_calibration(
                    db, config, progress, cancelled=job.cancel.is_set, executor=executor
                )
                job.state = JobState.FINISHED
            except Exception as exc:
                job.error = f"{type(exc).__name__}: {exc}"
                job.state = JobState.FAILED

        threading.Thread(target=work, name=f"omniball-calibration-{job.job_id}", daemon=True).start()
        return job
