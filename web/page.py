"""The viser operator page: ``ConsolePage(service, host=..., port=...)`` with ``start()``/``stop()``.

One :class:`viser.ViserServer` per page. The scene (robot, ghost, path, trace, waypoint
handles) is shared by every browser; each browser gets its own GUI (a
:class:`~web.session.ClientSession`), because ownership, replay and error messages are per
client. The path being edited (:class:`~web.shared_path.SharedPath`) is shared and only the
owner may change it (the page's :class:`~web.page_path.PathEditing`). A daemon thread at
~30 Hz reads ``service.status()`` and moves the scene; it also replans the preview (throttled)
and refreshes the GUI text at ~5 Hz.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time

import numpy as np
import viser
from omniball.planner.state import Pose2D
from omniball.web.chart_export import ChartTable
from omniball.web.floor_plan import FloorPlan
from omniball.web.footprint import footprint_poses
from omniball.web.live_run import LiveData, LiveRunFeed
from omniball.web.page_path import PathEditing
from omniball.web.safety_feed import SafetyFeed
from omniball.web.scene import MeasuredTrace, SceneView
from omniball.web.service import (
    ClientInfo,
    ClientKind,
    ConsoleStatus,
    RobotService,
    RunSummary,
    ServiceError,
)
from omniball.web.session import ClientSession
from omniball.web.shared_path import PlanResult, SharedPath
from omniball.web.urls import browser_host, remote_address

log = logging.getLogger(__name__)

UPDATE_HZ = 30.0
#: GUI text and progress every 6th tick (~5 Hz).
GUI_EVERY_TICKS = 6
#: Camera preview at about 2 Hz (the image is resent whole each time).
CAMERA_EVERY_TICKS = 15
#: Calibration job progress at about 2 Hz (the service call is cheap; unchanged jobs are not resent).
CALIBRATION_EVERY_TICKS = 15
#: Every ~10 s: renew connected owners' leases (the service lets an idle lease lapse).
LEASE_RENEW_TICKS = 300
#: Every ~1 s: notice a geometry change made outside this page.
GEOMETRY_CHECK_TICKS = 30


class ConsolePage(PathEditing):
    """The operator page. Thread-safe: viser callbacks run in viser's pool. Its path editing
    (the owner-only edits and the waypoint handles' callbacks) is :class:`PathEditing`."""

    def __init__(
        self, service: RobotService, *, host: str, port: int, floor_plan: FloorPlan | None = None
    ) -> None:
        self.service = service
        #: Drawn under the grid (settings ``floor_plan``, checked where the settings enter).
        self.floor_plan = floor_plan
        self.path = SharedPath(service.arena_half_size_m())
        self._host = host
        self._requested_port = port
        self._server: viser.ViserServer | None = None
        self._scene: SceneView | None = None
        self._lock = threading.RLock()
        self._sessions: dict[int, ClientSession] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._trace = MeasuredTrace()
        self._last_run_id: int | None = None
        self._owner: tuple[str | None, float | None] = (None, None)
        self._browsers = itertools.count(1)
        self._geometry_name = ""
        self._camera_image: viser.GuiImageHandle | None = None
        #: The fault and the event log, polled once for every session.
        self.safety = SafetyFeed(service)
        self._robot_pose: Pose2D | None = None
        #: The live run view's samples (one per status read while a plan run drives).
        self.live = LiveRunFeed()

    # ----- lifecycle
    @property
    def port(self) -> int:
        """The port viser listens on (after ``start()``; viser moves up if it is taken)."""
        return self._server.get_port() if self._server is not None else self._requested_port

    @property
    def server(self) -> viser.ViserServer:
        if self._server is None:
            raise RuntimeError("ConsolePage.start() has not been called")
        return self._server

    def start(self) -> None:
        """Create the viser server, the shared scene and the update thread."""
        server = viser.ViserServer(
            host=self._host, port=self._requested_port, label="omniball", verbose=False
        )
        self._server = server
        server.gui.configure_theme(control_width="large", show_share_button=False, brand_color=(47, 111, 222))
        server.initial_camera.position = (-0.9, -3.1, 3.1)
        server.initial_camera.look_at = (1.4, 1.0, 0.0)
        geometry = self.service.geometry()
        self._geometry_name = geometry.name
        self.live = LiveRunFeed(tuple(b.name for b in geometry.balls))
        self._scene = SceneView(server.scene, geometry, self.path.half_size_m)
        if self.floor_plan is not None:
            self._scene.show_floor_plan(self.floor_plan)
        status = self._status()
        self._last_run_id = status.last_run_id if status else None
        self._owner = (status.owner, status.owner_since_s) if status else (None, None)
        server.scene.on_click()(self._on_ground_click)
        server.scene.on_click(modifier="shift")(self._on_ground_click)  # Shift+click adds
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        self._thread = threading.Thread(target=self._loop, name="omniball-page", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._server is not None:
            self._server.stop()

    def _on_connect(self, client: viser.ClientHandle) -> None:
        # Each tab gets its own server-issued lease secret; it is never shown, only sent to
        # this browser inside its jog socket and pad URLs.
        info = ClientInfo(f"browser {next(self._browsers)}", ClientKind.PAGE, remote_address(client))
        session = ClientSession(self, client, self.service.open_session(info), browser_host(client))
        session.build(self.path.snapshot(), self.path.plan_result())
        with self._lock:
            self._sessions[client.client_id] = session

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            session = self._sessions.pop(client.client_id, None)
        # A reload is a new session, so a closed tab's lease secret is refused from now on.
        if session is not None:
            try:
                self.service.close_session(session.key)
            except ServiceError as exc:
                log.warning("close_session: %s", exc)

    def sessions(self) -> list[ClientSession]:
        with self._lock:
            return list(self._sessions.values())

    def _session(self, client_id: int | None) -> ClientSession | None:
        with self._lock:
            return self._sessions.get(client_id) if client_id is not None else None

    def _renew_leases(self) -> None:
        """Keep a connected owner's lease alive (the service lets an idle lease lapse). A
        renewal never takes the lease back from a client that took it over meanwhile."""
        for s in self.sessions():
            try:
                self.service.renew_control(s.key)
            except ServiceError as exc:
                log.warning("lease renewal: %s", exc)

    # ----- the robot, runs and settings → every session
    def robot_pose(self) -> Pose2D | None:
        """The robot's pose as the page last read it."""
        return self._robot_pose

    def start_run(self, key: str, closed_loop: bool = False) -> int:
        snap = self.path.snapshot()
        path_id = snap.path.path_id if snap.path and snap.path.waypoints == snap.waypoints else None
        return self.service.start_run(snap.waypoints, snap.mode, key, path_id, closed_loop=closed_loop)

    def geometry_changed(self) -> None:
        geometry = self.service.geometry()
        self._geometry_name = geometry.name
        if self._scene is not None:
            self._scene.set_geometry(geometry)
        self.params_changed()

    def params_changed(self) -> None:
        self.path.invalidate()
        for s in self.sessions():
            s.show_params()

    def ownership_changed(self) -> None:
        for s in self.sessions():
            s.apply_ownership()

    def saved_paths_changed(self) -> None:
        for s in self.sessions():
            s.path.refresh_saved()

    # ----- update loop
    def _status(self) -> ConsoleStatus | None:
        try:
            return self.service.status()
        except Exception:  # the loop must survive a failing backend
            log.exception("status() failed")
            return None

    def _loop(self) -> None:
        period = 1.0 / UPDATE_HZ
        tick = 0
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            dt, last = now - last, now
            try:
                self._tick(tick, dt)
            except Exception:
                log.exception("page update failed")
            tick += 1
            self._stop.wait(max(0.0, period - (time.monotonic() - now)))

    def _tick(self, tick: int, dt: float) -> None:
        status = self._status()
        scene = self._scene
        if status is not None and scene is not None:
            self._robot_pose = status.pose
            with self.server.atomic():
                scene.show_robot(status.pose)
                # A jog session is a run too, but its "planned" pose is the measured one.
                run = status.run
                scene.show_ghost(run.planned_pose if run is not None and run.kind != "jog" else None)
                self._trace.follow(status, scene)
        if status is not None:
            self.live.feed(status, self._show_live)
        result = self.path.replan(self.service.plan)
        if result is not None:
            self._show_plan(result)
        for s in self.sessions():
            s.tick_replay(dt)
            s.path.follow_robot(self._robot_pose)
        if tick % CAMERA_EVERY_TICKS == 0:
            self._show_camera()
        if tick % CALIBRATION_EVERY_TICKS == 0:
            self._show_calibration()
        if status is None or tick % GUI_EVERY_TICKS:
            return
        if tick % LEASE_RENEW_TICKS == 0:
            self._renew_leases()
        if tick % GEOMETRY_CHECK_TICKS == 0 and self.service.geometry().name != self._geometry_name:
            self.geometry_changed()
        if (status.owner, status.owner_since_s) != self._owner:
            self._owner = (status.owner, status.owner_since_s)
            for s in self.sessions():
                s.apply_ownership()
        if status.last_run_id != self._last_run_id:
            self._last_run_id = status.last_run_id
            self._run_finished(status.last_run_id)
        for s in self.sessions():
            s.show_status(status)
        self.safety.tick(self.sessions())

    def _show_live(self, data: LiveData, driving: bool) -> None:
        for s in self.sessions():
            s.run.show_live(data, driving)

    def live_table(self) -> ChartTable:
        """Every sample of the current (or last) plan run, for the CSV export."""
        return self.live.buffer.data(max_points=None).table()

    def _show_camera(self) -> None:
        """The newest overhead-camera frame with detections (only when a camera is in use)."""
        frame = self.service.camera_frame()
        if frame is None:
            return
        if self._camera_image is None:
            self._camera_image = self.server.gui.add_image(frame, label="Overhead camera", format="jpeg")
        else:
            self._camera_image.image = frame

    def _show_calibration(self) -> None:
        """The newest calibration job in every session's Calibrate tab."""
        try:
            job = self.service.calibration()
        except ServiceError as exc:
            log.warning("calibration(): %s", exc)
            return
        for s in self.sessions():
            s.show_calibration(job)

    def _show_plan(self, result: PlanResult) -> None:
        if self._scene is not None:
            wps = self.path.snapshot().waypoints
            if result.plan is not None:
                p = result.plan.samples
                self._scene.show_planned(np.column_stack([p.x_m, p.y_m]))
                self._scene.show_footprints(footprint_poses(p.t_s, p.x_m, p.y_m, p.heading_rad, wps))
            else:
                self._scene.show_planned(np.array([[w.x_m, w.y_m] for w in wps]).reshape(-1, 2))
                self._scene.show_footprints(footprint_poses(*(np.zeros(0),) * 4, wps) if wps else None)
        for s in self.sessions():
            s.show_plan(result)

    def _run_finished(self, run_id: int | None) -> None:
        runs: list[RunSummary] = []
        try:
            runs = list(self.service.list_runs())
            finished = next((r for r in runs if r.run_id == run_id), None)
            if finished is not None and finished.kind != "jog" and self._scene is not None:
                trace = self.service.run_trace(finished.run_id)
                xy = np.column_stack([trace.measured_x, trace.measured_y])
                self._scene.show_measured(xy[np.isfinite(xy).all(axis=1)])
        except ServiceError as exc:
            log.warning("run %s: %s", run_id, exc)
        latest = next((r for r in runs if r.run_id == run_id and r.kind != "jog"), None)
        for s in self.sessions():
            s.show_runs(runs, latest)
