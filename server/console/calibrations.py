"""The console's calibration jobs (the Table I loop, virtual or live): starting one, its
progress, cancelling it, and accepting or rejecting the parameter set it produced.

:class:`Calibrations` depends on the settings, the database, the control host (idle and pose
checks), the control lease, and the robot session live executors run on."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from omniball.planner.errors import InvalidParameter
from omniball.server.calibration.jobs import CalibrationJob, CalibrationJobs
from omniball.server.calibration.procedure import accept_calibration, reject_calibration
from omniball.server.console.ownership import Ownership
from omniball.server.console.runs import FieldRejected
from omniball.server.control.hosts import ControlHost
from omniball.server.lab.executors import Executor
from omniball.server.lab.live_executor import LiveExecutor, RobotSession
from omniball.server.settings import RobotKind, Settings
from omniball.server.storage import Database
from omniball.web.service import Busy, Rejected

#: Makes the executor of one live job, given its ``cancelled()`` poll.
LiveFactory = Callable[[Callable[[], bool]], Executor]


class NoSuchJob(Rejected):
    """No calibration job has that id (the API answers 404)."""

    def __init__(self, job_id: int) -> None:
        super().__init__(f"calibration job {job_id} not found")


def calibration_executors(settings: Settings) -> Sequence[str]:
    """The executors a calibration may run on, the default first."""
    # The virtual clock steps the simulator's own plant, so only a simulated console has it.
    return ("virtual", "live") if settings.robot is RobotKind.SIM else ("live",)


def live_executor_factory(session: RobotSession, client: str) -> LiveFactory:
    """Makes executors that run experiments on ``session``'s robot as ``client``."""

    def make(cancelled: Callable[[], bool]) -> Executor:
        return LiveExecutor(session, client, cancelled=cancelled)

    return make


class Calibrations:
    """At most one calibration job at a time (``CalibrationJobs``); every change needs the
    control lease."""

    def __init__(
        self, settings: Settings, db: Database, host: ControlHost, lease: Ownership, session: RobotSession
    ) -> None:
        self._settings = settings
        self._db = db
        self._host = host
        self._lease = lease
        self._session = session
        self._jobs = CalibrationJobs()

    def executors(self) -> Sequence[str]:
        return calibration_executors(self._settings)

    def start(self, config: Mapping[str, Any], client: str) -> int:
        """Start a job; its id. FieldRejected for a bad key or executor, Busy when one runs
        already, a run is in progress or (live) there is no measured pose."""
        self._lease.require(client)
        live = live_executor_factory(self._session, client)
        try:
            return self._jobs.start(self._settings, self._db, self._host, dict(config), live).job_id
        except InvalidParameter as exc:
            raise FieldRejected(exc.field, str(exc)) from None

    def latest(self) -> dict[str, Any] | None:
        """The newest job as JSON (None before the first)."""
        job = self._jobs.latest()
        return job.to_json() if job is not None else None

    def find(self, job_id: int) -> dict[str, Any] | None:
        """Job ``job_id`` as JSON (None if there is none)."""
        job = self._jobs.get(job_id)
        return job.to_json() if job is not None else None

    def job(self, job_id: int) -> dict[str, Any]:
        """Job ``job_id`` as JSON; NoSuchJob if there is none."""
        return self._job(job_id).to_json()

    def cancel(self, job_id: int, client: str) -> None:
        """Ask job ``job_id`` to stop (the current run finishes first); nothing if there is none."""
        self._lease.require(client)
        job = self._jobs.get(job_id)
        if job is not None:
            job.cancel.set()

    def decide(self, job_id: int, accept: bool, client: str) -> None:
        """Accept (activate the new parameter set) or reject it; NoSuchJob, or Busy when the
        job has no result (yet) or was decided already."""
        self._lease.require(client)
        job = self._job(job_id)
        if job.result is None:
            raise Busy(f"calibration {job_id} has no result to decide on")
        if job.decision is not None:
            raise Busy(f"calibration {job_id} was already {job.decision}")
        try:
            with self._db.transaction():  # the activation and the session's record, or neither
                if accept:
                    accept_calibration(self._db, job.result)
                else:
                    reject_calibration(self._db, job.result)
        except InvalidParameter as exc:  # a result without a parameter set
            raise Busy(str(exc)) from None
        job.decision = "accepted" if accept else "rejected"

    def _job(self, job_id: int) -> CalibrationJob:
        job = self._jobs.get(job_id)
        if job is None:
            raise NoSuchJob(job_id)
        return job
