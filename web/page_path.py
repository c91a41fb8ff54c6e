"""Editing the page's shared path: the owner-only edits the panels ask for, and the scene's
waypoint handles (a click on the ground selects or adds, a gizmo drag moves, a ball click
selects). :class:`PathEditing` is a part of :class:`omniball.web.page.ConsolePage`, which
provides what it declares (the service, the shared path, the scene and the sessions); every
edit goes to the shared path, then redraws the handles and every session's path panel.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from collections.abc import Callable, Sequence

import viser
from omniball.planner.plan import WaypointMode
from omniball.planner.waypoints import Waypoint
from omniball.web.editing import (
    PRESETS,
    CameraView,
    EditRefused,
    WaypointList,
    ground_hit,
    nearest_on_screen,
    nearest_waypoint,
    yaw_from_wxyz,
)
from omniball.web.scene import SceneView
from omniball.web.service import PathInfo, RobotService
from omniball.web.session import ClientSession
from omniball.web.shared_path import KEEP, Keep, PathSnapshot, SharedPath


class PathEditing:
    """The page's path editing (owner only) and its scene callbacks. Thread-safe as the page is."""

    service: RobotService
    path: SharedPath
    _scene: SceneView | None

    @property
    @abstractmethod
    def server(self) -> viser.ViserServer: ...

    @abstractmethod
    def sessions(self) -> list[ClientSession]: ...

    @abstractmethod
    def _session(self, client_id: int | None) -> ClientSession | None: ...

    # ----- shared path (owner only) → scene + every session
    def require_owner(self, key: str) -> None:
        if not self.service.is_owner(key):
            raise EditRefused("you do not hold control: press “Take control” first")

    def edit(
        self, key: str, change: Callable[[WaypointList], int | None], *, loaded: PathInfo | Keep | None = KEEP
    ) -> None:
        """Apply ``change`` to the shared path (owner only) and redraw the handles."""
        self.require_owner(key)
        self._show_path(self.path.edit(change, loaded=loaded), rebuild=True)

    def _show_path(self, snap: PathSnapshot, *, rebuild: bool) -> None:
        if rebuild and self._scene is not None:
            with self.server.atomic():
                self._scene.rebuild_waypoints(
                    snap.waypoints, snap.selected, self._on_gizmo, self._on_ball_click
                )
        for s in self.sessions():
            s.show_path(snap)

    def select(self, index: int | None) -> None:
        snap = self.path.select(index)
        if self._scene is not None:
            self._scene.select(snap.selected)
        self._show_path(snap, rebuild=False)

    def set_mode(self, key: str, mode: WaypointMode) -> None:
        self.require_owner(key)
        self._show_path(self.path.set_mode(mode), rebuild=False)

    def load_preset(self, key: str, name: str) -> None:
        if name not in PRESETS:
            raise EditRefused(f"preset = {name!r}: must be one of {sorted(PRESETS)}")
        self.replace_path(key, PRESETS[name], f"preset “{name}”")

    def load_saved(self, key: str, path_id: int) -> None:
        self.require_owner(key)
        info = self.service.load_path(path_id)
        self.replace_path(key, info.waypoints, f"saved path “{info.name}” v{info.version}", loaded=info)

    def replace_path(
        self, key: str, waypoints: Sequence[Waypoint], source: str, *, loaded: PathInfo | None = None
    ) -> None:
        """Replace the whole path (one undo step whose line names ``source``)."""

        def load(ed: WaypointList) -> int | None:
            ed.replace_all(waypoints, source)
            return None

        self.edit(key, load, loaded=loaded)

    def save_path(self, key: str, name: str) -> PathInfo:
        self.require_owner(key)
        snap = self.path.snapshot()
        # Saving under an existing name stores a new version of that path.
        path_id = snap.path.path_id if snap.path is not None and snap.path.name == name else None
        if path_id is None:
            path_id = next((p.path_id for p in self.service.list_paths() if p.name == name), None)
        info = self.service.save_path(name, snap.waypoints, key, path_id)
        self._show_path(self.path.set_loaded(info), rebuild=False)
        return info

    # ----- scene callbacks

    def _on_ground_click(self, ev: viser.SceneClickEvent) -> None:
        """A click on a waypoint (within 20 px of where it is drawn, or PICK_RADIUS_M) selects
        it; elsewhere it adds one only in add mode or with Shift (else it just gave the view
        the keys)."""
        session = self._session(ev.client_id)
        hit = ground_hit(ev.ray_origin, ev.ray_direction)
        if session is None or hit is None:
            return
        wps = self.path.snapshot().waypoints
        cam = ev.client.camera
        view = CameraView.of(cam.position, cam.wxyz, cam.fov, cam.image_width, cam.image_height)
        near = nearest_on_screen(wps, view, ev.screen_pos)
        if near is None:  # a far camera: never less than PICK_RADIUS_M on the ground
            near = nearest_waypoint(wps, hit.x_m, hit.y_m)
        if near is not None:
            self.select(near)
            return
        if ev.modifier == "shift" or session.path.adding:
            add = lambda ed: ed.add(hit.x_m, hit.y_m)  # noqa: E731
            session.guard(lambda: self.edit(session.key, add), "Waypoint refused")

    def _on_ball_click(self, index: int, ev: viser.SceneNodePointerEvent[viser.IcosphereHandle]) -> None:
        self.select(index)

    def _restore_handle(self, index: int) -> None:
        wps = self.path.snapshot().waypoints
        if self._scene is not None and index < len(wps):
            self._scene.move_waypoint(index, wps[index])

    def _on_gizmo(self, index: int, ev: viser.TransformControlsEvent) -> None:
        session = self._session(ev.client_id)
        if session is None:
            return
        if not self.service.is_owner(session.key):
            if ev.phase == "start":
                session.notify("Read-only", "you do not hold control: press “Take control” first")
            if ev.phase == "end":
                self._restore_handle(index)
            return
        pos, heading_deg = ev.target.position, math.degrees(yaw_from_wxyz(ev.target.wxyz))

        def change(ed: WaypointList) -> int:
            if ev.phase == "start":
                ed.start_drag(index)  # one undo step per drag, named when it ends
            ed.set(index, float(pos[0]), float(pos[1]), heading_deg, record=False)
            if ev.phase == "end":
                ed.end_drag(index)  # "moved waypoint 3: heading 90.0° → 86.7°"
            return index

        try:
            snap = self.path.drag(change) if ev.phase == "update" else self.path.edit(change)
        except EditRefused as exc:
            session.notify("Waypoint refused", str(exc))
            self._restore_handle(index)
            return
        if ev.phase != "update" and self._scene is not None:
            self._scene.select(index)
        self._show_path(snap, rebuild=False)
