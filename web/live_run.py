"""The live run view on the Run tab: planned against measured x, y and heading against time,
the position error and the duty per motor, fed from the status stream while a plan run drives.

:class:`LiveRunBuffer` is pure (status samples in, chart arrays and CSV out; unit-tested);
:class:`LiveRunCharts` owns one client's four uPlot widgets, drawn like the profile preview
(:mod:`omniball.web.charts`). The page feeds the buffer on every update tick (~30 Hz) and pushes
its arrays to every client at least every :data:`PUSH_PERIOD_S`. Time is in s since the run
started, positions in m, headings in °, the error in mm, duty in [-1, 1].
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
import viser
import viser.uplot as uplot
from omniball.planner.state import Pose2D
from omniball.web.chart_export import ChartTable
from omniball.web.charts import MOTOR_COLOURS, stride_index, x_scale
from omniball.web.service import ConsoleStatus

FloatArray = npt.NDArray[np.float64]

#: The charts are resent on the first status read at least this long after the last push.
#: The page reads status at ~30 Hz (33 ms), so this is every second read: ~15 Hz, and >= 10 Hz
#: while the loop holds >= 20 Hz (0.09 s gave every third read: 9.6 Hz measured at 28 Hz).
PUSH_PERIOD_S = 0.06
#: Points sent per series; a longer run is strided down to this (the CSV keeps every sample).
MAX_LIVE_POINTS = 900
PLANNED_STROKE = "#2f6fde"
MEASURED_STROKE = "#e65a1e"


@dataclass(frozen=True, slots=True)
class LiveData:
    """Chart arrays, all of one length (headings in °, error in mm)."""

    run_id: int | None
    t_s: FloatArray
    planned_x_m: FloatArray
    planned_y_m: FloatArray
    planned_heading_deg: FloatArray
    measured_x_m: FloatArray
    measured_y_m: FloatArray
    measured_heading_deg: FloatArray
    error_mm: FloatArray
    duty: tuple[FloatArray, ...]
    motor_names: tuple[str, ...]

    @property
    def count(self) -> int:
        return int(self.t_s.size)

    def table(self) -> ChartTable:
        """Every column with its unit in the header (the CSV export)."""
        cols: list[tuple[str, FloatArray]] = [
            ("t_s", self.t_s),
            ("planned_x_m", self.planned_x_m),
            ("measured_x_m", self.measured_x_m),
            ("planned_y_m", self.planned_y_m),
            ("measured_y_m", self.measured_y_m),
            ("planned_heading_deg", self.planned_heading_deg),
            ("measured_heading_deg", self.measured_heading_deg),
            ("position_error_mm", self.error_mm),
        ]
        cols += [(f"duty_{name}", d) for name, d in zip(self.motor_names, self.duty, strict=True)]
        return ChartTable(tuple(cols))


@dataclass
class LiveRunBuffer:
    """The samples of the current (or last) plan run, one per status read.

    A new run id starts a new buffer; a jog session is not recorded (it has no plan to compare
    with), so the last plan run stays on the charts while jogging.
    """

    motor_names: tuple[str, ...]
    run_id: int | None = None
    _rows: list[tuple[float, ...]] = field(default_factory=list)
    #: Bumped on every accepted sample (the page resends only when it changed).
    version: int = 0

    def feed(self, status: ConsoleStatus) -> bool:
        """Record ``status`` if a plan run is driving with a planned and a measured pose.
        Returns True if a sample was added."""
        run = status.run
        if run is None or run.kind == "jog" or run.planned_pose is None or status.pose is None:
            return False
        if run.run_id != self.run_id:
            self.run_id, self._rows = run.run_id, []
            self.motor_names = self.motor_names[: len(status.duty)] if status.duty else self.motor_names
        if self._rows and run.elapsed_s <= self._rows[-1][0]:
            return False  # the same status read twice: time must increase
        self.append(run.elapsed_s, run.planned_pose, status.pose, status.duty)
        return True

    def append(self, t_s: float, planned: Pose2D, measured: Pose2D, duty: tuple[float, ...]) -> None:
        n = len(self.motor_names)
        d = tuple(float(v) for v in duty[:n]) + (math.nan,) * max(0, n - len(duty))
        self._rows.append(
            (float(t_s), planned.x_m, planned.y_m, planned.heading_rad,
             measured.x_m, measured.y_m, measured.heading_rad, *d)
        )  # fmt: skip
        self.version += 1

    def data(self, max_points: int | None = MAX_LIVE_POINTS) -> LiveData:
        """The charts' arrays (strided to ``max_points``; None: every sample)."""
        n_motors = len(self.motor_names)
        a = np.array(self._rows, dtype=np.float64).reshape(-1, 7 + n_motors)
        if max_points is not None and len(a) > max_points:
            a = a[stride_index(len(a), max(2, max_points))]
        # Headings unwrapped so a ±180° crossing is not drawn as a jump.
        p_h = np.degrees(np.unwrap(a[:, 3])) if len(a) else a[:, 3]
        m_h = np.degrees(np.unwrap(a[:, 6])) if len(a) else a[:, 6]
        error_mm = 1000.0 * np.hypot(a[:, 4] - a[:, 1], a[:, 5] - a[:, 2])
        return LiveData(
            run_id=self.run_id, t_s=a[:, 0], planned_x_m=a[:, 1], planned_y_m=a[:, 2],
            planned_heading_deg=p_h, measured_x_m=a[:, 4], measured_y_m=a[:, 5],
            measured_heading_deg=m_h, error_mm=error_mm,
            duty=tuple(a[:, 7 + i] for i in range(n_motors)), motor_names=self.motor_names,
        )  # fmt: skip


