"""The Path tab: how a click on the view acts (select, or add), the waypoint list, exact
x/y/heading of the selected waypoint, list edits, undo and redo with a line saying what they
do, paper presets (an undoable replace), path files (import/export JSON and CSV), named saved
paths, and the view toggles (follow robot)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import viser
from omniball.planner.state import Pose2D
from omniball.web.editing import PRESETS, EditRefused, WaypointList, parse_number
from omniball.web.formatting import waypoint_table_md
from omniball.web.gui_util import set_value
from omniball.web.path_files import ACCEPT, export_path, import_path

if TYPE_CHECKING:
    from omniball.web.panel_host import PanelHost
    from omniball.web.shared_path import PathSnapshot

NONE_SELECTED = "–"
#: Number-input changes to the same waypoint within this time share one undo step (s).
COALESCE_S = 1.5
#: The follow camera moves when the robot has moved this far (m).
FOLLOW_STEP_M = 0.01
SELECT_MODE_MD = (
    "**Click mode: select.** A click on the view selects the waypoint under it, or only gives "
    "the view the keys. **Shift+click** adds a waypoint, or tick *Add waypoints by clicking*."
)
ADD_MODE_MD = (
    "**Click mode: add.** Every click on the ground adds a waypoint (a click on one selects it). "
    "Untick *Add waypoints by clicking* to stop."
)


def last_edit_md(line: str | None) -> str:
    """The Path tab's line saying what the newest edit, undo or redo did."""
    return f"Last edit: {line}" if line else "_No edits yet._"


