"""Replay of a stored run: the planned and measured pose at any time of its trace (pure)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.planner.state import Pose2D
from omniball.web.service import RunTrace

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ReplayFrame:
    """Poses at time ``t_s`` (s since the run started); headings in rad."""

    t_s: float
    planned: Pose2D
    measured: Pose2D


def trace_duration_s(trace: RunTrace) -> float:
    """Length of the trace (s); 0 for an empty or one-sample trace."""
    return float(trace.t[-1] - trace.t[0]) if trace.t.size > 1 else 0.0


def _at(t: FloatArray, t_s: float, x: FloatArray, y: FloatArray, th: FloatArray) -> Pose2D:
    # Headings are interpolated unwrapped so a ±π crossing does not spin the model.
    return Pose2D(
        float(np.interp(t_s, t, x)), float(np.interp(t_s, t, y)), float(np.interp(t_s, t, np.unwrap(th)))
    )


def frame_at(trace: RunTrace, t_s: float) -> ReplayFrame:
    """Planned and measured pose at ``t_s`` after the first sample, clamped to the trace."""
    if trace.t.size == 0:
        zero = Pose2D(0.0, 0.0, 0.0)
        return ReplayFrame(0.0, zero, zero)
    t_rel = min(max(float(t_s), 0.0), trace_duration_s(trace))
    t_abs = float(trace.t[0]) + t_rel
    return ReplayFrame(
        t_rel,
        _at(trace.t, t_abs, trace.planned_x, trace.planned_y, trace.planned_theta),
        _at(trace.t, t_abs, trace.measured_x, trace.measured_y, trace.measured_theta),
    )


def planned_xy(trace: RunTrace) -> FloatArray:
    """(N, 2) planned positions (m)."""
    return np.column_stack([trace.planned_x, trace.planned_y]).astype(np.float64)


def measured_xy(trace: RunTrace) -> FloatArray:
    """(N, 2) measured positions (m), NaN samples dropped."""
    xy = np.column_stack([trace.measured_x, trace.measured_y]).astype(np.float64)
    return xy[np.isfinite(xy).all(axis=1)]
