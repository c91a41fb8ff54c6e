"""Planning and starting runs: the drive model of the active parameter set and this console's
geometry, plans, the lead-in from the measured pose, and streaming a run spec (or a jog) as a
stored run. :class:`Runs` is also the robot session live executors run on
(``omniball.server.lab.live_executor.RobotSession``)."""

from __future__ import annotations

import hashlib
import json
import math
import threading
from collections.abc import Callable, Mapping, Sequence

from omniball.planner.arena import Arena, OutsideArena, robot_radius_m
from omniball.planner.errors import InvalidParameter, PlannerError
from omniball.planner.geometry import DriveGeometry, preset
from omniball.planner.params import MotionParams
from omniball.planner.plan import Plan, WaypointMode, plan_path
from omniball.planner.state import Pose2D, compose_points, wrap_angle
from omniball.planner.waypoints import Waypoint, waypoints_from_json
from omniball.server.console.ownership import Ownership
from omniball.server.console.records import Records, waypoints_json
from omniball.server.console.run_ledger import RunLedger
from omniball.server.control.hosts import ControlHost
from omniball.server.control.sources import PlanRun, RunSpec, Tracking
from omniball.server.control.status import LoopBusy
from omniball.server.lab.metrics import sample_columns
from omniball.server.lab.robot_model import CLOSED_LOOP_HEADROOM, RobotModel, derated, model_from_json
from omniball.server.settings import Settings
from omniball.server.storage import Database, EventKind, NotFound, RunKind, RunStatus, StorageError
from omniball.web.service import Busy, Rejected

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


