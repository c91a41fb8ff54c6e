"""ConsoleService: the one robot service behind the HTTP API and the page (web.service.RobotService).

It is composed of small parts with explicit dependencies, built by the composition root
(``omniball.server.app.open_console``, see :class:`ConsoleParts`): the control lease, the
stored records, the runs (also the robot session live executors use) and their ends, the
e-stop and jog controls, the faults and safety log, and the calibration jobs. The service keeps
the status and the URLs and passes every other call to its part. Every method is
thread-safe: FastAPI handlers and viser callbacks (a thread pool) call it concurrently.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from omniball.drivers.protocol import counts_to_duty
from omniball.planner.geometry import PRESETS, DriveGeometry
from omniball.planner.params import MotionParams
from omniball.planner.plan import Plan, WaypointMode
from omniball.planner.state import Pose2D
from omniball.planner.waypoints import Waypoint
from omniball.server.console.calibrations import Calibrations
from omniball.server.console.controls import Controls
from omniball.server.console.event_log import EventLog, LinkWatch
from omniball.server.console.events import FaultEvents
from omniball.server.console.ownership import Ownership
from omniball.server.console.records import Records
from omniball.server.console.run_ledger import RunLedger
from omniball.server.console.runs import Runs
from omniball.server.control.hosts import ControlHost
from omniball.server.control.sources import RunSpec
from omniball.server.lab.robot_model import RobotModel
from omniball.server.settings import Settings
from omniball.server.storage import (
    Database,
    Event,
    ParamSet,
    PathVersion,
    Provenance,
    Run,
    RunKind,
    RunStatus,
    SampleTable,
)
from omniball.server.storage.lock import DatabaseLock
from omniball.web.service import (
    ClientInfo,
    ConsoleStatus,
    EventInfo,
    FaultInfo,
    OwnerInfo,
    ParamSetInfo,
    PathInfo,
    RunProgress,
    RunSummary,
    RunTrace,
    Takeover,
)


@dataclass(frozen=True, slots=True)
class ConsoleParts:
    """What a console is made of (``omniball.server.app.open_console`` builds them in order).
    ``db_lock`` is this process's hold on the database file, released by ``close``."""

    settings: Settings
    db: Database
    db_lock: DatabaseLock
    events: EventLog
    lease: Ownership
    records: Records
    ledger: RunLedger
    host: ControlHost
    runs: Runs
    controls: Controls
    faults: FaultEvents
    link_watch: LinkWatch
    calibrations: Calibrations


