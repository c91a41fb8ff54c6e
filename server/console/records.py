"""The stored records of a console: run review, named paths and parameter sets, as the page
sees them (``omniball.web.service`` value types) and as the HTTP API sees them (the storage's
records). :class:`Records` depends on the settings, the database and the control lease."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from omniball.planner.params import ATOM_GEN2, DofLimits, MotionParams
from omniball.planner.waypoints import Waypoint, waypoints_from_json
from omniball.server.console.ownership import Ownership
from omniball.server.export import run_csv, run_mcap
from omniball.server.settings import Settings
from omniball.server.storage import (
    Database,
    Event,
    NotFound,
    ParamSet,
    PathVersion,
    Provenance,
    Run,
    SampleTable,
    StorageError,
)
from omniball.web.service import ParamSetInfo, PathInfo, Rejected, RunSummary, RunTrace


def waypoints_json(waypoints: Sequence[Waypoint]) -> list[dict[str, float]]:
    """Waypoints in their stored edge form (``x_m``, ``y_m``, ``heading_deg``)."""
    return [w.to_json() for w in waypoints]


class Records:
    """Runs, paths and parameter sets in ``db``; changes need the control lease ``lease``.
    Stores the factory parameter set (paper §VI) as the active one when there is none."""

    def __init__(self, settings: Settings, db: Database, lease: Ownership) -> None:
        self._settings = settings
        self._db = db
        self._lease = lease
        if db.active_param_set() is None:
            factory = ATOM_GEN2.to_json()
            db.create_param_set("ATOM gen-2 (paper §VI)", factory, Provenance.FACTORY, activate=True)

    # -- runs --------------------------------------------------------------------------------

    def list_runs(self, limit: int = 50) -> Sequence[RunSummary]:
        names = {p.path_id: p.name for p in self._db.list_paths(include_deleted=True)}
        out = []
        for r in self._db.list_runs(limit=limit):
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
            table = self._db.load_samples(run_id)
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

    def _path_info(self, pv: PathVersion) -> PathInfo:
        return PathInfo(pv.path_id, pv.version, pv.name, waypoints_from_json({"waypoints": pv.waypoints}))

    def list_paths(self) -> Sequence[PathInfo]:
        return [self._path_info(p) for p in self._db.list_paths() if not p.name.startswith("unsaved ")]

    def save_path(
        self, name: str, waypoints: Sequence[Waypoint], client: str, path_id: int | None = None
    ) -> PathInfo:
        self._lease.require(client)
        try:
            if path_id is None:
                pv = self._db.create_path(name, waypoints_json(waypoints))
            else:
                pv = self._db.update_path(path_id, name, waypoints_json(waypoints))
        except StorageError as exc:
            raise Rejected(str(exc)) from None
        return self._path_info(pv)

    def load_path(self, path_id: int) -> PathInfo:
        try:
            return self._path_info(self._db.get_path(path_id))
        except StorageError as exc:
            raise Rejected(str(exc)) from None

    # -- parameter sets ----------------------------------------------------------------------

    def _param_info(self, ps: ParamSet) -> ParamSetInfo:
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
        ps = self._db.active_param_set()
        if ps is None:
            raise Rejected("no active parameter set")
        return self._param_info(ps)

    def list_param_sets(self) -> Sequence[ParamSetInfo]:
        return [self._param_info(p) for p in self._db.list_param_sets()]

    def save_params(
        self, params: MotionParams, name: str, client: str, provenance: Provenance = Provenance.MANUAL
    ) -> ParamSetInfo:
        self._lease.require(client)
        parent = self._db.active_param_set()
        # Edited limits keep the parent's calibrated drive and tracking sections.
        kept = {k: v for k, v in (parent.params if parent else {}).items() if k in ("drive", "tracking")}
        try:
            ps = self._db.create_param_set(
                name, {**kept, **params.to_json()}, provenance, parent_id=parent.id if parent else None
            )
        except StorageError as exc:
            raise Rejected(str(exc)) from None
        return self._param_info(ps)

    def activate_params(self, param_set_id: int, client: str) -> None:
        self._lease.require(client)
        try:
            self._db.activate_param_set(param_set_id)
        except StorageError as exc:
            raise Rejected(str(exc)) from None

    def jog_limits(self) -> MotionParams:
        """The active set's limits, with the speeds capped by the jog settings."""
        active = self.active_params().params
        s = self._settings
        return MotionParams(
            linear=DofLimits(
                min(s.jog_max_speed_m_s, active.linear.max_speed), active.linear.accel, active.linear.decel
            ),
            angular=DofLimits(
                min(math.radians(s.jog_max_speed_deg_s), active.angular.max_speed),
                active.angular.accel,
                active.angular.decel,
            ),
        )

    # -- the stored records, for the HTTP API (NotFound: no such record) ----------------------

    def path_records(self) -> list[PathVersion]:
        """The latest version of every path that is not deleted, unsaved ones included."""
        return self._db.list_paths()

    def path_record(self, path_id: int) -> PathVersion:
        """The latest version of a path that is not deleted; NotFound otherwise."""
        path = self._db.get_path(path_id)
        if path.deleted:
            raise NotFound("path", path_id)
        return path

    def delete_path(self, path_id: int, client: str) -> None:
        """Delete a path (its runs keep their copy); NotFound if there is none, Conflict
        (a StorageError) if it cannot be deleted."""
        self._lease.require(client)
        self.path_record(path_id)
        self._db.delete_path(path_id)

    def param_set_records(self) -> list[ParamSet]:
        return self._db.list_param_sets()

    def param_set_record(self, param_set_id: int) -> ParamSet:
        return self._db.get_param_set(param_set_id)

    def run_records(self, limit: int, kind: str | None = None) -> list[Run]:
        """The newest ``limit`` runs (of ``kind``), newest first."""
        return self._db.list_runs(limit=limit, kind=kind)

    def run_record(self, run_id: int) -> Run:
        return self._db.get_run(run_id)

    def samples(self, run_id: int) -> SampleTable:
        return self._db.load_samples(run_id)

    def event_records(self, limit: int) -> list[Event]:
        return self._db.list_events(limit=limit)

    def export_run(self, run_id: int, fmt: str) -> str | bytes:
        """Run ``run_id`` as CSV text (``fmt`` csv) or MCAP bytes (mcap)."""
        run = self._db.get_run(run_id)
        table = self._db.load_samples(run_id)
        if fmt == "csv":
            return run_csv(table)
        return run_mcap(self._db, run, table, arena_half_size_m=self._settings.arena_half_size_m)
