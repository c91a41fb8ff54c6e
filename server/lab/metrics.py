"""The end-of-run metrics of a run's samples (eq. 5 and 6), from the rows the recorder
(``omniball.server.control.recorder``) wrote: at the end of a run, or from stored samples."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from omniball.planner.plan import Plan
from omniball.planner.run_errors import final_error, settled_pose
from omniball.planner.sample_layout import SampleLayout, sample_layout
from omniball.planner.state import Pose2D

FINAL_WINDOW_S = 0.5
"""The final errors use the mean measured pose over the last this-many seconds of frames."""


def sample_columns(motor_count: int) -> tuple[str, ...]:
    """Column names of a run's sample table (``omniball.planner.sample_layout``)."""
    return sample_layout(motor_count).columns


def motor_count_of(columns: tuple[str, ...]) -> int:
    """The motor count of a sample table with :func:`sample_columns`' layout."""
    return sum(1 for c in columns if c.startswith("duty_"))


def metrics_from_rows(
    data: npt.NDArray[np.float64], n: int, plan: Plan | None, planned_s: float | None
) -> dict[str, float]:
    """The metrics of ``RunRecorder.metrics`` from a run's rows (N, len(sample_columns(n))):
    at the end of a run, or at start-up from the stored samples of an interrupted run (then
    without ``plan``: the planned pose is the one recorded in each row)."""
    if len(data) == 0:
        return {"samples": 0.0}
    lay = sample_layout(n)
    mx, my, mth, mt = (data[:, i] for i in (lay.meas_x, lay.meas_y, lay.meas_heading, lay.meas_t))
    ok = np.isfinite(mx) & np.isfinite(mt)
    out: dict[str, float] = {
        "samples": float(len(data)),
        "duration_s": _moving_until_s(data, lay),
        "recorded_s": float(data[-1, lay.t]),
    }
    if planned_s is not None:
        out["planned_duration_s"] = float(planned_s)
    if not ok.any():
        return out
    px, py, target = _planned(data, lay, plan, mt[ok], ok)
    err = np.hypot(mx[ok] - px, my[ok] - py)
    err = err[np.isfinite(err)]
    # The final pose is the mean of the frames of the last FINAL_WINDOW_S (the robot is at
    # rest by then): one frame carries the camera's whole noise. A frame repeats in every
    # row until the next arrives: each counts once.
    idx = np.nonzero(ok)[0]
    _, first = np.unique(mt[idx], return_index=True)
    frames = idx[first]
    t_last = float(mt[idx[-1]])
    at = (mt[frames], mx[frames], my[frames], mth[frames])
    final = settled_pose(*at, end_s=t_last, window_s=FINAL_WINDOW_S)
    if final is not None:  # always: the newest frame is in the window
        e = final_error(final, target)
        out["final_position_error_m"] = e.position_m
        out["final_heading_error_deg"] = e.heading_deg
        out["final_frames"] = float(np.count_nonzero(mt[frames] >= t_last - FINAL_WINDOW_S))
    if err.size:
        out["rms_position_error_m"] = float(np.sqrt(np.mean(err * err)))
        out["max_position_error_m"] = float(err.max())
    return out


def _moving_until_s(data: npt.NDArray[np.float64], lay: SampleLayout) -> float:
    """The run lasted until the controller last applied a non-zero duty (from telemetry; the
    commanded duty where no telemetry came back); the settling tail is not motion."""
    applied, cmd = data[:, lay.applied], data[:, lay.duty]
    moving = np.where(
        np.isfinite(applied).all(axis=1), np.abs(applied).max(axis=1) > 0, np.abs(cmd).max(axis=1) > 0
    )
    last = np.nonzero(moving)[0]
    return float(data[last[-1], lay.t]) if len(last) else 0.0


def _planned(
    data: npt.NDArray[np.float64],
    lay: SampleLayout,
    plan: Plan | None,
    t_s: npt.NDArray[np.float64],
    ok: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], Pose2D]:
    """The planned x and y (m) at the capture times ``t_s`` of the rows ``ok``, and the goal:
    from ``plan``, or without one from the planned pose recorded in each row."""
    if plan is not None:
        smp = plan.samples
        return np.interp(t_s, smp.t_s, smp.x_m), np.interp(t_s, smp.t_s, smp.y_m), smp.pose(-1)
    px, py, pth = (data[:, lay.plan.start + i] for i in range(3))
    last = np.nonzero(np.isfinite(px))[0]
    k = int(last[-1]) if len(last) else 0
    return px[ok], py[ok], Pose2D(float(px[k]), float(py[k]), float(pth[k]))
