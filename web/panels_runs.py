"""The Runs tab: stored runs, replay in 3D (scrub + play/pause), overlay of a second run of the
same path with metrics side by side, and export links. Replay nodes live in this client's
own scene (``/replay/...``), so every browser scrubs independently."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import viser
from omniball.web.editing import EditRefused
from omniball.web.formatting import export_links_md, metrics_compare_md, metrics_md, run_option, runs_table_md
from omniball.web.gui_util import set_value
from omniball.web.replay import FloatArray, frame_at, measured_xy, planned_xy, trace_duration_s
from omniball.web.scene import (
    GHOST_COLOUR,
    MEASURED_COLOUR,
    OVERLAY_COLOUR,
    PLANNED_COLOUR,
    Rgb,
    add_robot,
    polyline_segments,
    set_pose,
    thin,
)
from omniball.web.service import RunSummary, RunTrace

if TYPE_CHECKING:
    from omniball.web.session import ClientSession

NONE = "–"
EXPORT_FORMATS = ("csv", "mcap")


class RunsPanel:
    """Run list and the replay of one selected run."""

    def __init__(self, session: ClientSession) -> None:
        self.s = session
        gui = session.gui
        self._runs: dict[str, RunSummary] = {}
        self._trace: RunTrace | None = None
        self._run: RunSummary | None = None
        self._playing = False
        self._nodes: list[viser.SceneNodeHandle] = []
        self._robot_planned: viser.FrameHandle | None = None
        self._robot_measured: viser.FrameHandle | None = None
        self.table = gui.add_markdown("_No runs yet._")
        self.pick = gui.add_dropdown("Run", (NONE,))
        self.replay = gui.add_button("Replay in 3D", icon=viser.Icon.PLAYER_PLAY)
        session.on_click(self.replay, self._load, "Replay failed")
        self.time = gui.add_slider("t (s)", min=0.0, max=1.0, step=0.05, initial_value=0.0, disabled=True)
        self.time.on_update(lambda _ev: self._place())
        self.play = gui.add_button("Play / pause", disabled=True, icon=viser.Icon.PLAYER_PAUSE)
        session.on_click(self.play, self._toggle)
        self.compare = gui.add_dropdown("Overlay run (same path)", (NONE,), disabled=True)
        session.on_user_update(self.compare, self._overlay, "Overlay failed")
        self.clear = gui.add_button("Clear replay", disabled=True)
        session.on_click(self.clear, self._clear)
        self.metrics = gui.add_markdown("")
        self.exports = gui.add_markdown("")
        self.refresh = gui.add_button("Refresh list")
        session.on_click(self.refresh, self._refresh, "Runs unavailable")

    # ----- list
    def _refresh(self) -> None:
        self.show(list(self.s.service.list_runs()))

    def show(self, runs: list[RunSummary]) -> None:
        self.table.content = runs_table_md(runs)
        self._runs = {run_option(r): r for r in runs}
        keep = self.pick.value
        self.pick.options = (NONE, *self._runs) if runs else (NONE,)
        if keep in self._runs:
            set_value(self.pick, keep)
        elif runs:
            set_value(self.pick, run_option(runs[0]))

    # ----- replay
    def _load(self) -> None:
        run = self._runs.get(self.pick.value)
        if run is None:
            raise EditRefused("pick a run first")
        trace = self.s.service.run_trace(run.run_id)
        if trace.t.size < 2:
            raise EditRefused(f"run #{run.run_id} has {trace.t.size} samples: nothing to replay")
        self._clear()
        self._trace, self._run = trace, run
        scene = self.s.client.scene
        geometry = self.s.service.geometry()
        self._nodes.append(self._line("/replay/planned", planned_xy(trace), PLANNED_COLOUR, 0.02))
        self._nodes.append(self._line("/replay/measured", measured_xy(trace), MEASURED_COLOUR, 0.025))
        self._robot_planned = add_robot(scene, "/replay/robot_planned", geometry, GHOST_COLOUR, 0.35)
        self._robot_measured = add_robot(scene, "/replay/robot_measured", geometry, MEASURED_COLOUR, 0.8)
        self._nodes += [self._robot_planned, self._robot_measured]
        duration = trace_duration_s(trace)
        self.time.max = max(round(duration, 2), 0.05)
        set_value(self.time, 0.0)
        self.time.disabled = self.play.disabled = self.clear.disabled = False
        same = [k for k, r in self._runs.items() if r.path_name == run.path_name and r.run_id != run.run_id]
        self.compare.options = (NONE, *same)
        set_value(self.compare, NONE)
        self.compare.disabled = not same
        self.metrics.content = metrics_md(run)
        urls = {fmt: self.s.url(self.s.service.export_url(run.run_id, fmt)) for fmt in EXPORT_FORMATS}
        self.exports.content = export_links_md(run.run_id, urls)
        self._playing = True
        self._place()

    def _line(self, name: str, xy: FloatArray, colour: Rgb, z: float) -> viser.SceneNodeHandle:
        segs = polyline_segments(thin(xy), z)
        if segs.shape[0] == 0:
            segs = np.zeros((1, 2, 3))
        return self.s.client.scene.add_line_segments(
            name, segs.astype(np.float32), colour, thickness=4.0, thickness_units="screen"
        )

    def _overlay(self) -> None:
        other = self._runs.get(self.compare.value)
        if self._run is None:
            return
        for node in self._nodes[:]:
            if node.name == "/replay/overlay":
                node.remove()
                self._nodes.remove(node)
        if other is None:
            self.metrics.content = metrics_md(self._run)
            return
        trace = self.s.service.run_trace(other.run_id)
        self._nodes.append(self._line("/replay/overlay", measured_xy(trace), OVERLAY_COLOUR, 0.03))
        self.metrics.content = metrics_compare_md(self._run, other)

    def _toggle(self) -> None:
        if self._trace is None:
            return
        if not self._playing and self.time.value >= self.time.max - 1e-9:
            set_value(self.time, 0.0)
        self._playing = not self._playing

    def _place(self) -> None:
        trace = self._trace
        if trace is None or self._robot_planned is None or self._robot_measured is None:
            return
        frame = frame_at(trace, float(self.time.value))
        with self.s.client.atomic():
            set_pose(self._robot_planned, frame.planned)
            set_pose(self._robot_measured, frame.measured)

    def _clear(self) -> None:
        for node in self._nodes:
            node.remove()
        self._nodes = []
        self._trace = self._run = self._robot_planned = self._robot_measured = None
        self._playing = False
        self.time.disabled = self.play.disabled = self.clear.disabled = True
        self.compare.disabled = True
        self.metrics.content = self.exports.content = ""

    def tick(self, dt_s: float) -> None:
        """Advance playback (called by the page's update loop)."""
        if not self._playing or self._trace is None:
            return
        t = float(self.time.value) + dt_s
        if t >= self.time.max:
            t, self._playing = float(self.time.max), False
        set_value(self.time, round(t, 3))
