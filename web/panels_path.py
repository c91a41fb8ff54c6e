"""The Path tab: waypoint list, exact x/y/heading of the selected waypoint, list edits, undo,
paper presets and named saved paths."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import viser
from omniball.web.editing import PRESETS, EditRefused, WaypointList, parse_number
from omniball.web.formatting import waypoint_table_md
from omniball.web.gui_util import set_value

if TYPE_CHECKING:
    from omniball.web.session import ClientSession
    from omniball.web.shared_path import PathSnapshot

NONE_SELECTED = "–"
#: Number-input changes to the same waypoint within this time share one undo step (s).
COALESCE_S = 1.5


class PathPanel:
    """Editing controls of one client (the path itself is shared, see ``ConsolePage.edit``)."""

    def __init__(self, session: ClientSession) -> None:
        self.s = session
        gui = session.gui
        self._last_commit: tuple[int, float] | None = None
        self._paths: dict[str, int] = {}
        gui.add_markdown("Click the ground to add a waypoint; drag a handle to move it (ring = heading).")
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
        self.undo = session.owned(gui.add_button("Undo last edit", icon=viser.Icon.ARROW_BACK_UP))
        session.on_click(self.undo, lambda: self._undo_op("Undo"), "Edit refused")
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
            session.on_click(
                self.load_preset, lambda: session.page.load_preset(session.key, self.preset.value), "Preset"
            )
        with gui.add_folder("Saved paths"):
            self.name = gui.add_text("Name", "")
            self.save = session.owned(gui.add_button("Save path", icon=viser.Icon.DEVICE_FLOPPY))
            session.on_click(self.save, self._save, "Save failed")
            self.saved = gui.add_dropdown("Saved", (NONE_SELECTED,))
            self.load = session.owned(gui.add_button("Load path"))
            session.on_click(self.load, self._load, "Load failed")
        self.refresh_saved()

    # ----- callbacks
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
        for other in self.s.page.sessions():
            other.path.refresh_saved()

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
