"""The Calibrate tab: start the Table I loop (on the simulator's virtual clock or on the robot
in real time; experiments, repeats, iteration limit, residual thresholds in cm and deg), follow
its progress and convergence, then accept (activate) or reject the new parameter set. Run on,
Start, Cancel, Accept and Reject are owner-only. The page feeds the newest job in at about
2 Hz (:meth:`CalibratePanel.show`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import viser
import viser.uplot as uplot
from omniball.web.calibration_view import (
    EXECUTOR_BY_LABEL,
    EXECUTOR_LABELS,
    EXPERIMENTS,
    LIMITS,
    ConvergenceSeries,
    JobPhase,
    calibration_config,
    convergence_series,
    executor_note_md,
    job_phase,
    job_status_md,
    outcome_words,
    progress_value,
    result_md,
)
from omniball.web.editing import EditRefused
from omniball.web.gui_util import set_value

if TYPE_CHECKING:
    from omniball.web.panel_host import PanelHost

LIMIT_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9b59b6", "#16a085", "#d35400")


def _points(colour: str) -> uplot.Series_Points:
    # A job has only a few iterations, so every point is drawn.
    return uplot.Series_Points(show=True, size=7, fill=colour, stroke=colour)


def _chart_data(series: ConvergenceSeries) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
    """(residual chart, limits chart) data; one NaN point at iteration 1 while there is none."""
    if series.count == 0:
        x, nan = np.array([1.0]), np.array([np.nan])
        return (x, nan, nan), (x, *(nan for _ in LIMITS))
    return (series.iteration, series.residual_cm, series.residual_deg), (series.iteration, *series.limits_pct)


class CalibratePanel:
    def __init__(self, session: PanelHost) -> None:
        self.s = session
        gui = session.gui
        self._job_id: int | None = None
        self._shown: tuple[Any, ...] | None = None
        #: The thresholds (cm, °) the job of ``_job_id`` was started with from this tab.
        self._thresholds: tuple[float, float] | None = None
        executors = tuple(session.service.calibration_executors())
        self.executor = session.owned(
            gui.add_dropdown("Run on", tuple(EXECUTOR_LABELS[e] for e in executors))
        )
        self.executor_note = gui.add_markdown(executor_note_md(executors[0]))
        session.on_user_update(self.executor, self._on_executor)
        with gui.add_folder("Settings"):
            self.experiments = {name: session.owned(gui.add_checkbox(name, True)) for name in EXPERIMENTS}
            self.repeat = session.owned(gui.add_number("Repeat", 5, min=1, max=100, step=1))
            self.max_iterations = session.owned(gui.add_number("Max iterations", 5, min=1, max=50, step=1))
            self.threshold_cm = session.owned(gui.add_number("Threshold (cm)", 2.0, min=0.01, step=0.1))
            self.threshold_deg = session.owned(gui.add_number("Threshold (°)", 1.0, min=0.01, step=0.1))
        self.start = session.owned(gui.add_button("Start calibration", icon=viser.Icon.PLAYER_PLAY))
        session.on_click(self.start, self._start, "Calibration refused")
        self.cancel = session.owned(gui.add_button("Cancel calibration", color="gray", visible=False))
        session.on_click(self.cancel, self._cancel, "Cancel refused")
        self.status = gui.add_markdown("")
        self.progress = gui.add_progress_bar(0.0, animated=True, visible=False)
        x_scale = {"x": uplot.Scale(time=False, auto=True)}  # else uPlot shows UNIX time
        self.residual_chart = gui.add_uplot(
            data=(np.array([1.0]), np.array([np.nan]), np.array([np.nan])),
            series=(
                uplot.Series(label="iteration"),
                uplot.Series(label="residual cm", stroke="#1f77b4", width=2, points=_points("#1f77b4")),
                uplot.Series(
                    label="residual °", stroke="#2ca02c", width=2, scale="right", points=_points("#2ca02c")
                ),
            ),
            title="Convergence: residual",
            scales={**x_scale, "y": uplot.Scale(auto=True), "right": uplot.Scale(auto=True)},
            axes=(
                uplot.Axis(label="iteration"),
                uplot.Axis(label="cm"),
                uplot.Axis(label="°", scale="right", side=1, grid=uplot.Axis_Grid(show=False)),
            ),
            aspect=1.9,
        )
        self.limits_chart = gui.add_uplot(
            data=(np.array([1.0]), *(np.array([np.nan]) for _ in LIMITS)),
            series=(
                uplot.Series(label="iteration"),
                *(
                    uplot.Series(label=label, stroke=colour, width=1.5, points=_points(colour))
                    for (label, _, _), colour in zip(LIMITS, LIMIT_COLOURS, strict=True)
                ),
            ),
            title="Limits (% of iteration 1)",
            scales={**x_scale, "y": uplot.Scale(auto=True)},
            axes=(uplot.Axis(label="iteration"), uplot.Axis(label="%")),
            aspect=1.9,
        )
        self.outcome = gui.add_markdown("")
        self.result = gui.add_markdown("")
        self.accept = session.owned(
            gui.add_button("Accept (activate)", color="green", icon=viser.Icon.CHECK, visible=False)
        )
        session.on_click(self.accept, lambda: self._decide(True), "Accept refused")
        self.reject = session.owned(gui.add_button("Reject", color="red", icon=viser.Icon.X, visible=False))
        session.on_click(self.reject, lambda: self._decide(False), "Reject refused")
        self.s.guard(self.refresh, "Calibration unavailable")

    # ----- owner actions
    def _start(self) -> None:
        config = calibration_config(
            {name: bool(h.value) for name, h in self.experiments.items()},
            float(self.repeat.value),
            float(self.max_iterations.value),
            float(self.threshold_cm.value),
            float(self.threshold_deg.value),
            self._executor(),
        )
        self._job_id = self.s.service.start_calibration(config, self.s.key)
        self._thresholds = (config["threshold_cm"], config["threshold_deg"])
        self.refresh()

    def _executor(self) -> str:
        return EXECUTOR_BY_LABEL[str(self.executor.value)]

    def _on_executor(self) -> None:
        self.executor_note.content = executor_note_md(self._executor())

    def _require_job(self) -> int:
        if self._job_id is None:
            raise EditRefused("there is no calibration job")
        return self._job_id

    def _cancel(self) -> None:
        self.s.service.cancel_calibration(self._require_job(), self.s.key)
        self.s.notify("Calibration", "cancel requested; the current run finishes first", error=False)

    def _decide(self, accept: bool) -> None:
        job_id = self._require_job()
        self.s.service.decide_calibration(job_id, accept, self.s.key)
        self.refresh()
        if accept:
            self.s.notify("Calibration", f"job #{job_id}: new parameter set active", error=False)
            self.s.page.params_changed()  # the Params tab and jog limits show the new set
        else:
            self.s.notify("Calibration", f"job #{job_id}: new parameter set rejected", error=False)

    # ----- page → panel
    def refresh(self) -> None:
        """Fetch the newest job from the service and show it."""
        self.show(self.s.service.calibration())

    def show(self, job: Mapping[str, Any] | None) -> None:
        """Show ``job`` (the newest one, or None); widgets are only resent when it changed."""
        prog = (job or {}).get("progress") or {}
        key = (
            None if job is None else job.get("id"),
            None if job is None else job.get("status"),
            prog.get("runs_done"),
            prog.get("stage"),
            prog.get("message"),
            len((job or {}).get("history") or []),
            None if job is None else job.get("decision"),
        )
        if key == self._shown:
            return
        self._shown = key
        job_id = None if job is None else int(job["id"])
        if job_id != self._job_id:
            self._thresholds = None  # a job started elsewhere: judged against this tab's inputs
        self._job_id = job_id
        cm, deg = self._thresholds or (float(self.threshold_cm.value), float(self.threshold_deg.value))
        phase = job_phase(job)
        residual, limits = _chart_data(convergence_series(job))
        with self.s.client.atomic():
            self.status.content = job_status_md(job)
            self.progress.visible = phase is JobPhase.RUNNING
            set_value(self.progress, progress_value(job))
            self.start.visible = phase is not JobPhase.RUNNING
            self.cancel.visible = phase is JobPhase.RUNNING
            self.residual_chart.data = residual
            self.limits_chart.data = limits
            self.outcome.content = outcome_words(job, cm, deg)
            self.result.content = result_md(job)
            self.accept.visible = self.reject.visible = phase is JobPhase.AWAITING_DECISION
