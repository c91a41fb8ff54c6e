"""Recording of one run's samples and its end-of-run metrics (eq. 5 and 6)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from omniball.drivers.motor_driver import DriverStatus, LinkState
from omniball.drivers.pose_source import PoseSample
from omniball.planner.plan import Plan
from omniball.planner.state import Pose2D, Twist2D, wrap_angle

_LINK_CODE = {
    LinkState.DISCONNECTED: 0.0,
    LinkState.CONNECTING: 1.0,
    LinkState.CONNECTED: 2.0,
    LinkState.STALE: 3.0,
}


FINAL_WINDOW_S = 0.5
"""The final errors use the mean measured pose over the last this-many seconds of frames."""


def sample_columns(motor_count: int) -> tuple[str, ...]:
    """Column names of a run's sample table; units in the names, time relative to the start."""
    cols = ["t_s", "plan_x_m", "plan_y_m", "plan_heading_rad", "cmd_vx_m_s", "cmd_vy_m_s", "cmd_wz_rad_s"]
    cols += [f"duty_{i}" for i in range(motor_count)]
    cols += ["meas_x_m", "meas_y_m", "meas_heading_rad", "meas_t_s"]
    cols += [f"applied_duty_{i}" for i in range(motor_count)]
    cols += ["link_code", "controller_state", "rtt_ms", "telemetry_age_s"]
    return tuple(cols)


class RunRecorder:
    """Collects rows for one run, forwards each to ``sink`` (the sample writer) and computes
    the metrics when the run ends. Not thread-safe: the control loop calls it under its lock."""

    def __init__(
        self, motor_count: int, sink: Callable[[npt.NDArray[np.float64]], None], plan: Plan | None
    ) -> None:
        self.columns = sample_columns(motor_count)
        self._n = motor_count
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
        nan = math.nan
        row = np.empty(len(self.columns), dtype=np.float64)
        row[0] = t_s
        row[1:4] = (planned.x_m, planned.y_m, planned.heading_rad) if planned else (nan, nan, nan)
        row[4:7] = (cmd.vx_m_s, cmd.vy_m_s, cmd.wz_rad_s)
        n = self._n
        row[7 : 7 + n] = duty
        j = 7 + n
        if pose is not None:
            row[j : j + 4] = (pose.pose.x_m, pose.pose.y_m, pose.pose.heading_rad, pose.t_s - t0_s)
        else:
            row[j : j + 4] = nan
        j += 4
        tel = status.telemetry
        if tel is not None and len(tel.duty) == n:
            row[j : j + n] = [d / 32767.0 for d in tel.duty]
        else:
            row[j : j + n] = nan
        j += n
        row[j] = _LINK_CODE[status.link]
        row[j + 1] = float(status.state.value) if status.state is not None else nan
        rtt = status.stats.rtt_ms_last
        row[j + 2] = rtt if rtt is not None else nan
        row[j + 3] = status.telemetry_age_s if status.telemetry_age_s is not None else nan
        self._rows.append(row)
        self._sink(row[None, :])

    def metrics(self, planned_s: float | None) -> dict[str, float]:
        """Final position (m) and heading (deg) error (the mean pose of the last
        ``FINAL_WINDOW_S`` of frames against the last planned pose), RMS and max position
        error (m) of the measured pose against the plan at the capture time, actual and
        planned duration (s)."""
        if not self._rows:
            return {"samples": 0.0}
        return metrics_from_rows(np.vstack(self._rows), self._n, self._plan, planned_s)


def motor_count_of(columns: tuple[str, ...]) -> int:
    """The motor count of a sample table with :func:`sample_columns`' layout."""
    return sum(1 for c in columns if c.startswith("duty_"))


def metrics_from_rows(
    data: npt.NDArray[np.float64], n: int, plan: Plan | None, planned_s: float | None
) -> dict[str, float]:
    """The metrics of :meth:`RunRecorder.metrics` from a run's rows (N, len(sample_columns(n))):
    at the end of a run, or at start-up from the stored samples of an interrupted run (then
    without ``plan``: the planned pose is the one recorded in each row)."""
    if len(data) == 0:
        return {"samples": 0.0}
    mx, my, mth, mt = (data[:, 7 + n + i] for i in range(4))
    ok = np.isfinite(mx) & np.isfinite(mt)
    # The run lasted until the controller last applied a non-zero duty (from telemetry;
    # the commanded duty where no telemetry came back); the settling tail is not motion.
    applied = data[:, 11 + n : 11 + 2 * n]
    cmd = data[:, 7 : 7 + n]
    moving = np.where(
        np.isfinite(applied).all(axis=1), np.abs(applied).max(axis=1) > 0, np.abs(cmd).max(axis=1) > 0
    )
    last = np.nonzero(moving)[0]
    duration = float(data[last[-1], 0]) if len(last) else 0.0
    out: dict[str, float] = {
        "samples": float(len(data)),
        "duration_s": duration,
        "recorded_s": float(data[-1, 0]),
    }
    if planned_s is not None:
        out["planned_duration_s"] = float(planned_s)
    if not ok.any():
        return out
    if plan is not None:
        px = np.interp(mt[ok], plan.t, plan.x)
        py = np.interp(mt[ok], plan.t, plan.y)
        target = Pose2D(float(plan.x[-1]), float(plan.y[-1]), float(plan.theta[-1]))
    else:
        px, py = data[ok, 1], data[ok, 2]
        last = np.nonzero(np.isfinite(data[:, 1]))[0]
        k = int(last[-1]) if len(last) else 0
        target = Pose2D(float(data[k, 1]), float(data[k, 2]), float(data[k, 3]))
    err = np.hypot(mx[ok] - px, my[ok] - py)
    err = err[np.isfinite(err)]
    # The final pose is the mean of the frames of the last FINAL_WINDOW_S (the robot is at
    # rest by then): one frame carries the camera's whole noise.
    idx = np.nonzero(ok)[0]
    t_last = float(mt[idx[-1]])
    _, first = np.unique(mt[idx], return_index=True)
    frames = idx[first]
    frames = frames[mt[frames] >= t_last - FINAL_WINDOW_S]
    fx, fy = float(mx[frames].mean()), float(my[frames].mean())
    fth = math.atan2(float(np.sin(mth[frames]).mean()), float(np.cos(mth[frames]).mean()))
    out["final_position_error_m"] = math.hypot(fx - target.x_m, fy - target.y_m)
    out["final_heading_error_deg"] = math.degrees(wrap_angle(fth - target.heading_rad))
    out["final_frames"] = float(frames.shape[0])
    if err.size:
        out["rms_position_error_m"] = float(np.sqrt(np.mean(err * err)))
        out["max_position_error_m"] = float(err.max())
    return out
