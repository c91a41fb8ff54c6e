"""The Runs tab: plan runs and jog sessions (listed apart), replay in 3D (scrub, play/pause with
its state shown, speed 0.25×–8×, loop, step to the next waypoint), overlay of a second run of
the same path with metrics side by side, the colour legend (over the canvas and in the metrics
table), and export links. Replay nodes live in this client's own scene (``/replay/...``), so
every browser scrubs independently."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import viser
from omniball.web.editing import EditRefused
from omniball.web.formatting import export_links_md, metrics_compare_md, metrics_md, run_option, runs_table_md
from omniball.web.gui_util import set_value
from omniball.web.replay import (
    SPEED_BY_LABEL,
    FloatArray,
    LegendEntry,
    advance,
    frame_at,
    measured_xy,
    planned_xy,
    replay_legend,
    speed_label,
    step_to_next,
    stops_passed,
    swatch_md,
    trace_duration_s,
    waypoint_times,
)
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
from omniball.web.teleop import legend_source, run_js

if TYPE_CHECKING:
    from omniball.web.panel_host import PanelHost

NONE = "–"
#: The replay slider's step (s); stops are >= 0.2 s apart, so one step never hides one.
REPLAY_STEP_S = 0.05
EXPORT_FORMATS = ("csv", "mcap")
COLOURS = {"planned": PLANNED_COLOUR, "measured": MEASURED_COLOUR, "overlay": OVERLAY_COLOUR}


class RunsPanel:
    """Run list and the replay of one selected run."""

    def __init__(self, session: PanelHost) -> None:
        self.s = session
        gui = session.gui
        self._runs: dict[str, RunSummary] = {}
        self._trace: RunTrace | None = None
        self._run: RunSummary | None = None
        self._playing = False
        self._stops: FloatArray = np.zeros(0)
        self._overlay_id: int | None = None
        self._nodes: list[viser.SceneNodeHandle] = []
        self._robot_planned: viser.FrameHandle | None = None
        self._robot_measured: viser.FrameHandle | None = None
        self.table = gui.add_markdown("_No runs yet._")
        self.pick = gui.add_dropdown("Run", (NONE,))
        self.replay = gui.add_button("Replay in 3D", icon=viser.Icon.PLAYER_PLAY)
        session.on_click(self.replay, self._load, "Replay failed")
        self.time = gui.add_slider(
            "t (s)", min=0.0, max=1.0, step=REPLAY_STEP_S, initial_value=0.0, disabled=True
        )
        self.time.on_update(lambda _ev: self._place())
        self.state = gui.add_markdown("_no replay loaded_")
        self.play = gui.add_button("Play", disabled=True, icon=viser.Icon.PLAYER_PLAY)
        session.on_click(self.play, self._toggle)
        self.step = gui.add_button("Next waypoint", disabled=True, icon=viser.Icon.PLAYER_TRACK_NEXT)
        session.on_click(self.step, self._step)
        self.speed = gui.add_dropdown("Replay speed", tuple(SPEED_BY_LABEL), initial_value=speed_label(1.0))
        self.speed.on_update(lambda _ev: self._show_state())
        self.loop = gui.add_checkbox("Loop", False)
        self.loop.on_update(lambda _ev: self._show_state())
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
        self._stops = waypoint_times(trace)
        self._overlay_id = None
        scene = self.s.client.scene
        geometry = self.s.service.geometry()
        if run.kind != "jog":  # a jog session's "plan" is the measured pose
            self._nodes.append(self._line("/replay/planned", planned_xy(trace), PLANNED_COLOUR, 0.02))
        self._nodes.append(self._line("/replay/measured", measured_xy(trace), MEASURED_COLOUR, 0.025))
        self._robot_planned = add_robot(scene, "/replay/robot_planned", geometry, GHOST_COLOUR, 0.35)
        self._robot_measured = add_robot(scene, "/replay/robot_measured", geometry, MEASURED_COLOUR, 0.8)
        self._nodes += [self._robot_planned, self._robot_measured]
        duration = trace_duration_s(trace)
        self.time.max = max(round(duration, 2), 0.05)
        set_value(self.time, 0.0)
        self.time.disabled = self.play.disabled = self.clear.disabled = self.step.disabled = False
        same = [k for k, r in self._runs.items() if r.path_name == run.path_name and r.run_id != run.run_id]
        self.compare.options = (NONE, *same)
        set_value(self.compare, NONE)
        self.compare.disabled = not same
        self._show_legend()
        urls = {fmt: self.s.url(self.s.service.export_url(run.run_id, fmt)) for fmt in EXPORT_FORMATS}
        self.exports.content = export_links_md(run.run_id, urls)
        self._playing = True
        self._place()
        self._show_state()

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
        self._overlay_id = None
        if other is not None:
            trace = self.s.service.run_trace(other.run_id)
            self._nodes.append(self._line("/replay/overlay", measured_xy(trace), OVERLAY_COLOUR, 0.03))
            self._overlay_id = other.run_id
        self._show_legend(other)

    def legend(self) -> tuple[LegendEntry, ...]:
        """What the replay draws, in which colour (empty without a replay)."""
        if self._run is None:
            return ()
        return replay_legend(self._run.run_id, self._overlay_id, COLOURS, jog=self._run.kind == "jog")

    def _show_legend(self, other: RunSummary | None = None) -> None:
        """The legend over the canvas, and the swatches in the metrics table's header."""
        run = self._run
        if run is None:
            return
        entries = self.legend()
        run_js(self.s.client, legend_source([{"label": e.label, "colour": e.hex} for e in entries]))
        if other is None:
            self.metrics.content = "  \n".join(swatch_md(e) for e in entries) + "\n\n" + metrics_md(run)
        else:
            self.metrics.content = metrics_compare_md(run, other, (entries[-2].hex, entries[-1].hex))

    def _toggle(self) -> None:
        if self._trace is None:
            return
        if not self._playing and self.time.value >= self.time.max - 1e-9:
            set_value(self.time, 0.0)
        self._playing = not self._playing
        self._show_state()

    def _step(self) -> None:
        """Pause on the next waypoint the plan stops at (the end of the run if none is left)."""
        if self._trace is None:
            return
        self._playing = False
        target = step_to_next(self._stops, float(self.time.value), REPLAY_STEP_S, float(self.time.max))
        set_value(self.time, round(target, 3))
        self._place()
        self._show_state()

    def _show_state(self) -> None:
        """The play button says what it will do; the line above says what the replay does."""
        if self._trace is None:
            text = "_no replay loaded_"
        else:
            speed = self.speed.value
            # Words only: the ⏸ glyph is missing from common fonts (drawn as a box).
            verb = f"**playing** at {speed}" if self._playing else "**paused**"
            loop = " · loop" if self.loop.value else ""
            stops = self._stops
            at = stops_passed(stops, float(self.time.value), REPLAY_STEP_S)
            text = (
                f"{verb}{loop} · {float(self.time.value):.2f} / {self.time.max:.2f} s · "
                f"waypoint stop {at}/{stops.size}"
            )
        with self.s.client.atomic():
            self.play.label = "Pause" if self._playing else "Play"
            self.play.icon = viser.Icon.PLAYER_PAUSE if self._playing else viser.Icon.PLAYER_PLAY
            if text != self.state.content:
                self.state.content = text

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
        if self._run is not None:
            run_js(self.s.client, legend_source([]))
        self._trace = self._run = self._robot_planned = self._robot_measured = None
        self._playing = False
        self._overlay_id = None
        self.time.disabled = self.play.disabled = self.clear.disabled = self.step.disabled = True
        self.compare.disabled = True
        self.metrics.content = self.exports.content = ""
        self._show_state()

    def tick(self, dt_s: float) -> None:
        """Advance playback (called by the page's update loop)."""
        if not self._playing or self._trace is None:
            return
        speed = SPEED_BY_LABEL.get(str(self.speed.value), 1.0)
        t, self._playing = advance(
            float(self.time.value), dt_s, speed, float(self.time.max), bool(self.loop.value)
        )
        set_value(self.time, round(t, 3))
        if not self._playing or int(t * 4) != int((t - dt_s * speed) * 4):
            self._show_state()  # the time in the state line at ~4 Hz of replay time, and at the end
