"""The Run tab (mode, Run, Abort, progress, finished-run metrics) and the Preview tab (uPlot
profile charts and the segment table of the plan being edited)."""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any

import viser
from omniball.planner.plan import WaypointMode
from omniball.web.charts import PreviewCharts, empty_preview, preview_data
from omniball.web.formatting import metrics_summary_md, segment_table_md
from omniball.web.gui_util import set_value
from omniball.web.service import RunSummary

if TYPE_CHECKING:
    from omniball.web.session import ClientSession
    from omniball.web.shared_path import PathSnapshot, PlanResult

MODE_LABELS = {WaypointMode.STOP: "stop at waypoints", WaypointMode.BLEND: "blend (waypoint radius)"}
MODE_BY_LABEL = {v: k for k, v in MODE_LABELS.items()}
#: Distance (m) from the robot to waypoint 0 above which the Run tab warns.
START_OFFSET_WARN_M = 0.10


class RunPanel:
    """One-click run of the edited path and what happened."""

    def __init__(self, session: ClientSession) -> None:
        self.s = session
        gui = session.gui
        self.mode = session.owned(gui.add_dropdown("Waypoints", tuple(MODE_LABELS.values())))
        session.on_user_update(self.mode, self._on_mode)
        self.closed_loop = session.owned(
            gui.add_checkbox(
                "Closed loop",
                False,
                hint="Feed the measured pose back (PI on the pose error, at 85 % of the limits); "
                "off: open loop, as in the paper",
            )
        )
        self.plan_line = gui.add_markdown("_no plan yet_")
        self.start_note = gui.add_markdown("")
        self.start = session.owned(
            gui.add_button("Run", color="green", icon=viser.Icon.PLAYER_PLAY, hint="Run the edited path")
        )
        session.on_click(self.start, self._run, "Run refused")
        self.abort = session.owned(gui.add_button("Abort", color="orange", icon=viser.Icon.PLAYER_STOP))
        session.on_click(self.abort, lambda: session.service.abort_run(session.key), "Abort refused")
        self.progress = gui.add_progress_bar(0.0, animated=True)
        self.caption = gui.add_markdown("_idle_")
        self.metrics = gui.add_markdown("_No finished run yet._")
        self._caption = ""

    def _on_mode(self) -> None:
        self.s.page.set_mode(self.s.key, MODE_BY_LABEL[self.mode.value])

    def _run(self) -> None:
        closed = bool(self.closed_loop.value)
        run_id = self.s.page.start_run(self.s.key, closed_loop=closed)
        self.s.notify("Run started", f"run #{run_id} ({'closed' if closed else 'open'} loop)", error=False)

    def show_mode(self, snap: PathSnapshot) -> None:
        set_value(self.mode, MODE_LABELS[snap.mode])

    def show_plan(self, result: PlanResult) -> None:
        if result.plan is None:
            self.plan_line.content = f"_{result.error}_"
        else:
            p = result.plan
            self.plan_line.content = (
                f"Plan: **{p.duration_s:.2f} s**, {len(p.waypoints)} waypoints, {p.mode.value} mode"
            )

    def show_progress(self, value: float | None, caption: str | None) -> None:
        set_value(self.progress, 0.0 if value is None else value)
        text = caption or "_idle_"
        if text != self._caption:
            self._caption = text
            self.caption.content = text

    def show_start_offset(self, offset_m: float | None) -> None:
        """Say so when the robot is away from waypoint 0: the run first drives there."""
        text = (
            f"**Note:** the robot is **{offset_m:.2f} m** from waypoint 0; the run first drives there."
            if offset_m is not None and offset_m > START_OFFSET_WARN_M
            else ""
        )
        if text != self.start_note.content:
            self.start_note.content = text

    def show_metrics(self, run: RunSummary) -> None:
        self.metrics.content = metrics_summary_md(run)


class PreviewPanel:
    """Live profile preview: charts + segment table, updated on every (throttled) replan."""

    def __init__(self, session: ClientSession, container: AbstractContextManager[Any]) -> None:
        self.s = session
        gui = session.gui
        self.summary = gui.add_markdown("_no plan yet_")
        names = tuple(b.name for b in session.service.geometry().balls)
        self.charts = PreviewCharts(gui, container, names)
        self.table = gui.add_markdown("")

    def show(self, result: PlanResult) -> None:
        with self.s.client.atomic():
            if result.plan is None:
                self.summary.content = f"_{result.error}_"
                self.charts.show(empty_preview(self.charts.last.motor_names))
                self.table.content = ""
                return
            plan = result.plan
            sat = int(plan.samples.saturated.sum())
            self.summary.content = (
                f"**{plan.duration_s:.2f} s** · {len(plan.waypoints)} waypoints · {plan.mode.value} · "
                + (f"**{sat} saturated samples (red points)**" if sat else "no saturation")
            )
            self.charts.show(preview_data(plan))
            self.table.content = segment_table_md(plan)
