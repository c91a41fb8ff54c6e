"""The viser operator page: ``ConsolePage(service, host=..., port=...)`` with ``start()``/``stop()``.

One :class:`viser.ViserServer` per page. The scene (robot, ghost, path, trace, waypoint
handles) is shared by every browser; each browser gets its own GUI (a
:class:`~web.session.ClientSession`), because ownership, selection of runs to replay and error
messages are per client. The path being edited is shared and only the owner may change it.
A daemon thread at ~30 Hz reads ``service.status()`` and moves the scene; it also replans the
preview (throttled) and refreshes the GUI text at ~5 Hz.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser

from planner.errors import PlannerError
from planner.plan import Plan, WaypointMode
from planner.waypoints import Waypoint
from web.editing import PRESETS, EditRefused, WaypointList, ground_hit, nearest_waypoint, yaw_from_wxyz
from web.scene import SceneView
from web.service import ConsoleStatus, PathInfo, RobotService, RunSummary, ServiceError
from web.session import ClientSession

log = logging.getLogger(__name__)

UPDATE_HZ = 30.0
GUI_EVERY_TICKS = 6
#: Every ~10 s: renew connected owners' leases (they lapse after 30 s of silence).
LEASE_RENEW_TICKS = 300
#: Every ~1 s: notice a geometry change made outside this page (API, another tool).
GEOMETRY_CHECK_TICKS = 30
#: Minimum time between two preview replans while a waypoint is dragged (s).
REPLAN_MIN_INTERVAL_S = 0.12


@dataclass(frozen=True, slots=True)
class PathSnapshot:
    """The shared editing state as the panels show it."""

    waypoints: tuple[Waypoint, ...]
    selected: int | None
    mode: WaypointMode
    can_undo: bool
    path: PathInfo | None


@dataclass(frozen=True, slots=True)
class PlanResult:
    """The current preview: a plan, or the reason there is none."""

    plan: Plan | None
    error: str | None


def client_key(client_id: int) -> str:
    """The opaque key the service knows this browser by."""
    return f"viser-{client_id}"


class ConsolePage:
    """The operator page. Thread-safe: viser callbacks run in viser's pool."""

    def __init__(self, service: RobotService, *, host: str, port: int) -> None:
        self.service = service
        self._host = host
        self._requested_port = port
        self._server: viser.ViserServer | None = None
        self._scene: SceneView | None = None
        self._lock = threading.RLock()
        self._sessions: dict[int, ClientSession] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._editor = WaypointList(service.arena_half_size_m())
        self._selected: int | None = None
        self._mode = WaypointMode.STOP
        self._path: PathInfo | None = None
        self._plan = PlanResult(None, "add at least 2 waypoints")
        self._plan_dirty = True
        self._plan_at = 0.0
        self._trace_run: int | None = None
        self._trace: list[tuple[float, float]] = []
        self._last_run_id: int | None = None
        self._owner: str | None = None
        self._geometry_name = ""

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
        server.gui.configure_theme(
            control_width="large", show_share_button=False, brand_color=(47, 111, 222)
        )
        server.initial_camera.position = (-2.5, -4.5, 5.0)
        server.initial_camera.look_at = (1.5, 1.0, 0.0)
        geometry = self.service.geometry()
        self._geometry_name = geometry.name
        self._scene = SceneView(server.scene, geometry, self._editor.half_size_m)
        status = self._status()
        self._last_run_id = status.last_run_id if status else None
        self._owner = status.owner if status else None
        server.scene.on_click()(self._on_ground_click)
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
        session = ClientSession(self, client, client_key(client.client_id))
        session.build(self.snapshot(), self.plan_result())
        with self._lock:
            self._sessions[client.client_id] = session

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            session = self._sessions.pop(client.client_id, None)
        # A reload is a new client key, so a closed tab's lease can never be used again.
        if session is not None:
            try:
                self.service.release_control(session.key)
            except ServiceError as exc:
                log.warning("release_control(%s): %s", session.key, exc)

    def _renew_leases(self) -> None:
        """Keep a connected owner's lease alive (the service lets an idle lease lapse).

        RobotService has no renew call, so this re-takes a lease the client already holds;
        a takeover landing between the check and the call would be undone (proposed fix: a
        ``renew_control`` method on the service).
        """
        for s in self.sessions():
            try:
                if self.service.is_owner(s.key):
                    self.service.take_control(s.key)
            except ServiceError as exc:
                log.warning("lease renewal for %s: %s", s.key, exc)

    def sessions(self) -> list[ClientSession]:
        with self._lock:
            return list(self._sessions.values())

    # ----- shared editing state
    def snapshot(self) -> PathSnapshot:
        with self._lock:
            return PathSnapshot(
                self._editor.waypoints, self._selected, self._mode, self._editor.can_undo, self._path
            )

    def plan_result(self) -> PlanResult:
        with self._lock:
            return self._plan

    def require_owner(self, key: str) -> None:
        if not self.service.is_owner(key):
            raise EditRefused("you do not hold control: press “Take control” first")

    def edit(
        self,
        key: str,
        change: Callable[[WaypointList], int | None],
        *,
        rebuild: bool = True,
        loaded: PathInfo | bool | None = False,
    ) -> None:
        """Apply ``change`` to the shared path (owner only); it returns the index to select.

        ``loaded`` is the saved path now being edited (None: an unsaved path; False: unchanged).
        """
        self.require_owner(key)
        with self._lock:
            index = change(self._editor)
            if loaded is not False:
                self._path = loaded if isinstance(loaded, PathInfo) else None
            n = len(self._editor)
            if index is not None:
                self._selected = index
            if self._selected is not None and self._selected >= n:
                self._selected = n - 1 if n else None
            self._plan_dirty = True
            self._plan_at = 0.0
        self._after_edit(rebuild=rebuild)

    def _after_edit(self, *, rebuild: bool) -> None:
        snap = self.snapshot()
        if rebuild and self._scene is not None:
            with self.server.atomic():
                self._scene.rebuild_waypoints(
                    snap.waypoints, snap.selected, self._on_gizmo, self._on_ball_click
                )
        for s in self.sessions():
            s.show_path(snap)

    def select(self, index: int | None) -> None:
        with self._lock:
            n = len(self._editor)
            self._selected = index if index is not None and 0 <= index < n else None
        if self._scene is not None:
            self._scene.select(self._selected)
        snap = self.snapshot()
        for s in self.sessions():
            s.show_path(snap)

    def set_mode(self, key: str, mode: WaypointMode) -> None:
        self.require_owner(key)
        with self._lock:
            self._mode = mode
            self._plan_dirty = True
        snap = self.snapshot()
        for s in self.sessions():
            s.show_path(snap)

    def load_preset(self, key: str, name: str) -> None:
        if name not in PRESETS:
            raise EditRefused(f"preset = {name!r}: must be one of {sorted(PRESETS)}")
        preset = PRESETS[name]

        def load(ed: WaypointList) -> int | None:
            ed.replace_all(preset)
            return None

        self.edit(key, load, loaded=None)

    def load_saved(self, key: str, path_id: int) -> None:
        self.require_owner(key)
        info = self.service.load_path(path_id)

        def load(ed: WaypointList) -> int | None:
            ed.replace_all(info.waypoints)
            return None

        self.edit(key, load, loaded=info)

    def save_path(self, key: str, name: str) -> PathInfo:
        self.require_owner(key)
        snap = self.snapshot()
        path_id = snap.path.path_id if snap.path is not None and snap.path.name == name else None
        info = self.service.save_path(name, snap.waypoints, key, path_id)
        with self._lock:
            self._path = info
        self._after_edit(rebuild=False)
        return info

    def start_run(self, key: str) -> int:
        snap = self.snapshot()
        path_id = snap.path.path_id if snap.path and snap.path.waypoints == snap.waypoints else None
        return self.service.start_run(snap.waypoints, snap.mode, key, path_id)

    def geometry_changed(self) -> None:
        geometry = self.service.geometry()
        self._geometry_name = geometry.name
        if self._scene is not None:
            self._scene.set_geometry(geometry)
        self.params_changed()

    def params_changed(self) -> None:
        with self._lock:
            self._plan_dirty = True
            self._plan_at = 0.0
        for s in self.sessions():
            s.show_params()

    # ----- scene callbacks
    def _session(self, client_id: int | None) -> ClientSession | None:
        with self._lock:
            return self._sessions.get(client_id) if client_id is not None else None

    def _on_ground_click(self, ev: viser.SceneClickEvent) -> None:
        session = self._session(ev.client_id)
        hit = ground_hit(ev.ray_origin, ev.ray_direction)
        if session is None or hit is None:
            return
        near = nearest_waypoint(self.snapshot().waypoints, hit.x_m, hit.y_m)
        if near is not None:
            self.select(near)
            return
        session.guard(lambda: self.edit(session.key, lambda ed: ed.add(hit.x_m, hit.y_m)), "Waypoint refused")

    def _on_ball_click(self, index: int, ev: viser.SceneNodePointerEvent[viser.IcosphereHandle]) -> None:
        self.select(index)

    def _on_gizmo(self, index: int, ev: viser.TransformControlsEvent) -> None:
        session = self._session(ev.client_id)
        if session is None:
            return
        pos, yaw = ev.target.position, yaw_from_wxyz(ev.target.wxyz)
        if not self.service.is_owner(session.key):
            if ev.phase == "start":
                session.notify("Read-only", "you do not hold control: press “Take control” first")
            if ev.phase == "end" and self._scene is not None:
                wps = self.snapshot().waypoints
                if index < len(wps):
                    self._scene.move_waypoint(index, wps[index])
            return

        def change(ed: WaypointList) -> int:
            if ev.phase == "start":
                ed.checkpoint()
            ed.set(index, float(pos[0]), float(pos[1]), math.degrees(yaw), record=False)
            return index

        try:
            self.edit(session.key, change, rebuild=False)
        except EditRefused as exc:
            session.notify("Waypoint refused", str(exc))
            wps = self.snapshot().waypoints
            if self._scene is not None and index < len(wps):
                self._scene.move_waypoint(index, wps[index])
        if ev.phase != "update" and self._scene is not None:
            self._scene.select(index)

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
            with self.server.atomic():
                scene.show_robot(status.pose)
                # A jog session is a run too, but its "planned" pose is the measured one.
                run = status.run
                scene.show_ghost(run.planned_pose if run is not None and run.kind != "jog" else None)
                self._follow_trace(status, scene)
        self._maybe_replan()
        for s in self.sessions():
            s.tick_replay(dt)
        if status is None or tick % GUI_EVERY_TICKS:
            return
        if tick % LEASE_RENEW_TICKS == 0:
            self._renew_leases()
        if tick % GEOMETRY_CHECK_TICKS == 0 and self.service.geometry().name != self._geometry_name:
            self.geometry_changed()
        if status.owner != self._owner:
            self._owner = status.owner
            for s in self.sessions():
                s.apply_ownership()
        if status.last_run_id != self._last_run_id:
            self._last_run_id = status.last_run_id
            self._run_finished(status.last_run_id)
        for s in self.sessions():
            s.show_status(status)

    def _follow_trace(self, status: ConsoleStatus, scene: SceneView) -> None:
        run = status.run
        if run is None or status.pose is None:
            return
        if run.run_id != self._trace_run:
            self._trace_run, self._trace = run.run_id, []
        p = (status.pose.x_m, status.pose.y_m)
        if not self._trace or math.dist(self._trace[-1], p) > 0.01:
            self._trace.append(p)
            if len(self._trace) % 3 == 0 or len(self._trace) < 3:
                scene.show_measured(np.array(self._trace))

    def _run_finished(self, run_id: int | None) -> None:
        runs: list[RunSummary] = []
        try:
            runs = list(self.service.list_runs())
            if run_id is not None and self._scene is not None:
                trace = self.service.run_trace(run_id)
                xy = np.column_stack([trace.measured_x, trace.measured_y])
                self._scene.show_measured(xy[np.isfinite(xy).all(axis=1)])
        except ServiceError as exc:
            log.warning("run %s: %s", run_id, exc)
        latest = next((r for r in runs if r.run_id == run_id and r.kind != "jog"), None)
        for s in self.sessions():
            s.show_runs(runs, latest)

    def _maybe_replan(self) -> None:
        with self._lock:
            if not self._plan_dirty or time.monotonic() - self._plan_at < REPLAN_MIN_INTERVAL_S:
                return
            self._plan_dirty = False
            self._plan_at = time.monotonic()
            waypoints, mode = self._editor.waypoints, self._mode
        result = self._compute_plan(waypoints, mode)
        with self._lock:
            self._plan = result
        if self._scene is not None:
            if result.plan is not None:
                self._scene.show_planned(np.column_stack([result.plan.x, result.plan.y]))
            else:
                self._scene.show_planned(np.array([[w.x_m, w.y_m] for w in waypoints]).reshape(-1, 2))
        for s in self.sessions():
            s.show_plan(result)

    def _compute_plan(self, waypoints: tuple[Waypoint, ...], mode: WaypointMode) -> PlanResult:
        if len(waypoints) < 2:
            return PlanResult(None, "add at least 2 waypoints to see the profile")
        try:
            return PlanResult(self.service.plan(waypoints, mode), None)
        except (ServiceError, PlannerError) as exc:
            return PlanResult(None, str(exc))
