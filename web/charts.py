"""Profile preview charts (uPlot): body twist, displacement and duty per motor of a plan.

:func:`preview_data` is pure (plan → arrays, unit-tested); :class:`PreviewCharts` owns the three
uPlot widgets of one client. Time is in s; vx, vy in m/s; ω in deg/s; displacement in m and
deg; duty in [-1, 1]. Saturated samples form an extra series that is NaN elsewhere, drawn as
red points only, so they stand out on the duty chart.
"""

from __future__ import annotations

import math
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import viser
import viser.uplot as uplot
from omniball.planner.plan import Plan
from omniball.web.chart_export import ChartTable

FloatArray = npt.NDArray[np.float64]

#: Points sent per series; the plan is strided down to this (saturation kept per window).
MAX_CHART_POINTS = 600
#: uPlot titles of the preview charts (the PNG export finds them by title).
PREVIEW_TITLES = ("Body twist", "Displacement", "Duty per motor")
MOTOR_COLOURS = ("#9b59b6", "#16a085", "#d35400", "#2c3e50", "#c0392b", "#7f8c8d")


@dataclass(frozen=True, slots=True)
class PreviewData:
    """Chart arrays, all of one length: time (s) and the series of each chart."""

    t: FloatArray
    vx_m_s: FloatArray
    vy_m_s: FloatArray
    wz_deg_s: FloatArray
    distance_m: FloatArray
    angle_deg: FloatArray
    duty: tuple[FloatArray, ...]
    saturated_duty: FloatArray
    motor_names: tuple[str, ...]

    def table(self) -> ChartTable:
        """Every chart column with its unit in the header (the CSV export)."""
        cols: list[tuple[str, FloatArray]] = [
            ("t_s", self.t),
            ("vx_m_s", self.vx_m_s),
            ("vy_m_s", self.vy_m_s),
            ("wz_deg_s", self.wz_deg_s),
            ("distance_m", self.distance_m),
            ("angle_deg", self.angle_deg),
        ]
        cols += [(f"duty_{name}", d) for name, d in zip(self.motor_names, self.duty, strict=True)]
        cols.append(("saturated", np.isfinite(self.saturated_duty).astype(np.float64)))
        return ChartTable(tuple(cols))


def stride_index(n: int, max_points: int) -> npt.NDArray[np.int64]:
    stride = max(1, math.ceil(n / max_points))
    idx = np.arange(0, n, stride, dtype=np.int64)
    if idx[-1] != n - 1:
        idx = np.append(idx, np.int64(n - 1))
    return idx


def preview_data(plan: Plan, max_points: int = MAX_CHART_POINTS) -> PreviewData:
    """Downsample ``plan`` for the charts; a kept sample is saturated if any in its window was."""
    n = plan.sample_count
    idx = stride_index(n, max(2, max_points))
    # Windows [idx[k], idx[k+1]) cover every sample, so no saturated stretch is dropped.
    sat_any = np.logical_or.reduceat(plan.samples.saturated, idx) if n else np.zeros(0, bool)
    duty = plan.samples.duty[idx]
    peak_col = np.argmax(np.abs(duty), axis=1) if duty.size else np.zeros(len(idx), np.int64)
    peak = duty[np.arange(len(idx)), peak_col] if duty.size else np.zeros(len(idx))
    saturated = np.where(sat_any, peak, np.nan)
    return PreviewData(
        t=np.asarray(plan.samples.t_s[idx], dtype=np.float64),
        vx_m_s=np.asarray(plan.samples.vx_m_s[idx], dtype=np.float64),
        vy_m_s=np.asarray(plan.samples.vy_m_s[idx], dtype=np.float64),
        wz_deg_s=np.degrees(plan.samples.wz_rad_s[idx]),
        distance_m=np.asarray(plan.samples.distance_m[idx], dtype=np.float64),
        angle_deg=np.degrees(plan.samples.angle_rad[idx]),
        duty=tuple(np.asarray(duty[:, i], dtype=np.float64) for i in range(duty.shape[1])),
        saturated_duty=np.asarray(saturated, dtype=np.float64),
        motor_names=tuple(b.name for b in plan.geometry.balls),
    )