class Runs:
    """Plans and starts the runs of one robot. ``host`` is its control loop, ``ledger`` stores
    and tells the runs' ends, ``lease`` is the control lease every start checks, ``records``
    holds the parameter sets; ``geometry`` is the robot's preset (``set_geometry`` changes it)."""

    def __init__(
        self,
        settings: Settings,
        db: Database,
        host: ControlHost,
        ledger: RunLedger,
        lease: Ownership,
        records: Records,
        geometry: DriveGeometry,
    ) -> None:
        self.settings = settings
        self._db = db
        self._host = host
        self._ledger = ledger
        self._lease = lease
        self._records = records
        self._lock = threading.RLock()
        self._geometry = geometry
        self._loop_geometry = geometry
        self._geometry_id = self._ensure_geometry(geometry)

    # -- geometry ----------------------------------------------------------------------------

    def geometry(self) -> DriveGeometry:
        with self._lock:
            return self._geometry

    def set_geometry(self, name: str, client: str) -> None:
        self._lease.require(client)
        try:
            g = preset(name)
        except PlannerError as exc:
            raise Rejected(str(exc)) from None
        if g.motor_count != self._geometry.motor_count:
            raise Rejected(f"geometry = {name!r}: the controller drives {self._geometry.motor_count} motors")
        try:
            self._host.set_geometry(g)
        except LoopBusy as exc:
            raise Busy(str(exc)) from None
        with self._lock:
            self._geometry = g
            self._loop_geometry = g
            self._geometry_id = self._ensure_geometry(g)

    def _ensure_geometry(self, geometry: DriveGeometry) -> int:
        for g in self._db.list_geometries():
            if g.geometry == geometry.to_json():
                return g.id
        return self._db.create_geometry(geometry.name, geometry.to_json()).id

    def drive_model(self) -> RobotModel:
        """The active parameter set as a model of this console's geometry: its limits, its
        calibrated per-ball gains and deadbands (when calibrated for this geometry), its
        tracking gains and latency."""
        ps = self._db.active_param_set()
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
        if self._host.snapshot().measured_pose is None:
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
        p = params if params is not None else self._records.active_params().params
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
            xs, ys = compose_points(o, sched.x_m, sched.y_m)
            arena.check_samples(sched.t_s, xs, ys, robot_radius_m(self.geometry()), what)
        except OutsideArena as exc:
            raise _rejected(exc) from None

    def _adhoc_path(self, waypoints: Sequence[Waypoint]) -> tuple[int, int]:
        """The stored path of ad-hoc waypoints (created on first use); call it inside the
        run's transaction, so a refused run adds no path."""
        data = waypoints_json(waypoints)
        digest = hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:10]
        name = f"unsaved {digest}"
        for p in self._db.list_paths():
            if p.name == name:
                return p.path_id, p.version
        pv = self._db.create_path(name, data)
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
        self._lease.require(client)
        if self._host.snapshot().estopped:
            raise Busy("the robot is e-stopped; clear the e-stop first")
        adhoc: list[Waypoint] | None = None
        path_version: int | None = None
        if path_id is not None:
            try:
                pv = self._db.get_path(path_id)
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
        self._lease.require(client)
        if self._host.snapshot().estopped:
            raise Busy("the robot is e-stopped; clear the e-stop first")
        self.check_spec(spec)
        running = self._db.running_run()
        if running is not None:
            raise Busy(f"run {running.id} is still running; finish it first")
        self._arm()
        if param_set_id is None:
            active = self._db.active_param_set()
            param_set_id = active.id if active else None
        geometry = self.drive_model().geometry

        def begin() -> int:
            nonlocal path_id, path_version
            if adhoc_waypoints is not None:
                path_id, path_version = self._adhoc_path(adhoc_waypoints)
            run = self._db.start_run(
                kind,
                sample_columns=sample_columns(self._geometry.motor_count),
                path_id=path_id,
                path_version=path_version,
                param_set_id=param_set_id,
                geometry_id=self._ensure_geometry(geometry),
                calibration_session_id=session_id,
                meta=dict(meta),
            )
            self._db.add_event(EventKind.RUN, {"status": "started", "kind": kind.value}, run_id=run.id)
            self._sync_loop_geometry(geometry)
            self._host.start_run(spec, run.id, kind.value)
            return run.id

        return self._start_stored(begin)

    def start_jog(self, client: str) -> int:
        """Arm and open a jog run for ``client`` (the loop then takes jog input); its id.
        Busy while e-stopped or another run is in progress."""
        snap = self._host.snapshot()
        if snap.estopped:
            raise Busy("the robot is e-stopped; clear the e-stop first")
        if snap.run_id is not None:
            raise Busy(f"run {snap.run_id} is in progress")
        self._arm()
        active = self._db.active_param_set()

        def begin() -> int:
            run = self._db.start_run(
                RunKind.JOG,
                sample_columns=sample_columns(self._geometry.motor_count),
                param_set_id=active.id if active else None,
                geometry_id=self._geometry_id,
                meta={"client": self._lease.label(client)},
            )
            self._sync_loop_geometry(self.drive_model().geometry)
            self._host.start_jog(run.id, self._records.active_params().params)
            return run.id

        return self._start_stored(begin)

    def _start_stored(self, begin: Callable[[], int]) -> int:
        """``begin()`` stores a run's records and then starts the loop (the run's id), in one
        transaction: when the loop refuses (Busy), none of the records is stored; when they do
        not commit (Busy), the robot that has started is stopped."""
        started = False
        with self._lock:
            try:
                with self._db.transaction():
                    run_id = begin()
                    started = True
            except LoopBusy as exc:
                raise Busy(str(exc)) from None
            except StorageError as exc:
                if started:  # the robot moves but its records did not commit: stop it
                    self._host.abort()
                raise Busy(str(exc)) from None
        return run_id

    def _sync_loop_geometry(self, g: DriveGeometry) -> None:
        """Give the loop ``g`` (the active set's calibrated balls): it mixes jog and abort
        ramps itself. LoopBusy while the robot moves."""
        with self._lock:
            if g == self._loop_geometry:
                return
        self._host.set_geometry(g)
        with self._lock:
            self._loop_geometry = g

    # -- the robot session (omniball.server.lab.live_executor.RobotSession) -------------------

    def robot_label(self) -> str:
        return f"robot {self.settings.robot.value} {self._host.device}"

    def measured_pose(self) -> Pose2D | None:
        return self._host.snapshot().measured_pose

    def wait_run(self, run_id: int, timeout_s: float) -> RunStatus | None:
        """Block until run ``run_id`` has ended and its samples are stored; its status, or
        None on timeout."""
        return self._ledger.wait(run_id, timeout_s)

    def end_reason(self, run_id: int) -> str | None:
        """Why run ``run_id`` ended faulted or e-stopped (None otherwise, or not ended here)."""
        return self._ledger.end_reason(run_id)

    def renew_control(self, client: str) -> None:
        self._lease.renew(client)

    def stop_run(self) -> bool:
        return self._host.abort()

    def _lead_in(self, waypoints: Sequence[Waypoint]) -> tuple[list[Waypoint], bool]:
        """Start from where the robot is: if the measured pose is away from the first waypoint
        (beyond the camera's noise), the run first drives there. Without a pose source the
        robot is assumed to stand on the first waypoint, as the operator placed it."""
        wps = list(waypoints)
        pose = self._host.snapshot().measured_pose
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
            self._host.arm()
        except Exception as exc:
            raise Busy(f"cannot arm the controller: {exc}") from None
