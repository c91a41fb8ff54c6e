"""The stored-records half of the console service: run review, named paths, parameter sets
and calibration jobs. A mixin of ``ConsoleService``, which provides the storage, the
settings, the control host and the lease check."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from omniball.planner.params import MotionParams
from omniball.planner.waypoints import Waypoint, waypoints_from_json
from omniball.server.calibration.jobs import CalibrationJobs, CalibrationRefused
from omniball.server.calibration.procedure import accept_calibration, reject_calibration
from omniball.server.control.hosts import ControlHost
from omniball.server.lab.executors import Executor
from omniball.server.settings import RobotKind, Settings
from omniball.server.storage import Database, NotFound, Provenance, StorageError
from omniball.web.service import Busy, ParamSetInfo, PathInfo, Rejected, RunSummary, RunTrace


def waypoints_json(waypoints: Sequence[Waypoint]) -> list[dict[str, float]]:
    """Waypoints in their stored edge form (``x_m``, ``y_m``, ``heading_deg``)."""
    return [w.to_json() for w in waypoints]


class RecordsMixin:
    db: Database
    settings: Settings
    host: ControlHost
    calibrations: CalibrationJobs

    def _require_owner(self, client: str) -> None:
        raise NotImplementedError

    def live_executor_factory(self, client: str) -> Callable[[Callable[[], bool]], Executor]:
        raise NotImplementedError

    # -- runs --------------------------------------------------------------------------------

    def list_runs(self, limit: int = 50) -> Sequence[RunSummary]:
        names = {p.path_id: p.name for p in self.db.list_paths(include_deleted=True)}
        out = []
        for r in self.db.list_runs(limit=limit):
            m = {k: float(v) for k, v in r.metrics.items() if isinstance(v, int | float)}
            out.append(
                RunSummary(
                    run_id=r.id,
                    kind=r.kind.value,
                    status=r.status.value,
                    started_at=r.started_at,
                    ended_at=r.ended_at,
                    path_name=names.get(r.path_id) if r.path_id else None,
                    param_set_id=r.param_set_id,
                    duration_s=m.get("duration_s"),
                    planned_s=m.get("planned_duration_s"),
                    metrics=m,
                )
            )
        return out

    def run_trace(self, run_id: int) -> RunTrace:
        try:
            table = self.db.load_samples(run_id)
        except NotFound:
            raise Rejected(f"run_id = {run_id}: no such run") from None
        cols = {c: i for i, c in enumerate(table.columns)}
        d = table.data

        def col(name: str) -> Any:
            return d[:, cols[name]] if name in cols and len(d) else d[:0, 0] if d.ndim == 2 else d

        return RunTrace(
            run_id=run_id,
            t=col("t_s"),
            planned_x=col("plan_x_m"),
            planned_y=col("plan_y_m"),
            planned_theta=col("plan_heading_rad"),
            measured_x=col("meas_x_m"),
            measured_y=col("meas_y_m"),
            measured_theta=col("meas_heading_rad"),
        )

    # -- paths -------------------------------------------------------------------------------

    def _path_info(self, pv: Any) -> PathInfo:
        return PathInfo(pv.path_id, pv.version, pv.name, waypoints_from_json({"waypoints": pv.waypoints}))

    def list_paths(self) -> Sequence[PathInfo]:
        return [self._path_info(p) for p in self.db.list_paths() if not p.name.startswith("unsaved ")]

    def save_path(
        self, name: str, waypoints: Sequence[Waypoint], client: str, path_id: int | None = None
    ) -> PathInfo:
        self._require_owner(client)
        try:
            if path_id is None:
                pv = self.db.create_path(name, waypoints_json(waypoints))
            else:
                pv = self.db.update_path(path_id, name, waypoints_json(waypoints))
        except StorageError as exc:
            raise Rejected(str(exc)) from None
        return self._path_info(pv)

    def load_path(self, path_id: int) -> PathInfo:
        try:
            return self._path_info(self.db.get_path(path_id))
        except StorageError as exc:
            raise Rejected(str(exc)) from None

    # -- parameter sets ----------------------------------------------------------------------

    def _param_info(self, ps: Any) -> ParamSetInfo:
        return ParamSetInfo(
            ps.id,
            ps.name,
            MotionParams.from_json(ps.params),
            ps.provenance.value,
            ps.parent_id,
            ps.created_at,
            ps.active,
        )

    def active_params(self) -> ParamSetInfo:
        ps = self.db.active_param_set()
        if ps is None:
            raise Rejected("no active parameter set")
        return self._param_info(ps)

    def list_param_sets(self) -> Sequence[ParamSetInfo]:
        return [self._param_info(p) for p in self.db.list_param_sets()]

    def save_params(
        self, params: MotionParams, name: str, client: str, provenance: Provenance = Provenance.MANUAL
    ) -> ParamSetInfo:
        self._require_owner(client)
        parent = self.db.active_param_set()
        # Edited limits keep the parent's calibrated drive and tracking sections.
        kept = {k: v for k, v in (parent.params if parent else {}).items() if k in ("drive", "tracking")}
        try:
            ps = self.db.create_param_set(
                name, {**kept, **params.to_json()}, provenance, parent_id=parent.id if parent else None
            )
        except StorageError as exc:
            raise Rejected(str(exc)) from None
        return self._param_info(ps)

    def activate_params(self, param_set_id: int, client: str) -> None:
        self._require_owner(client)
        try:
            self.db.activate_param_set(param_set_id)
        except StorageError as exc:
            raise Rejected(str(exc)) from None

    # -- calibration (the Table I loop, virtual or live) ---------------------------------------

    def calibration_executors(self) -> Sequence[str]:
        # The virtual clock steps the simulator's own plant, so only a simulated console has it.
        return ("virtual", "live") if self.settings.robot is RobotKind.SIM else ("live",)

    def start_calibration(self, config: Mapping[str, Any], client: str) -> int:
        self._require_owner(client)
        try:
            return self.calibrations.start(
                self.settings, self.db, self.host, dict(config), self.live_executor_factory(client)
            ).job_id
        except CalibrationRefused as exc:
            raise Rejected(str(exc)) if exc.status == 422 else Busy(str(exc)) from None

    def calibration(self, job_id: int | None = None) -> dict[str, Any] | None:
        job = self.calibrations.latest() if job_id is None else self.calibrations.get(job_id)
        return job.to_json() if job is not None else None

    def cancel_calibration(self, job_id: int, client: str) -> None:
        self._require_owner(client)
        job = self.calibrations.get(job_id)
        if job is not None:
            job.cancel.set()

    def decide_calibration(self, job_id: int, accept: bool, client: str) -> None:
        self._require_owner(client)
        job = self.calibrations.get(job_id)
        if job is None or job.result is None:
            raise Rejected(f"calibration {job_id} has no result to decide on")
        if job.decision is not None:
            raise Rejected(f"calibration {job_id} was already {job.decision}")
        with self.db.transaction():  # the activation and the session's record, or neither
            if accept:
                accept_calibration(self.db, job.result)
            else:
                reject_calibration(self.db, job.result)
        job.decision = "accepted" if accept else "rejected"
