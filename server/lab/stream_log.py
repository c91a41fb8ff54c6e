"""What a run sent and saw, in the form the analysis (calibration, experiments) reads."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:  # the estimator, imported by a calibration only (not at a run's start-up)
    from omniball.planner.calibrate import RunLog

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class StreamLog:
    """What a run sent and saw; times in s from the first setpoint. Setpoint k was held until
    setpoint k+1, with its duty (N, motors), the body twist it meant (m/s, m/s, rad/s) and
    whether the mixer saturated; every camera pose captured during the run, at capture time."""

    t_cmd_s: FloatArray
    duty: FloatArray
    cmd_vx_m_s: FloatArray
    cmd_vy_m_s: FloatArray
    cmd_wz_rad_s: FloatArray
    saturated: BoolArray
    t_meas_s: FloatArray
    meas_x_m: FloatArray
    meas_y_m: FloatArray
    meas_heading_rad: FloatArray

    def run_log(self) -> RunLog:
        """The log in the estimator's form (``omniball.planner.calibrate.RunLog``)."""
        from omniball.planner.calibrate import RunLog

        return RunLog(
            self.t_cmd_s, self.duty, self.t_meas_s, self.meas_x_m, self.meas_y_m, self.meas_heading_rad
        )
