"""The Run tab (mode, Run, Abort, progress, the live run view, finished-run metrics) and the
profile preview (uPlot profile charts and the segment table of the plan being edited, on the Run
and the Path tab). Every chart group exports as PNG (drawn in the browser) and CSV (units in
the headers)."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import TYPE_CHECKING, Any

import viser
from omniball.planner.plan import WaypointMode
from omniball.web.chart_export import ChartTable, export_png_source
from omniball.web.charts import PREVIEW_TITLES, PreviewCharts, empty_preview, preview_data
from omniball.web.editing import EditRefused
from omniball.web.formatting import metrics_summary_md, segment_table_md
from omniball.web.gui_util import set_value
from omniball.web.live_run import LIVE_TITLES, LiveData, LiveRunCharts, live_caption
from omniball.web.service import RunSummary
from omniball.web.teleop import run_js

if TYPE_CHECKING:
    from omniball.web.panel_host import PanelHost
    from omniball.web.shared_path import PathSnapshot, PlanResult

MODE_LABELS = {WaypointMode.STOP: "stop at waypoints", WaypointMode.BLEND: "blend (waypoint radius)"}
MODE_BY_LABEL = {v: k for k, v in MODE_LABELS.items()}
#: Distance (m) from the robot to waypoint 0 above which the Run tab warns.
START_OFFSET_WARN_M = 0.10


class RunPanel:
    """One-click run of the edited path and what happened."""

    def __init__(self, session: PanelHost) -> None:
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
        self._live_data: LiveData | None = None
        with gui.add_folder("Live run: planned against measured"):
            names = tuple(b.name for b in session.service.geometry().balls)
            self.live = LiveRunCharts(gui, names)
            ChartExport(session, "live", LIVE_TITLES, self._live_table, "Live run")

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

    def show_live(self, data: LiveData, driving: bool) -> None:
        """The live charts (the page calls this at >= 10 Hz while a plan run drives)."""
        self._live_data = data
        with self.s.client.atomic():
            self.live.show(data, live_caption(data, driving))

    def _live_table(self) -> tuple[str, ChartTable]:
        data = self._live_data
        if data is None or data.count == 0:
            raise EditRefused("no plan run has been recorded on this page yet")
        return f"run-{data.run_id}-live", self.s.page.live_table()


class ChartExport:
    """``Export <what> PNG`` and ``Export <what> CSV`` buttons under a chart group. The PNG is
    drawn in the browser from the charts titled ``titles``; ``table`` gives the CSV's file stem
    and columns (an :class:`EditRefused` from it is shown to the operator)."""

    def __init__(
        self,
        session: PanelHost,
        what: str,
        titles: tuple[str, ...],
        table: Callable[[], tuple[str, ChartTable]],
        heading: str,
    ) -> None:
        self.s, self._titles, self._table, self._heading = session, titles, table, heading
        gui = session.gui
        self.png = gui.add_button(f"Export {what} PNG", color="gray", icon=viser.Icon.PHOTO)
        session.on_click(self.png, self._png, "Export failed")
        self.csv = gui.add_button(f"Export {what} CSV", color="gray", icon=viser.Icon.FILE_SPREADSHEET)
        session.on_click(self.csv, self._csv, "Export failed")

    def _png(self) -> None:
        stem, _ = self._table()
        run_js(self.s.client, export_png_source(self._titles, f"{stem}.png", self._heading))

    def _csv(self) -> None:
        stem, table = self._table()
        self.s.client.send_file_download(f"{stem}.csv", table.csv().encode("utf-8"), save_immediately=True)


class PreviewPanel:
    """Live profile preview: charts + segment table, updated on every (throttled) replan."""

    def __init__(self, session: PanelHost, container: AbstractContextManager[Any]) -> None:
        self.s = session
        gui = session.gui
        self.summary = gui.add_markdown("_no plan yet_")
        names = tuple(b.name for b in session.service.geometry().balls)
        self.charts = PreviewCharts(gui, container, names)
        ChartExport(session, "preview", PREVIEW_TITLES, self._export_table, "Profile preview")
        self.table = gui.add_markdown("")
        self._has_plan = False

    def show(self, result: PlanResult) -> None:
        with self.s.client.atomic():
            self._has_plan = result.plan is not None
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

    def _export_table(self) -> tuple[str, ChartTable]:
        if not self._has_plan:
            raise EditRefused("there is no valid plan to export: add waypoints first")
        return "profile-preview", self.charts.last.table()