def empty_preview(motor_names: tuple[str, ...]) -> PreviewData:
    """Two zero samples, shown while there is no valid plan."""
    z = np.zeros(2)
    return PreviewData(
        t=np.array([0.0, 1.0]), vx_m_s=z, vy_m_s=z, wz_deg_s=z, distance_m=z, angle_deg=z,
        duty=tuple(z for _ in motor_names), saturated_duty=np.full(2, np.nan), motor_names=motor_names,
    )


def x_scale() -> dict[str, uplot.Scale]:
    # Without time=False uPlot formats the x axis as UNIX time.
    return {"x": uplot.Scale(time=False, auto=True)}


def _axes(left: str, right: str | None = None) -> tuple[uplot.Axis, ...]:
    axes: list[uplot.Axis] = [uplot.Axis(label="t (s)"), uplot.Axis(label=left)]
    if right is not None:
        axes.append(uplot.Axis(label=right, scale="right", side=1, grid=uplot.Axis_Grid(show=False)))
    return tuple(axes)


class PreviewCharts:
    """The three preview charts in one client's GUI (created in the current container)."""

    def __init__(
        self,
        gui: viser.GuiApi,
        container: AbstractContextManager[Any],
        motor_names: tuple[str, ...],
    ) -> None:
        self._gui = gui
        self._container = container
        data = empty_preview(motor_names)
        scales_twist = {**x_scale(), "y": uplot.Scale(auto=True), "right": uplot.Scale(auto=True)}
        self.twist = gui.add_uplot(
            data=(data.t, data.vx_m_s, data.vy_m_s, data.wz_deg_s),
            series=(
                uplot.Series(label="t s"),
                uplot.Series(label="vx m/s", stroke="#1f77b4", width=2),
                uplot.Series(label="vy m/s", stroke="#ff7f0e", width=2),
                uplot.Series(label="ω °/s", stroke="#2ca02c", width=2, scale="right"),
            ),
            title=PREVIEW_TITLES[0],
            scales=scales_twist,
            axes=_axes("m/s", "°/s"),
            aspect=1.9,
        )
        self.displacement = gui.add_uplot(
            data=(data.t, data.distance_m, data.angle_deg),
            series=(
                uplot.Series(label="t s"),
                uplot.Series(label="linear m", stroke="#1f77b4", width=2),
                uplot.Series(label="angular °", stroke="#2ca02c", width=2, scale="right"),
            ),
            title=PREVIEW_TITLES[1],
            scales={**x_scale(), "y": uplot.Scale(auto=True), "right": uplot.Scale(auto=True)},
            axes=_axes("m", "°"),
            aspect=1.9,
        )
        self._motor_names = motor_names
        self.duty = self._add_duty(data, None, rebuild=False)
        #: The data shown last (tests and the page read it back).
        self.last: PreviewData = data

    def _add_duty(self, data: PreviewData, order: float | None, *, rebuild: bool) -> viser.GuiUplotHandle:
        series = [uplot.Series(label="t s")]
        for i, name in enumerate(data.motor_names):
            series.append(uplot.Series(label=name, stroke=MOTOR_COLOURS[i % len(MOTOR_COLOURS)], width=1.5))
        series.append(
            uplot.Series(
                label="saturated",
                stroke="#e74c3c",
                width=0,
                points=uplot.Series_Points(show=True, size=5, fill="#e74c3c", stroke="#e74c3c"),
            )
        )
        # At build time the container is already entered (and may not be entered twice).
        with self._container if rebuild else nullcontext():
            return self._gui.add_uplot(
                data=(data.t, *data.duty, data.saturated_duty),
                series=tuple(series),
                title=PREVIEW_TITLES[2],
                scales={**x_scale(), "y": uplot.Scale(auto=False, range=(-1.05, 1.05))},
                axes=_axes("duty"),
                aspect=1.9,
                order=order,
            )

    def show(self, data: PreviewData) -> None:
        """Replace every chart's data (the duty chart is rebuilt if the motors changed)."""
        self.last = data
        self.twist.data = (data.t, data.vx_m_s, data.vy_m_s, data.wz_deg_s)
        self.displacement.data = (data.t, data.distance_m, data.angle_deg)
        if data.motor_names != self._motor_names:
            order = self.duty.order
            self.duty.remove()
            self._motor_names = data.motor_names
            self.duty = self._add_duty(data, order, rebuild=True)
        else:
            self.duty.data = (data.t, *data.duty, data.saturated_duty)