def _series(label: str, stroke: str, *, dash: bool = False) -> uplot.Series:
    # Planned dashed, measured solid, in the same colour per quantity.
    if dash:
        return uplot.Series(label=label, stroke=stroke, width=2, dash=(6.0, 4.0))
    return uplot.Series(label=label, stroke=stroke, width=2)


def _axes(left: str) -> tuple[uplot.Axis, ...]:
    return (uplot.Axis(label="t (s)"), uplot.Axis(label=left))


def _chart_args(data: LiveData) -> dict[str, tuple[FloatArray, ...]]:
    # An empty buffer shows one NaN point at t = 0 (uPlot needs an x value).
    if data.count == 0:
        x, nan = np.array([0.0]), np.array([math.nan])
        return {
            "position": (x, nan, nan, nan, nan),
            "heading": (x, nan, nan),
            "error": (x, nan),
            "duty": (x, *(nan for _ in data.motor_names)),
        }
    return {
        "position": (data.t_s, data.planned_x_m, data.measured_x_m, data.planned_y_m, data.measured_y_m),
        "heading": (data.t_s, data.planned_heading_deg, data.measured_heading_deg),
        "error": (data.t_s, data.error_mm),
        "duty": (data.t_s, *data.duty),
    }


#: uPlot titles of the live charts (the PNG export finds them by title).
LIVE_TITLES = ("Live position", "Live heading", "Live position error", "Live duty per motor")


class LiveRunCharts:
    """The four live charts of one client, created in the current GUI container."""

    def __init__(self, gui: viser.GuiApi, motor_names: tuple[str, ...]) -> None:
        self.caption = gui.add_markdown("_No plan run yet: the charts fill while a run drives._")
        empty = _chart_args(LiveRunBuffer(motor_names).data())
        xs = x_scale()
        self.position = gui.add_uplot(
            data=empty["position"],
            series=(
                uplot.Series(label="t s"),
                _series("x planned m", PLANNED_STROKE, dash=True),
                _series("x measured m", PLANNED_STROKE),
                _series("y planned m", MEASURED_STROKE, dash=True),
                _series("y measured m", MEASURED_STROKE),
            ),
            title=LIVE_TITLES[0], scales={**xs, "y": uplot.Scale(auto=True)}, axes=_axes("m"), aspect=1.9,
        )  # fmt: skip
        self.heading = gui.add_uplot(
            data=empty["heading"],
            series=(
                uplot.Series(label="t s"),
                _series("heading planned °", "#2ca02c", dash=True),
                _series("heading measured °", "#2ca02c"),
            ),
            title=LIVE_TITLES[1], scales={**xs, "y": uplot.Scale(auto=True)}, axes=_axes("°"), aspect=2.4,
        )  # fmt: skip
        self.error = gui.add_uplot(
            data=empty["error"],
            series=(uplot.Series(label="t s"), _series("position error mm", "#c0392b")),
            title=LIVE_TITLES[2], scales={**xs, "y": uplot.Scale(auto=True)}, axes=_axes("mm"), aspect=2.4,
        )  # fmt: skip
        self.duty = gui.add_uplot(
            data=empty["duty"],
            series=(
                uplot.Series(label="t s"),
                *(
                    uplot.Series(label=name, stroke=MOTOR_COLOURS[i % len(MOTOR_COLOURS)], width=1.5)
                    for i, name in enumerate(motor_names)
                ),
            ),
            title=LIVE_TITLES[3],
            scales={**xs, "y": uplot.Scale(auto=False, range=(-1.05, 1.05))},
            axes=_axes("duty"),
            aspect=1.9,
        )
        self._motors = len(motor_names)
        #: The data shown last (the CSV export reads it).
        self.last_run_id: int | None = None

    def show(self, data: LiveData, caption: str) -> None:
        """Replace every chart's data (a geometry with another motor count keeps the old duty
        chart until the page is reloaded: its series are fixed at creation)."""
        args = _chart_args(data)
        self.position.data = args["position"]
        self.heading.data = args["heading"]
        self.error.data = args["error"]
        if len(data.duty) == self._motors:
            self.duty.data = args["duty"]
        if caption != self.caption.content:
            self.caption.content = caption
        self.last_run_id = data.run_id


def live_caption(data: LiveData, driving: bool) -> str:
    """``Run #7 live: 4.2 s, error 12.3 mm (max 31.0 mm)`` (or the finished run's line)."""
    if data.run_id is None or data.count == 0:
        return "_No plan run yet: the charts fill while a run drives._"
    err = data.error_mm
    state = "live" if driving else "finished"
    return (
        f"**Run #{data.run_id} {state}:** {data.t_s[-1]:.1f} s · position error "
        f"{err[-1]:.1f} mm (max {float(np.nanmax(err)):.1f} mm)"
    )


class LiveRunFeed:
    """The live run view's samples and when its charts were last sent to the sessions."""

    def __init__(self, motor_names: tuple[str, ...] = ()) -> None:
        self.buffer = LiveRunBuffer(motor_names)
        self._sent: tuple[int, bool] = (-1, False)
        self._push_s = 0.0

    def feed(self, status: ConsoleStatus, show: Callable[[LiveData, bool], object]) -> None:
        """Record the status sample and ``show`` the live charts every PUSH_PERIOD_S (>= 10 Hz)
        while a plan run drives, and once more when it ends."""
        self.buffer.feed(status)
        driving = status.run is not None and status.run.kind != "jog"
        state = (self.buffer.version, driving)
        now = time.monotonic()
        if state == self._sent or (driving and now - self._push_s < PUSH_PERIOD_S):
            return
        self._sent, self._push_s = state, now
        show(self.buffer.data(), driving)
