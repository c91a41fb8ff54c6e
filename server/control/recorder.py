"""The recorder of one run: one sample row per control tick in the run's sample layout
(``omniball.planner.sample_layout``), each forwarded to the sample writer, and the run's
metrics (``omniball.server.lab.metrics``) when it ends. The live control loop and the
virtual clock (``omniball.server.lab.virtual_clock``) both record through it."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from omniball.drivers.motor_driver import DriverStatus, LinkState
from omniball.drivers.pose_source import PoseSample
from omniball.drivers.protocol import counts_to_duty
from omniball.planner.plan import Plan
from omniball.planner.sample_layout import sample_layout
from omniball.planner.state import Pose2D, Twist2D
from omniball.server.lab.metrics import metrics_from_rows

_LINK_CODE = {
    LinkState.DISCONNECTED: 0.0,
    LinkState.CONNECTING: 1.0,
    LinkState.CONNECTED: 2.0,
    LinkState.STALE: 3.0,
}


class RunRecorder:
    """Collects rows for one run, forwards each to ``sink`` (the sample writer) and computes
    the metrics when the run ends. Not thread-safe: the control loop calls it under its lock."""

    def __init__(
        self, motor_count: int, sink: Callable[[npt.NDArray[np.float64]], None], plan: Plan | None
    ) -> None:
        self.layout = sample_layout(motor_count)
        self.columns = self.layout.columns
        self._sink = sink
        self._plan = plan
        self._rows: list[npt.NDArray[np.float64]] = []

    def record(
        self,
        t_s: float,
        planned: Pose2D | None,
        cmd: Twist2D,
        duty: tuple[float, ...],
        pose: PoseSample | None,
        status: DriverStatus,
        t0_s: float,
    ) -> None:
        """One row at ``t_s`` (s since the start): the planned pose, the command and its duty,
        the measured ``pose`` (its capture time made relative to ``t0_s``, the run's start on
        the pose's clock) and the driver's ``status``. What is unknown is NaN."""
        lay = self.layout
        row = np.full(lay.width, math.nan, dtype=np.float64)
        row[lay.t] = t_s
        if planned is not None:
            row[lay.plan] = (planned.x_m, planned.y_m, planned.heading_rad)
        row[lay.cmd] = (cmd.vx_m_s, cmd.vy_m_s, cmd.wz_rad_s)
        row[lay.duty] = duty
        if pose is not None:
            row[lay.meas] = (pose.pose.x_m, pose.pose.y_m, pose.pose.heading_rad, pose.t_s - t0_s)
        tel = status.telemetry
        if tel is not None and len(tel.duty) == lay.motor_count:
            row[lay.applied] = [counts_to_duty(d) for d in tel.duty]
        row[lay.link_code] = _LINK_CODE[status.link]
        if status.state is not None:
            row[lay.controller_state] = float(status.state.value)
        if status.stats.rtt_ms_last is not None:
            row[lay.rtt_ms] = status.stats.rtt_ms_last
        if status.telemetry_age_s is not None:
            row[lay.telemetry_age_s] = status.telemetry_age_s
        self._rows.append(row)
        self._sink(row[None, :])

    def rows(self) -> npt.NDArray[np.float64]:
        """Every row recorded so far, (N, len(columns))."""
        return np.vstack(self._rows) if self._rows else np.empty((0, self.layout.width))

    def metrics(self, planned_s: float | None) -> dict[str, float]:
        """Final position (m) and heading (deg) error (the mean pose of the last
        ``FINAL_WINDOW_S`` of frames against the last planned pose), RMS and max position
        error (m) of the measured pose against the plan at the capture time, actual and
        planned duration (s)."""
        if not self._rows:
            return {"samples": 0.0}
        return metrics_from_rows(self.rows(), self.layout.motor_count, self._plan, planned_s)