class PathPanel:
    """Editing controls of one client (the path itself is shared, see ``ConsolePage.edit``)."""

    def __init__(self, session: PanelHost) -> None:
        self.s = session
        gui = session.gui
        self._last_commit: tuple[int, float] | None = None
        self._paths: dict[str, int] = {}
        self.mode_md = gui.add_markdown(SELECT_MODE_MD)
        self.add_mode = gui.add_checkbox(
            "Add waypoints by clicking", False, hint="Or hold Shift and click the ground"
        )
        self.add_mode.on_update(lambda _ev: self._show_mode())
        gui.add_markdown("Drag a handle's arrows to move it, its ring to turn it.")
        self.table = gui.add_markdown(waypoint_table_md([], None))
        self.selected = gui.add_dropdown("Selected", (NONE_SELECTED,))
        session.on_user_update(self.selected, self._on_select)
        # Text, read when "Set waypoint" is pressed: a browser number field silently drops what
        # it cannot parse ("1e400" became 1400, "nan" a blank), so the page parses and refuses.
        self.x = session.owned(gui.add_text("x (m)", "0"))
        self.y = session.owned(gui.add_text("y (m)", "0"))
        self.heading = session.owned(gui.add_text("heading (°)", "0", hint="kept in (-180°, 180°]"))
        self.set_point = session.owned(gui.add_button("Set waypoint", icon=viser.Icon.CHECK))
        session.on_click(self.set_point, self._on_number, "Waypoint refused")
        self.last_edit = gui.add_markdown(last_edit_md(None))
        self.undo = session.owned(gui.add_button("Undo last edit", icon=viser.Icon.ARROW_BACK_UP))
        session.on_click(self.undo, lambda: self._undo_op("Undo"), "Edit refused")
        self.redo = session.owned(gui.add_button("Redo", icon=viser.Icon.ARROW_FORWARD_UP))
        session.on_click(self.redo, lambda: self._undo_op("Redo"), "Edit refused")
        with gui.add_folder("Insert / delete / reorder"):
            self.ops: dict[str, viser.GuiButtonHandle] = {}
            for op, label, icon in (
                ("Insert", "Insert after selected", viser.Icon.PLUS),
                ("Delete", "Delete selected", viser.Icon.TRASH),
                ("Up", "Move selected up", viser.Icon.ARROW_UP),
                ("Down", "Move selected down", viser.Icon.ARROW_DOWN),
                ("Clear", "Clear all", viser.Icon.CLEAR_ALL),
            ):
                self.ops[op] = session.owned(gui.add_button(label, icon=icon))
                session.on_click(self.ops[op], self._op_action(op), "Edit refused")
        with gui.add_folder("Presets (paper experiments)"):
            self.preset = gui.add_dropdown("Preset", tuple(PRESETS))
            self.load_preset = session.owned(gui.add_button("Load preset", icon=viser.Icon.ROUTE))
            session.on_click(self.load_preset, self._load_preset, "Preset")
        with gui.add_folder("Path files (JSON, CSV)"):
            gui.add_markdown("JSON as `omniball plan` reads it; CSV with the header `x_m,y_m,heading_deg`.")
            self.import_file = session.owned(
                gui.add_upload_button("Import path file", icon=viser.Icon.UPLOAD, mime_type=ACCEPT)
            )
            self.import_file.on_upload(self._on_upload)
            self.export_json = gui.add_button("Export JSON", icon=viser.Icon.DOWNLOAD)
            session.on_click(self.export_json, lambda: self._export("json"), "Export refused")
            self.export_csv = gui.add_button("Export CSV", icon=viser.Icon.DOWNLOAD)
            session.on_click(self.export_csv, lambda: self._export("csv"), "Export refused")
        with gui.add_folder("Saved paths"):
            self.name = gui.add_text("Name", "")
            self.save = session.owned(gui.add_button("Save path", icon=viser.Icon.DEVICE_FLOPPY))
            session.on_click(self.save, self._save, "Save failed")
            self.saved = gui.add_dropdown("Saved", (NONE_SELECTED,))
            self.load = session.owned(gui.add_button("Load path"))
            session.on_click(self.load, self._load, "Load failed")
        with gui.add_folder("View"):
            self.follow = gui.add_checkbox(
                "Follow robot", False, hint="The camera keeps the robot in the middle"
            )
            self.follow.on_update(lambda _ev: self._follow_now())
        self._followed: tuple[float, float] | None = None
        self.refresh_saved()

    # ----- click mode and camera
    @property
    def adding(self) -> bool:
        """Whether a plain click on the ground adds a waypoint (add mode)."""
        return bool(self.add_mode.value)

    def _show_mode(self) -> None:
        self.mode_md.content = ADD_MODE_MD if self.adding else SELECT_MODE_MD

    def _follow_now(self) -> None:
        self._followed = None
        if self.follow.value:
            self.follow_robot(self.s.page.robot_pose())

    def follow_robot(self, pose: Pose2D | None) -> None:
        """With *Follow robot* on, look at the robot keeping the camera's offset and zoom."""
        if not self.follow.value or pose is None:
            return
        here = (pose.x_m, pose.y_m)
        if self._followed is not None and math.dist(here, self._followed) < FOLLOW_STEP_M:
            return
        self._followed = here
        cam = self.s.client.camera
        # viser's position setter moves look_at by the same step: one move keeps the view.
        step = np.array([pose.x_m, pose.y_m, 0.0]) - np.asarray(cam.look_at)
        cam.position = np.asarray(cam.position) + step

    # ----- callbacks
    def _load_preset(self) -> None:
        name = self.preset.value
        before = len(self.s.page.path.snapshot().waypoints)
        self.s.page.load_preset(self.s.key, name)
        if before:
            self._say_replaced("Path replaced")

    def _on_upload(self, ev: viser.GuiEvent[viser.GuiUploadButtonHandle]) -> None:
        self.s.guard(lambda: self._import(ev), "Import refused")

    def _import(self, ev: viser.GuiEvent[viser.GuiUploadButtonHandle]) -> None:
        upload = ev.target.value
        waypoints = import_path(upload.name, upload.content, self.s.page.path.half_size_m)
        self.s.page.replace_path(self.s.key, waypoints, f"file “{upload.name}”")
        self._say_replaced("Path imported")

    def _say_replaced(self, title: str) -> None:
        line = self.s.page.path.snapshot().last_line
        self.s.notify(title, f"{line}. Undo restores it.", error=False)

    def _export(self, kind: str) -> None:
        snap = self.s.page.path.snapshot()
        name, content = export_path(snap.waypoints, snap.path.name if snap.path else None, kind)
        self.s.client.send_file_download(name, content, save_immediately=True)

    def _op_action(self, op: str) -> Callable[[], None]:
        def action() -> None:
            if op == "Clear":
                self._undo_op(op)
            else:
                self._list_op(op)

        return action

    def _on_select(self) -> None:
        value = self.selected.value
        self.s.page.select(None if value == NONE_SELECTED else int(value))

    def _on_number(self) -> None:
        snap = self.s.page.path.snapshot()
        if snap.selected is None:
            raise EditRefused("select a waypoint first (click it or pick it in “Selected”)")
        index = snap.selected
        now = time.monotonic()
        last = self._last_commit
        record = not (last is not None and last[0] == index and now - last[1] < COALESCE_S)
        x = parse_number(self.x.value, f"waypoints[{index}].x_m")
        y = parse_number(self.y.value, f"waypoints[{index}].y_m")
        h = parse_number(self.heading.value, f"waypoints[{index}].heading_deg")

        def change(ed: WaypointList) -> int:
            ed.set(index, x, y, h, record=record)
            return index

        try:
            self.s.page.edit(self.s.key, change)
        except EditRefused:
            self.show(self.s.page.path.snapshot())  # put the inputs back to the stored values
            raise
        self._last_commit = (index, now)

    def _list_op(self, op: str) -> None:
        page, key = self.s.page, self.s.key
        sel = page.path.snapshot().selected
        if op in ("Insert", "Delete", "Up", "Down") and sel is None:
            if op == "Insert" and len(page.path.snapshot().waypoints):
                sel = len(page.path.snapshot().waypoints) - 1
            else:
                raise EditRefused("select a waypoint first (click it or pick it in “Selected”)")
        index = sel if sel is not None else 0
        if op == "Insert":
            page.edit(key, lambda ed: ed.insert_after(index))
        elif op == "Delete":

            def delete(ed: WaypointList) -> int | None:
                ed.delete(index)
                return min(index, len(ed) - 1) if len(ed) else None

            page.edit(key, delete)
        elif op in ("Up", "Down"):
            page.edit(key, lambda ed: ed.move(index, -1 if op == "Up" else 1))

    def _undo_op(self, op: str) -> None:
        page, key = self.s.page, self.s.key
        if op == "Undo":

            def undo(ed: WaypointList) -> None:
                if not ed.undo():
                    raise EditRefused("nothing to undo")

            page.edit(key, undo)
        elif op == "Redo":

            def redo(ed: WaypointList) -> None:
                if not ed.redo():
                    raise EditRefused("nothing to redo")

            page.edit(key, redo)
        elif op == "Clear":
            page.edit(key, lambda ed: ed.clear())

    def _save(self) -> None:
        name = self.name.value.strip()
        if not name:
            raise EditRefused("name = '': type a name for the path first")
        if len(self.s.page.path.snapshot().waypoints) < 2:
            raise EditRefused("waypoints: a saved path needs at least 2 waypoints")
        info = self.s.page.save_path(self.s.key, name)
        self.s.notify("Saved", f"path “{info.name}” version {info.version}", error=False)
        self.s.page.saved_paths_changed()

    def _load(self) -> None:
        label = self.saved.value
        if label not in self._paths:
            raise EditRefused("pick a saved path first")
        self.s.page.load_saved(self.s.key, self._paths[label])

    # ----- page → panel
    def refresh_saved(self) -> None:
        try:
            infos = list(self.s.service.list_paths())
        except Exception as exc:  # shown, not raised: the tab still works without the list
            self.s.notify("Paths unavailable", str(exc))
            return
        self._paths = {f"{p.name} (v{p.version}, {len(p.waypoints)} wp)": p.path_id for p in infos}
        options = (NONE_SELECTED, *self._paths)
        self.saved.options = options

    def show(self, snap: PathSnapshot) -> None:
        rows = [(w.x_m, w.y_m, math.degrees(w.heading_rad)) for w in snap.waypoints]
        self.table.content = waypoint_table_md(rows, snap.selected)
        options = (NONE_SELECTED, *(str(i) for i in range(len(rows))))
        if tuple(self.selected.options) != options:
            self.selected.options = options
        set_value(self.selected, NONE_SELECTED if snap.selected is None else str(snap.selected))
        if snap.selected is not None and snap.selected < len(rows):
            x, y, h = rows[snap.selected]
            set_value(self.x, str(round(x, 4)))
            set_value(self.y, str(round(y, 4)))
            set_value(self.heading, str(round(h, 2)))
        if snap.path is not None and not self.name.value:
            set_value(self.name, snap.path.name)
        self.last_edit.content = last_edit_md(snap.last_line)
        hints = (f"Undo: {snap.undo_label}" if snap.undo_label else "Nothing to undo",
                 f"Redo: {snap.redo_label}" if snap.redo_label else "Nothing to redo")
        if (self.undo.hint, self.redo.hint) != hints:
            self.undo.hint, self.redo.hint = hints