class ConsoleService:
    """See module docstring. ``api_base`` is the HTTP base URL the browser can reach."""

    def __init__(self, parts: ConsoleParts, *, api_base: str) -> None:
        self.settings = parts.settings
        self.db = parts.db
        self.host = parts.host
        self.lease = parts.lease
        self.records = parts.records
        self.runs = parts.runs
        self.controls = parts.controls
        self.calibrations = parts.calibrations
        self.fault_events = parts.faults
        self._ledger = parts.ledger
        self._events = parts.events
        self._db_lock = parts.db_lock
        self._api_base = api_base.rstrip("/")
        self._link_watch = parts.link_watch

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        self._ledger.recover_interrupted()
        self.host.start()
        self._link_watch.start()

    def close(self) -> None:
        self._link_watch.stop()
        try:
            self.host.stop()
            self.db.flush_samples()
        finally:
            self._events.close()
            self._db_lock.release()

    # -- status ------------------------------------------------------------------------------

    def status(self) -> ConsoleStatus:
        snap = self.host.snapshot()
        owner = self.lease.owner()
        # A pure read of cached values: link changes are logged by the link watch, once each.
        drv = self.host.driver_status()
        run = None
        if snap.run_id is not None:
            run = RunProgress(
                snap.run_id, snap.run_kind or "", snap.elapsed_s, snap.planned_s, snap.planned_pose
            )
        return ConsoleStatus(
            link=drv.link.value,
            controller=drv.state.name if drv.state is not None else None,
            mode=snap.mode.value,
            estopped=snap.estopped,
            pose=snap.measured_pose,
            run=run,
            owner=owner.client.label if owner is not None else None,
            owner_since_s=owner.since_s if owner is not None else None,
            rtt_ms=drv.stats.rtt_ms_p50,
            crc_errors=drv.stats.crc_errors,
            frames_sent=drv.stats.frames_sent,
            frames_received=drv.stats.frames_received,
            duty=snap.duty,
            last_run_id=self._ledger.last_run_id,
            message=snap.last_fault or "",
        )

    def applied_duty(self) -> list[float] | None:
        """The duty the controller reports applying, per motor in [-1, 1] (None before telemetry)."""
        tel = self.host.driver_status().telemetry
        return [counts_to_duty(d) for d in tel.duty] if tel is not None else None

    # -- stopping and jogging (Controls) ------------------------------------------------------

    def abort_run(self, client: str, run_id: int | None = None) -> None:
        self.controls.abort_run(client, run_id)

    def estop(self, client: str) -> None:
        self.controls.estop(client)

    def clear_estop(self, client: str) -> None:
        self.controls.clear_estop(client)

    def jog(self, vx: float, vy: float, wz: float, client: str, *, received_s: float | None = None) -> None:
        self.controls.jog(vx, vy, wz, client, received_s=received_s)

    def jog_release(self, client: str) -> None:
        self.controls.jog_release(client)

    def camera_frame(self) -> npt.NDArray[np.uint8] | None:
        """The newest camera frame (RGB preview with detections), or None without a camera."""
        return self.host.camera_frame()

    # -- the control lease (Ownership) ---------------------------------------------------------

    def open_session(self, info: ClientInfo) -> str:
        return self.lease.open(info)

    def close_session(self, client: str) -> None:
        self.lease.close(client)

    def has_session(self, client: str) -> bool:
        return self.lease.info(client) is not None

    def owner(self) -> OwnerInfo | None:
        return self.lease.owner()

    def require_owner(self, client: str) -> None:
        """Renew ``client``'s lease, taking a free one; NotOwner (UnknownLease) otherwise."""
        self.lease.require(client)

    def take_control(self, client: str) -> None:
        self.lease.take(client)

    def renew_control(self, client: str) -> None:
        self.lease.renew(client)

    def release_control(self, client: str) -> None:
        self.lease.release(client)

    def is_owner(self, client: str) -> bool:
        return self.lease.is_owner(client)

    def taken_from(self, client: str) -> Takeover | None:
        return self.lease.taken_from(client)

    # -- URLs --------------------------------------------------------------------------------
    # No access token in these: off loopback the browser carries it in its HttpOnly cookie,
    # which is sent to the API's port too (cookies are per host, not per port).

    def api_base_url(self) -> str:
        return self._api_base

    def jog_socket_url(self, client: str) -> str:
        ws = self._api_base.replace("http://", "ws://", 1).replace("https://", "wss://", 1)
        return f"{ws}/api/jog?lease={client}"

    def pad_url(self, client: str) -> str:
        return f"{self._api_base}/pad?lease={client}"

    def export_url(self, run_id: int, fmt: str) -> str:
        return f"{self._api_base}/api/runs/{run_id}/export?format={fmt}"

    # -- faults and the safety event log (FaultEvents) -------------------------------------------

    def fault(self) -> FaultInfo | None:
        return self.fault_events.fault()

    def clear_fault(self, client: str) -> None:
        self.fault_events.clear_fault(client)

    def events(self, limit: int = 50) -> Sequence[EventInfo]:
        return self.fault_events.events(limit)

    # -- geometry, plans and runs (Runs; also the robot session of live executors) --------------

    def geometry(self) -> DriveGeometry:
        return self.runs.geometry()

    def geometry_presets(self) -> Sequence[str]:
        return sorted(PRESETS)

    def set_geometry(self, name: str, client: str) -> None:
        self.runs.set_geometry(name, client)

    def arena_half_size_m(self) -> float:
        return self.settings.arena_half_size_m

    def drive_model(self) -> RobotModel:
        return self.runs.drive_model()

    def plan(
        self,
        waypoints: Sequence[Waypoint],
        mode: WaypointMode,
        params: MotionParams | None = None,
        dt_s: float | None = None,
        *,
        lead_in: bool = False,
    ) -> Plan:
        return self.runs.plan(waypoints, mode, params, dt_s, lead_in=lead_in)

    def check_spec(self, spec: RunSpec, what: str = "") -> None:
        self.runs.check_spec(spec, what)

    def start_run(
        self,
        waypoints: Sequence[Waypoint],
        mode: WaypointMode,
        client: str,
        path_id: int | None = None,
        closed_loop: bool = False,
        kind: RunKind = RunKind.PLAN,
    ) -> int:
        return self.runs.start_run(waypoints, mode, client, path_id, closed_loop, kind)

    def start_spec(
        self,
        spec: RunSpec,
        kind: RunKind,
        client: str,
        *,
        meta: Mapping[str, object],
        session_id: int | None = None,
        param_set_id: int | None = None,
    ) -> int:
        return self.runs.start_spec(
            spec, kind, client, meta=meta, session_id=session_id, param_set_id=param_set_id
        )

    def wait_run(self, run_id: int, timeout_s: float) -> RunStatus | None:
        return self.runs.wait_run(run_id, timeout_s)

    def end_reason(self, run_id: int) -> str | None:
        return self.runs.end_reason(run_id)

    def robot_label(self) -> str:
        return self.runs.robot_label()

    def measured_pose(self) -> Pose2D | None:
        return self.runs.measured_pose()

    def stop_run(self) -> bool:
        return self.runs.stop_run()

    # -- stored records (Records) ------------------------------------------------------------

    def list_runs(self, limit: int = 50) -> Sequence[RunSummary]:
        return self.records.list_runs(limit)

    def run_trace(self, run_id: int) -> RunTrace:
        return self.records.run_trace(run_id)

    def list_paths(self) -> Sequence[PathInfo]:
        return self.records.list_paths()

    def save_path(
        self, name: str, waypoints: Sequence[Waypoint], client: str, path_id: int | None = None
    ) -> PathInfo:
        return self.records.save_path(name, waypoints, client, path_id)

    def load_path(self, path_id: int) -> PathInfo:
        return self.records.load_path(path_id)

    def active_params(self) -> ParamSetInfo:
        return self.records.active_params()

    def list_param_sets(self) -> Sequence[ParamSetInfo]:
        return self.records.list_param_sets()

    def save_params(
        self, params: MotionParams, name: str, client: str, provenance: Provenance = Provenance.MANUAL
    ) -> ParamSetInfo:
        return self.records.save_params(params, name, client, provenance)

    def activate_params(self, param_set_id: int, client: str) -> None:
        self.records.activate_params(param_set_id, client)

    def jog_limits(self) -> MotionParams:
        return self.records.jog_limits()

    # -- stored records as the HTTP API shows them (NotFound: no such record) ------------------

    def path_records(self) -> list[PathVersion]:
        return self.records.path_records()

    def path_record(self, path_id: int) -> PathVersion:
        return self.records.path_record(path_id)

    def delete_path(self, path_id: int, client: str) -> None:
        self.records.delete_path(path_id, client)

    def param_set_records(self) -> list[ParamSet]:
        return self.records.param_set_records()

    def param_set_record(self, param_set_id: int) -> ParamSet:
        return self.records.param_set_record(param_set_id)

    def run_records(self, limit: int, kind: str | None = None) -> list[Run]:
        return self.records.run_records(limit, kind)

    def run_record(self, run_id: int) -> Run:
        return self.records.run_record(run_id)

    def samples(self, run_id: int) -> SampleTable:
        return self.records.samples(run_id)

    def event_records(self, limit: int) -> list[Event]:
        return self.records.event_records(limit)

    def export_run(self, run_id: int, fmt: str) -> str | bytes:
        return self.records.export_run(run_id, fmt)

    # -- calibration (Calibrations) ----------------------------------------------------------

    def calibration_executors(self) -> Sequence[str]:
        return self.calibrations.executors()

    def start_calibration(self, config: Mapping[str, Any], client: str) -> int:
        return self.calibrations.start(config, client)

    def calibration(self, job_id: int | None = None) -> dict[str, Any] | None:
        return self.calibrations.latest() if job_id is None else self.calibrations.find(job_id)

    def calibration_job(self, job_id: int) -> dict[str, Any]:
        """Job ``job_id`` as JSON; NoSuchJob if there is none."""
        return self.calibrations.job(job_id)

    def cancel_calibration(self, job_id: int, client: str) -> None:
        self.calibrations.cancel(job_id, client)

    def decide_calibration(self, job_id: int, accept: bool, client: str) -> None:
        self.calibrations.decide(job_id, accept, client)
