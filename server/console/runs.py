"""Planning and starting runs for ConsoleService: the drive model of the active parameter
set, plans, the lead-in from the measured pose, and streaming a run spec as a stored run."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from omniball.planner.arena import Arena, OutsideArena, robot_radius_m
from omniball.planner.errors import InvalidParameter, PlannerError
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.planner.plan import Plan, WaypointMode, plan_path
from omniball.planner.state import wrap_angle
from omniball.planner.waypoints import Waypoint, waypoints_from_json
from omniball.server.console.records import waypoints_json
from omniball.server.control.hosts import ControlHost
from omniball.server.control.loop import EndStatus, LoopBusy
from omniball.server.control.sources import PlanRun, RunSpec, Tracking
from omniball.server.lab.metrics import metrics_from_rows, motor_count_of, sample_columns
from omniball.server.lab.robot_model import CLOSED_LOOP_HEADROOM, RobotModel, derated, model_from_json
from omniball.server.settings import Settings
from omniball.server.storage import Database, EventKind, NotFound, RunKind, RunStatus, StorageError, is_busy
from omniball.web.service import Busy, ParamSetInfo, Rejected

_log = logging.getLogger("omniball.service")

#: How long (s) the end of a run is retried while another connection holds the database.
END_RETRY_S = 60.0

END_TO_STATUS = {
    EndStatus.COMPLETED: RunStatus.COMPLETED,
    EndStatus.ABORTED: RunStatus.ABORTED,
    EndStatus.ESTOPPED: RunStatus.ESTOPPED,
    EndStatus.FAULTED: RunStatus.FAULTED,
}

#: A run starts with a lead-in from the measured pose when it is farther than this from the
#: first waypoint (3 cm, 3°: well above the camera's 5 mm / 0.5° noise).
LEAD_IN_M = 0.03
LEAD_IN_DEG = 3.0


class FieldRejected(Rejected):
    """Rejected input that names its field (``waypoints[2]``, ``duration_s``): the API answers
    422 with that location."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


def _rejected(exc: PlannerError) -> Rejected:
    if isinstance(exc, InvalidParameter):
        # Name the setting behind a cap, so the operator knows what to change.
        if exc.field == "duration_s":
            return FieldRejected(exc.field, f"{exc} (setting max_run_duration_s)")
        if exc.field == "dt_s" and "samples" in exc.rule:
            return FieldRejected(exc.field, f"{exc} (setting max_plan_samples)")
        return FieldRejected(exc.field, str(exc))
    return Rejected(str(exc))


