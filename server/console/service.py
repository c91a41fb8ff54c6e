"""ConsoleService: the one robot service behind the HTTP API and the page (web.service.RobotService).

It owns the storage, the hardware, the control loop and the control lease. Every method is
thread-safe: FastAPI handlers and viser callbacks (a thread pool) call it concurrently.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt
from omniball.drivers.motor_driver import LinkState
from omniball.drivers.protocol import Fault
from omniball.planner.errors import PlannerError
from omniball.planner.geometry import PRESETS, DriveGeometry, preset
from omniball.planner.params import ATOM_GEN2, DofLimits, MotionParams
from omniball.server.calibration.jobs import CalibrationJobs
from omniball.server.console.event_log import EventLog, LinkWatch
from omniball.server.console.events import FaultEvents, fault_flags
from omniball.server.console.ownership import NotOwnerError, Ownership, UnknownLeaseError
from omniball.server.console.records import RecordsMixin
from omniball.server.console.runs import END_TO_STATUS, RunsMixin
from omniball.server.control.hosts import ControlHost, ThreadHost
from omniball.server.control.loop import EndStatus, LoopBusy
from omniball.server.control.process import ProcessHost
from omniball.server.lab.executors import Executor
from omniball.server.lab.live_executor import LiveExecutor
from omniball.server.lab.metrics import sample_columns
from omniball.server.settings import Settings
from omniball.server.storage import Database, EventKind, Provenance, RunKind, RunStatus, StorageError
from omniball.server.storage.lock import acquire as acquire_db_lock
from omniball.web.service import (
    Busy,
    ClientInfo,
    ConsoleStatus,
    EventInfo,
    FaultInfo,
    NotOwner,
    OwnerInfo,
    Rejected,
    RunProgress,
    Takeover,
    UnknownLease,
)

_log = logging.getLogger("omniball.service")


class ConsoleService(RunsMixin, RecordsMixin):
    """See module docstring. ``api_base`` is the HTTP base URL the browser can reach."""

    def __init__(self, settings: Settings, db: Database, *, api_base: str) -> None:
        # One console per database, before anything here writes to it or touches the robot;
        # DatabaseInUse (a StorageError) when another process runs a console on this file.
        self._db_lock = acquire_db_lock(db.path)
        self.settings = settings
        self.db = db
        db.sample_writer().max_buffer_bytes = settings.sample_buffer_bytes
        self._events = EventLog(db)
        self._api_base = api_base.rstrip("/")
        self._lock = threading.RLock()
        self._geometry = preset(settings.geometry)
        self._loop_geometry = self._geometry
        self._geometry_id = self._ensure_geometry(self._geometry)
        self._ensure_factory_params()
        self._last_run_id: int | None = None
        self._ended = threading.Condition(self._lock)
        self._end_status: dict[int, RunStatus] = {}
        self._end_reason: dict[int, str | None] = {}
        self._message = ""
        self.ownership = Ownership(self._ownership_event)
        self.calibrations = CalibrationJobs()
        host_cls = ProcessHost if settings.control == "process" else ThreadHost
        try:
            self.host: ControlHost = host_cls(
                settings, self._geometry, self.jog_limits(), self._rows, self._run_finished
            )
        except BaseException:
            self._db_lock.release()
            raise
        self._link_watch = LinkWatch(
            self.host.driver_status, self._link_changed, on_fault=self._controller_faulted
        )

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        # Only under the database lock (taken in __init__): a run still `running` then belongs
        # to a console that is gone, never to one that is live. Its end is its last stored
        # sample and its metrics come from the stored samples.
        interrupted = self.db.mark_interrupted_runs()
        for rid in interrupted:
            metrics = self._stored_metrics(rid)
            with self.db.transaction():
                self.db.add_run_metrics(rid, metrics)
                self.db.add_event(EventKind.RUN, {"status": "interrupted"}, run_id=rid)
            self.db.compact_samples(rid)  # its short chunks, one per commit, become full ones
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

    def _link_changed(self, up: bool, link: LinkState) -> None:
        """LinkWatch: the link went up or down (debounced); log it once."""
        self._events.add(EventKind.LINK_UP if up else EventKind.LINK_DOWN, {"link": link.value})

    def _controller_faulted(self, faults: Fault) -> None:
        """LinkWatch: the controller latched FAULT. A run logs its own fault when it ends; an idle
        console logs it here, so a fault nobody was driving through is on the record too."""
        if self.host.snapshot().run_id is not None:
            return
        flags = list(fault_flags(faults))
        what = ", ".join(flags) or "no flags"
        self._events.add(
            EventKind.FAULT,
            {"detail": f"controller fault while idle ({what})", "flags": flags, "controller": "FAULT"},
        )

    def _rows(self, run_id: int, block: npt.NDArray[np.float64]) -> None:
        self.db.append_samples(run_id, block)

    # -- setup helpers -----------------------------------------------------------------------

    def _ensure_geometry(self, geometry: DriveGeometry) -> int:
        for g in self.db.list_geometries():
            if g.geometry == geometry.to_json():
                return g.id
        return self.db.create_geometry(geometry.name, geometry.to_json()).id

    def _ensure_factory_params(self) -> None:
        if self.db.active_param_set() is None:
            self.db.create_param_set(
                "ATOM gen-2 (paper §VI)", ATOM_GEN2.to_json(), Provenance.FACTORY, activate=True
            )

    def _ownership_event(self, old: ClientInfo | None, new: ClientInfo | None, why: str) -> None:
        # Readable labels only: the event log is public, the secrets are credentials.
        detail = {"from": old.label if old else None, "to": new.label if new else None, "why": why}
        self.db.add_event(EventKind.OWNERSHIP, detail)

    def _require_owner(self, client: str) -> None:
        try:
            self.ownership.require(client)
        except UnknownLeaseError as exc:
            raise UnknownLease(str(exc)) from None
        except NotOwnerError as exc:
            raise NotOwner(str(exc)) from None

    def client_label(self, client: str) -> str:
        """The readable name of session ``client``; any other string is a name the server
        chose itself (an API e-stop without a lease) and is returned as is."""
        info = self.ownership.info(client)
        return info.label if info is not None else client

    # -- status ------------------------------------------------------------------------------

    def status(self) -> ConsoleStatus:
        snap = self.host.snapshot()
        owner = self.ownership.owner()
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
            last_run_id=self._last_run_id,
            message=snap.last_fault or self._message,
        )

    # -- geometry and limits -----------------------------------------------------------------

    def geometry(self) -> DriveGeometry:
        with self._lock:
            return self._geometry

    def geometry_presets(self) -> Sequence[str]:
        return sorted(PRESETS)

    def set_geometry(self, name: str, client: str) -> None:
        self._require_owner(client)
        try:
            g = preset(name)
        except PlannerError as exc:
            raise Rejected(str(exc)) from None
        if g.motor_count != self._geometry.motor_count:
            raise Rejected(f"geometry = {name!r}: the controller drives {self._geometry.motor_count} motors")
        try:
            self.host.set_geometry(g)
        except LoopBusy as exc:
            raise Busy(str(exc)) from None
        with self._lock:
            self._geometry = g
            self._loop_geometry = g
            self._geometry_id = self._ensure_geometry(g)

    def arena_half_size_m(self) -> float:
        return self.settings.arena_half_size_m

    def jog_limits(self) -> MotionParams:
        active = self.active_params().params
        s = self.settings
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

    def _run_finished(
        self, run_id: int, status: EndStatus, metrics: dict[str, float], reason: str | None
    ) -> None:
        clean = {k: v for k, v in metrics.items() if math.isfinite(v)}
        try:
            self._store_end(run_id, status, clean, reason)
        except Exception as exc:
            # Bookkeeping only: the robot has stopped either way. Waiters are still told below.
            _log.error("run %d ended %s but its record was not updated: %s", run_id, status.value, exc)
        finally:
            with self._ended:
                self._last_run_id = run_id
                self._end_status[run_id] = END_TO_STATUS[status]
                self._end_reason[run_id] = reason
                if len(self._end_status) > 1000:
                    oldest = min(self._end_status)
                    del self._end_status[oldest], self._end_reason[oldest]
                self._ended.notify_all()

    def abort_run(self, client: str) -> None:
        self._require_owner(client)
        if not self.host.abort():
            raise Rejected("no run is in progress")

    def estop(self, client: str) -> None:
        """Stop now, whatever else has failed: the control host first (it zeroes the duty and
        latches the e-stop, and answers within 100 ms; see ProcessHost.estop), then the event,
        queued for the event thread (best effort), so a failing database cannot delay or fail it."""
        try:
            self.host.estop()
        except Exception as exc:
            # ThreadHost: the duty is zeroed before the controller's ESTOP is confirmed, so an
            # unconfirmed ESTOP (a bad link) still leaves the robot stopped; say so in the log.
            _log.error("e-stop: %s", exc)
        self._events.add(EventKind.ESTOP, {"client": self.client_label(client)})

    def clear_estop(self, client: str) -> None:
        self._require_owner(client)
        try:
            self.host.clear_estop()
        except Exception as exc:
            raise Busy(f"cannot clear the e-stop: {exc}") from None
        self.db.add_event(EventKind.ESTOP_CLEAR, {"client": self.client_label(client)})

    def jog(self, vx: float, vy: float, wz: float, client: str, *, received_s: float | None = None) -> None:
        """Jog input, each in [-1, 1]; the first non-zero input opens a jog run. ``received_s``:
        when the input reached the server (time.monotonic()); the dead-man counts from it."""
        for name, v in (("vx", vx), ("vy", vy), ("wz", wz)):
            if not (isinstance(v, int | float) and math.isfinite(v) and -1.0 <= v <= 1.0):
                raise Rejected(f"{name} = {v!r}: must be a number in [-1, 1]")
        self._require_owner(client)
        if self.host.jog(vx, vy, wz, received_s):
            return
        if vx == 0 and vy == 0 and wz == 0:
            return
        snap = self.host.snapshot()
        if snap.estopped:
            raise Busy("the robot is e-stopped; clear the e-stop first")
        if snap.run_id is not None:
            raise Busy(f"run {snap.run_id} is in progress")
        self._arm()
        active = self.db.active_param_set()
        started = False
        with self._lock:
            try:
                # One transaction with starting the loop: a refused jog stores no run.
                with self.db.transaction():
                    run = self.db.start_run(
                        RunKind.JOG,
                        sample_columns=sample_columns(self._geometry.motor_count),
                        param_set_id=active.id if active else None,
                        geometry_id=self._geometry_id,
                        meta={"client": self.client_label(client)},
                    )
                    self._sync_loop_geometry(self.drive_model().geometry)
                    self.host.start_jog(run.id, self.active_params().params)
                    started = True
            except LoopBusy as exc:
                raise Busy(str(exc)) from None
            except StorageError as exc:
                if started:  # the robot may move but its record did not commit: stop it
                    self.host.abort()
                raise Busy(str(exc)) from None
        self.host.jog(vx, vy, wz, received_s)

    def jog_release(self, client: str) -> None:
        if self.ownership.is_owner(client):
            self.host.jog_release()

    # -- ownership ---------------------------------------------------------------------------

    def open_session(self, info: ClientInfo) -> str:
        return self.ownership.open(info)

    def close_session(self, client: str) -> None:
        self.ownership.close(client)

    def has_session(self, client: str) -> bool:
        return self.ownership.info(client) is not None

    def owner(self) -> OwnerInfo | None:
        return self.ownership.owner()

    def take_control(self, client: str) -> None:
        try:
            self.ownership.take(client)
        except UnknownLeaseError as exc:
            raise UnknownLease(str(exc)) from None

    def renew_control(self, client: str) -> None:
        self.ownership.renew(client)

    def release_control(self, client: str) -> None:
        self.ownership.release(client)

    def is_owner(self, client: str) -> bool:
        return self.ownership.is_owner(client)

    def taken_from(self, client: str) -> Takeover | None:
        return self.ownership.taken_from(client)

    def live_executor_factory(self, client: str) -> Callable[[Callable[[], bool]], Executor]:
        """Makes executors that run experiments on this console's robot as ``client``."""

        def make(cancelled: Callable[[], bool]) -> Executor:
            return LiveExecutor(self, client, cancelled=cancelled)

        return make

    def camera_frame(self) -> npt.NDArray[np.uint8] | None:
        """The newest camera frame (RGB preview with detections), or None without a camera."""
        return self.host.camera_frame()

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

    # -- faults and the safety event log (server/console/events.py) ---------------------------

    @functools.cached_property
    def fault_events(self) -> FaultEvents:
        return FaultEvents(self.host, self.db, self._require_owner, self.clear_estop, self.client_label)

    def fault(self) -> FaultInfo | None:
        return self.fault_events.fault()

    def clear_fault(self, client: str) -> None:
        self.fault_events.clear_fault(client)

    def events(self, limit: int = 50) -> Sequence[EventInfo]:
        return self.fault_events.events(limit)
