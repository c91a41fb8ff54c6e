"""Final errors of a run: where the robot came to rest against where it was sent.

Eq. 5 (position, m) and eq. 6 (heading, signed and wrapped) of the paper, on the mean of the
measured poses over the last seconds of a run (one frame carries the camera's whole noise).
The one place these are computed: the recorder's metrics, the virtual-clock runs and the live
executor all call it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.planner.state import Pose2D, wrap_angle

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class FinalError:
    """``final`` minus ``goal``: eq. 5 distance (m), eq. 6 heading (deg, signed, wrapped to
    (-180, 180]) and the signed x and y differences (m) in the goal's frame of reference (the
    frame both poses are given in)."""

    position_m: float
    heading_deg: float
    x_m: float
    y_m: float


def final_error(final: Pose2D, goal: Pose2D) -> FinalError:
    """Eq. 5 and 6 of ``final`` against ``goal`` (both in one frame)."""
    dx, dy = final.x_m - goal.x_m, final.y_m - goal.y_m
    return FinalError(
        math.hypot(dx, dy), math.degrees(wrap_angle(final.heading_rad - goal.heading_rad)), dx, dy
    )


def circular_mean(angles: FloatArray) -> float:
    """Mean direction of ``angles`` (rad), in (-π, π]."""
    return math.atan2(float(np.sin(angles).mean()), float(np.cos(angles).mean()))


def settled_pose(
    t_s: FloatArray,
    x_m: FloatArray,
    y_m: FloatArray,
    heading_rad: FloatArray,
    *,
    end_s: float,
    window_s: float,
) -> Pose2D | None:
    """Mean pose of the samples stamped ``t_s >= end_s - window_s`` (s): arithmetic mean of
    x and y (m), circular mean of the heading (rad). None if no sample is in the window."""
    sel = t_s >= end_s - window_s
    if not sel.any():
        return None
    return Pose2D(float(x_m[sel].mean()), float(y_m[sel].mean()), circular_mean(heading_rad[sel]))