class RunsMixin:
    """Needs the service's settings, database, control host, locks and geometry."""

    settings: Settings
    db: Database
    host: ControlHost
    _lock: threading.RLock
    _ended: threading.Condition
    _end_status: dict[int, RunStatus]
    _end_reason: dict[int, str | None]
    _geometry: DriveGeometry
    _loop_geometry: DriveGeometry

    if TYPE_CHECKING:
        # Provided by ConsoleService and RecordsMixin (stubs here would shadow them).
        def _require_owner(self, client: str) -> None: ...
        def geometry(self) -> DriveGeometry: ...
        def _ensure_geometry(self, geometry: DriveGeometry) -> int: ...
        def active_params(self) -> ParamSetInfo: ...

    def drive_model(self) -> RobotModel:
        """The active parameter set as a model of this console's geometry: its limits, its
        calibrated per-ball gains and deadbands (when calibrated for this geometry), its
        tracking gains and latency."""
        ps = self.db.active_param_set()
        if ps is None:
            raise Rejected("no active parameter set")
        geometry = self.geometry()
        try:
            return model_from_json(ps.params, geometry)
        except InvalidParameter:
            # A set calibrated for another geometry preset: its limits still apply.
            return RobotModel(MotionParams.from_json(ps.params), geometry)

    def closed_loop_tracking(self, model: RobotModel) -> Tracking:
        """Closed-loop settings from ``model``; Rejected without a measured pose now."""
        if self.host.snapshot().measured_pose is None:
            raise Rejected(
                "closed_loop = true: needs a measured pose and the pose source has none "
                f"(--pose {self.settings.pose}); run open loop, or start with --pose camera"
            )
        return Tracking(model.tracking, model.limits, model.latency_s)

    # -- planning and runs -------------------------------------------------------------------

    def arena(self) -> Arena:
        return Arena(self.settings.arena_half_size_m)

    def plan(
        self,
        waypoints: Sequence[Waypoint],
        mode: WaypointMode,
        params: MotionParams | None = None,
        dt_s: float | None = None,
        *,
        lead_in: bool = False,
    ) -> Plan:
        """Plan for this console's robot: refused (FieldRejected naming the field) beyond
        ``max_run_duration_s`` or ``max_plan_samples`` (before sampling), or when a waypoint
        or a sample is outside the arena. ``lead_in``: waypoint 0 is the measured pose."""
        p = params if params is not None else self.active_params().params
        s = self.settings
        try:
            plan = plan_path(
                waypoints, p, self.drive_model().geometry, dt_s or 1.0 / s.loop_hz, WaypointMode(mode),
                max_duration_s=s.max_run_duration_s, max_samples=s.max_plan_samples,
            )  # fmt: skip
            self.arena().check_plan(plan, lead_in=lead_in)
        except PlannerError as exc:
            raise _rejected(exc) from None
        return plan

    def check_spec(self, spec: RunSpec, what: str = "") -> None:
        """Refuse (FieldRejected) a run whose planned path (a schedule's ideal one) leaves the
        arena or whose duration exceeds ``max_run_duration_s``: the one check before anything
        moves, for runs from the API, the page, the CLI, experiments and calibration."""
        arena, cap = self.arena(), self.settings.max_run_duration_s
        prefix = f"{what}: " if what else ""
        if spec.duration_s > cap:
            raise FieldRejected(
                "duration_s",
                f"{prefix}the run lasts {spec.duration_s:.6g} s, longer than max_run_duration_s = {cap:g} s",
            )
        try:
            if isinstance(spec, PlanRun):
                arena.check_plan(spec.plan, what=what)
                return
            sched, o = spec.schedule, spec.origin
            c, sn = math.cos(o.heading_rad), math.sin(o.heading_rad)
            xs, ys = o.x_m + c * sched.x_m - sn * sched.y_m, o.y_m + sn * sched.x_m + c * sched.y_m
            arena.check_samples(sched.t_s, xs, ys, robot_radius_m(self.geometry()), what)
        except OutsideArena as exc:
            raise _rejected(exc) from None

    def _adhoc_path(self, waypoints: Sequence[Waypoint]) -> tuple[int, int]:
        """The stored path of ad-hoc waypoints (created on first use); call it inside the
        run's transaction, so a refused run adds no path."""
        data = waypoints_json(waypoints)
        digest = hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:10]
        name = f"unsaved {digest}"
        for p in self.db.list_paths():
            if p.name == name:
                return p.path_id, p.version
        pv = self.db.create_path(name, data)
        return pv.path_id, pv.version

    def start_run(
        self,
        waypoints: Sequence[Waypoint],
        mode: WaypointMode,
        client: str,
        path_id: int | None = None,
        closed_loop: bool = False,
        kind: RunKind = RunKind.PLAN,
    ) -> int:
        """Plan and start a run from the measured pose (a lead-in if the robot is away from
        the first waypoint); open loop as in the paper, or ``closed_loop`` on the measured
        pose at 85 % of the limits (the feedback gets the rest). Every check comes before
        the first write: a refusal leaves the database as it was."""
        self._require_owner(client)
        if self.host.snapshot().estopped:
            raise Busy("the robot is e-stopped; clear the e-stop first")
        adhoc: list[Waypoint] | None = None
        path_version: int | None = None
        if path_id is not None:
            try:
                pv = self.db.get_path(path_id)
            except NotFound:
                raise Rejected(f"path_id = {path_id}: no such path") from None
            waypoints = waypoints_from_json({"waypoints": pv.waypoints})
            path_version = pv.version
        else:
            adhoc = list(waypoints)
        try:
            # The caller's waypoints first, named by their own index (the lead-in shifts them).
            self.arena().check_waypoints(waypoints, robot_radius_m(self.geometry()))
        except OutsideArena as exc:
            raise _rejected(exc) from None
        model = self.drive_model()
        tracking = self.closed_loop_tracking(model) if closed_loop else None
        waypoints, lead_in = self._lead_in(waypoints)
        limits = derated(model.limits, CLOSED_LOOP_HEADROOM) if closed_loop else model.limits
        plan = self.plan(waypoints, mode, params=limits, lead_in=lead_in)
        meta = {
            "mode": plan.mode.value,
            "dt_s": plan.dt_s,
            "planned_duration_s": plan.duration_s,
            "waypoints": waypoints_json(waypoints),
            "lead_in_from_pose": lead_in,
            "closed_loop": closed_loop,
            "params": plan.params.to_json(),
        }
        return self.start_spec(
            PlanRun(plan, tracking), kind, client, meta=meta, path_id=path_id,
            path_version=path_version, adhoc_waypoints=adhoc,
        )  # fmt: skip

    def start_spec(
        self,
        spec: RunSpec,
        kind: RunKind,
        client: str,
        *,
        meta: Mapping[str, object],
        path_id: int | None = None,
        path_version: int | None = None,
        session_id: int | None = None,
        param_set_id: int | None = None,
        adhoc_waypoints: Sequence[Waypoint] | None = None,
    ) -> int:
        """Arm and start streaming ``spec`` as a new stored run; its id. ``param_set_id``
        defaults to the active set; ``adhoc_waypoints`` (instead of ``path_id``) are stored as
        an unsaved path. Refused (:meth:`check_spec`) before anything moves. The run's records
        (its ad-hoc path, geometry, run row and start event) are one transaction with starting
        the loop: when the loop refuses, none of them is stored."""
        self._require_owner(client)
        if self.host.snapshot().estopped:
            raise Busy("the robot is e-stopped; clear the e-stop first")
        self.check_spec(spec)
        running = self.db.running_run()
        if running is not None:
            raise Busy(f"run {running.id} is still running; finish it first")
        self._arm()
        if param_set_id is None:
            active = self.db.active_param_set()
            param_set_id = active.id if active else None
        geometry = self.drive_model().geometry
        started = False
        with self._lock:
            try:
                with self.db.transaction():
                    if adhoc_waypoints is not None:
                        path_id, path_version = self._adhoc_path(adhoc_waypoints)
                    run = self.db.start_run(
                        kind,
                        sample_columns=sample_columns(self._geometry.motor_count),
                        path_id=path_id,
                        path_version=path_version,
                        param_set_id=param_set_id,
                        geometry_id=self._ensure_geometry(geometry),
                        calibration_session_id=session_id,
                        meta=dict(meta),
                    )
                    self.db.add_event(EventKind.RUN, {"status": "started", "kind": kind.value}, run_id=run.id)
                    self._sync_loop_geometry(geometry)
                    self.host.start_run(spec, run.id, kind.value)
                    started = True
            except LoopBusy as exc:
                raise Busy(str(exc)) from None
            except StorageError as exc:
                if started:  # the robot moves but its records did not commit: stop it
                    self.host.abort()
                raise Busy(str(exc)) from None
        return run.id

    def _sync_loop_geometry(self, g: DriveGeometry) -> None:
        """Give the loop ``g`` (the active set's calibrated balls): it mixes jog and abort
        ramps itself. LoopBusy while the robot moves."""
        with self._lock:
            if g == self._loop_geometry:
                return
        self.host.set_geometry(g)
        with self._lock:
            self._loop_geometry = g

    def _store_end(
        self, run_id: int, status: EndStatus, metrics: dict[str, float], reason: str | None
    ) -> None:
        """The run's end and its events, one transaction, retried with back-off while another
        connection holds the file (up to END_RETRY_S), so a lock does not leave it running.
        Its samples are stored first (or their gaps recorded): a run that has ended has all
        its samples, and ``completed_with_gaps`` is known when it ends."""
        give_up, delay = time.monotonic() + END_RETRY_S, 0.05
        try:
            self.db.sample_writer().flush(timeout_s=END_RETRY_S)
        except StorageError as exc:  # a failed commit (its rows are a gap) or a lock that stays
            _log.error("run %d ended %s; its samples: %s", run_id, status.value, exc)
        while True:
            try:
                with self.db.transaction():
                    self.db.finish_run(run_id, END_TO_STATUS[status], metrics)
                    self.db.add_event(
                        EventKind.RUN, {"status": status.value, "reason": reason}, run_id=run_id
                    )
                    if status is EndStatus.FAULTED:
                        self.db.add_event(EventKind.FAULT, {"detail": reason}, run_id=run_id)
                break
            except StorageError as exc:
                if not is_busy(exc) or time.monotonic() + delay > give_up:
                    raise
                _log.warning("run %d ended %s; storing it: %s; retrying", run_id, status.value, exc)
                time.sleep(delay)
                delay = min(2 * delay, 1.0)
        try:  # best effort: the samples are stored either way, only their chunking changes
            self.db.compact_samples(run_id)
        except StorageError as exc:
            _log.warning("run %d: its sample chunks were not compacted: %s", run_id, exc)

    def _stored_metrics(self, run_id: int) -> dict[str, float]:
        """The end-of-run metrics of a run from its stored samples (an interrupted run)."""
        run, table = self.db.get_run(run_id), self.db.load_samples(run_id)
        planned = run.meta.get("planned_duration_s")
        planned_s = float(planned) if isinstance(planned, int | float) else None
        metrics = metrics_from_rows(table.data, motor_count_of(table.columns), None, planned_s)
        return {k: v for k, v in metrics.items() if math.isfinite(v)}

    def end_reason(self, run_id: int) -> str | None:
        """Why run ``run_id`` ended faulted or e-stopped (None otherwise, or not ended here)."""
        with self._ended:
            return self._end_reason.get(run_id)

    def wait_run(self, run_id: int, timeout_s: float) -> RunStatus | None:
        """Block until run ``run_id`` has ended and its samples are stored; its status, or
        None on timeout."""
        with self._ended:
            self._ended.wait_for(lambda: run_id in self._end_status, timeout=timeout_s)
            status = self._end_status.get(run_id)
        if status is not None:
            self.db.flush_samples()
        return status

    def _lead_in(self, waypoints: Sequence[Waypoint]) -> tuple[list[Waypoint], bool]:
        """Start from where the robot is: if the measured pose is away from the first waypoint
        (beyond the camera's noise), the run first drives there. Without a pose source the
        robot is assumed to stand on the first waypoint, as the operator placed it."""
        wps = list(waypoints)
        pose = self.host.snapshot().measured_pose
        if pose is None or not wps:
            return wps, False
        first = wps[0]
        far = math.hypot(pose.x_m - first.x_m, pose.y_m - first.y_m) > LEAD_IN_M
        turned = abs(wrap_angle(pose.heading_rad - first.heading_rad)) > math.radians(LEAD_IN_DEG)
        if not (far or turned):
            return wps, False
        return [Waypoint(pose.x_m, pose.y_m, pose.heading_rad), *wps], True

    def _arm(self) -> None:
        try:
            self.host.arm()
        except Exception as exc:
            raise Busy(f"cannot arm the controller: {exc}") from None
