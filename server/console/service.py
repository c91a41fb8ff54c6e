"""ConsoleService: the one robot service behind the HTTP API and the page (web.service.RobotService).

It is composed of small parts with explicit dependencies, built by the composition root
(``omniball.server.app.open_console``, see :class:`ConsoleParts`): the control lease, the
stored records, the runs (also the robot session live executors use) and their ends, the
e-stop and jog controls, the faults and safety log, and the calibration jobs. The service keeps
the lifecycle, the status and the URLs; every other method *is* its part's method (a
:class:`_Forward`: same signature, same docstring, no second body). Every method is
thread-safe: FastAPI handlers and viser callbacks (a thread pool) call it concurrently.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Concatenate, Generic, ParamSpec, Self, TypeVar, overload

from omniball.drivers.protocol import counts_to_duty
from omniball.planner.geometry import PRESETS
from omniball.server.console.calibrations import Calibrations
from omniball.server.console.controls import Controls
from omniball.server.console.event_log import EventLog, LinkWatch
from omniball.server.console.events import FaultEvents
from omniball.server.console.ownership import Ownership
from omniball.server.console.records import Records
from omniball.server.console.run_ledger import RunLedger
from omniball.server.console.runs import Runs
from omniball.server.control.hosts import ControlHost
from omniball.server.settings import Settings
from omniball.server.storage import Database
from omniball.server.storage.lock import DatabaseLock
from omniball.web.service import ConsoleStatus, RunProgress

_P = ParamSpec("_P")
_R = TypeVar("_R")


class _Forward(Generic[_P, _R]):
    """A facade method that is a part's method: ``_Forward("runs", Runs.plan)`` on the class
    makes ``service.plan`` the bound ``service.runs.plan``, typed with its signature (so the
    facade still satisfies ``RobotService`` and ``RobotSession`` for the type checker)."""

    def __init__(self, part: str, method: Callable[Concatenate[Any, _P], _R]) -> None:
        self._part = part
        self._name = method.__name__
        self.__doc__ = method.__doc__

    @overload
    def __get__(self, obj: None, owner: type[object]) -> Self: ...
    @overload
    def __get__(self, obj: object, owner: type[object]) -> Callable[_P, _R]: ...
    def __get__(self, obj: object | None, owner: type[object]) -> Self | Callable[_P, _R]:
        if obj is None:
            return self
        method: Callable[_P, _R] = getattr(getattr(obj, self._part), self._name)
        return method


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

    # -- stopping and jogging (Controls); the camera (the control host) -----------------------

    abort_run = _Forward("controls", Controls.abort_run)
    estop = _Forward("controls", Controls.estop)
    clear_estop = _Forward("controls", Controls.clear_estop)
    jog = _Forward("controls", Controls.jog)
    jog_release = _Forward("controls", Controls.jog_release)
    camera_frame = _Forward("host", ControlHost.camera_frame)

    # -- the control lease (Ownership) ---------------------------------------------------------

    open_session = _Forward("lease", Ownership.open)
    close_session = _Forward("lease", Ownership.close)
    owner = _Forward("lease", Ownership.owner)
    require_owner = _Forward("lease", Ownership.require)
    take_control = _Forward("lease", Ownership.take)
    renew_control = _Forward("lease", Ownership.renew)
    release_control = _Forward("lease", Ownership.release)
    is_owner = _Forward("lease", Ownership.is_owner)
    taken_from = _Forward("lease", Ownership.taken_from)

    def has_session(self, client: str) -> bool:
        return self.lease.info(client) is not None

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

    fault = _Forward("fault_events", FaultEvents.fault)
    clear_fault = _Forward("fault_events", FaultEvents.clear_fault)
    events = _Forward("fault_events", FaultEvents.events)

    # -- geometry, plans and runs (Runs; also the robot session of live executors) --------------

    geometry = _Forward("runs", Runs.geometry)
    set_geometry = _Forward("runs", Runs.set_geometry)
    drive_model = _Forward("runs", Runs.drive_model)
    plan = _Forward("runs", Runs.plan)
    check_spec = _Forward("runs", Runs.check_spec)
    start_run = _Forward("runs", Runs.start_run)
    start_spec = _Forward("runs", Runs.start_spec)
    wait_run = _Forward("runs", Runs.wait_run)
    end_reason = _Forward("runs", Runs.end_reason)
    robot_label = _Forward("runs", Runs.robot_label)
    measured_pose = _Forward("runs", Runs.measured_pose)
    stop_run = _Forward("runs", Runs.stop_run)

    def geometry_presets(self) -> Sequence[str]:
        return sorted(PRESETS)

    def arena_half_size_m(self) -> float:
        return self.settings.arena_half_size_m

    # -- stored records (Records), also as the HTTP API shows them (NotFound: no such record) --

    list_runs = _Forward("records", Records.list_runs)
    run_trace = _Forward("records", Records.run_trace)
    list_paths = _Forward("records", Records.list_paths)
    save_path = _Forward("records", Records.save_path)
    load_path = _Forward("records", Records.load_path)
    active_params = _Forward("records", Records.active_params)
    list_param_sets = _Forward("records", Records.list_param_sets)
    save_params = _Forward("records", Records.save_params)
    activate_params = _Forward("records", Records.activate_params)
    jog_limits = _Forward("records", Records.jog_limits)
    path_records = _Forward("records", Records.path_records)
    path_record = _Forward("records", Records.path_record)
    delete_path = _Forward("records", Records.delete_path)
    param_set_records = _Forward("records", Records.param_set_records)
    param_set_record = _Forward("records", Records.param_set_record)
    run_records = _Forward("records", Records.run_records)
    run_record = _Forward("records", Records.run_record)
    samples = _Forward("records", Records.samples)
    event_records = _Forward("records", Records.event_records)
    export_run = _Forward("records", Records.export_run)

    # -- calibration (Calibrations) ----------------------------------------------------------

    calibration_executors = _Forward("calibrations", Calibrations.executors)
    start_calibration = _Forward("calibrations", Calibrations.start)
    calibration_job = _Forward("calibrations", Calibrations.job)
    cancel_calibration = _Forward("calibrations", Calibrations.cancel)
    decide_calibration = _Forward("calibrations", Calibrations.decide)

    def calibration(self, job_id: int | None = None) -> dict[str, Any] | None:
        return self.calibrations.latest() if job_id is None else self.calibrations.find(job_id)
