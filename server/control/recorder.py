"""The recorder of one run: one sample row per control tick in the run's sample layout
(``omniball.planner.sample_layout``), each forwarded to the sample writer, and the run's
metrics (``omniball.server.lab.metrics``) when it ends. The live control loop and the
virtual clock (``omniball.server.lab.virtual_clock``) both record through it."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt
from omniball.drivers.motor_driver import DriverStatus, LinkState
from omniball.drivers.pose_source import PoseSample
from omniball.drivers.protocol import ControllerState, Telemetry, counts_to_duty
from omniball.planner.errors import InvalidParameter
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
_NAN = math.nan
_NO_PLAN = (_NAN,) * 3
_NO_MEAS = (_NAN,) * 4


class RunRecorder:
    """Collects rows for one run, forwards each to ``sink`` (the sample writer; None: the rows
    are only kept, as a virtual run stores them at its end) and computes the metrics when the
    run ends. Not thread-safe: the control loop calls it under its lock.

    A row is built as a list of floats in column order and the table made once, by ``rows``:
    per tick that costs a fraction of filling a NaN array field by field (bench/sim_bench.py),
    with the same float64 values."""

    def __init__(
        self,
        motor_count: int,
        sink: Callable[[npt.NDArray[np.float64]], None] | None,
        plan: Plan | None,
    ) -> None:
        lay = sample_layout(motor_count)
        n = lay.motor_count
        # record() lists the fields in this order: it must be the layout's.
        order = (lay.t, lay.plan.start, lay.cmd.start, lay.duty.start, lay.meas.start, lay.applied.start,
                 lay.link_code, lay.controller_state, lay.rtt_ms, lay.telemetry_age_s, lay.width)  # fmt: skip
        if order != (0, 1, 4, 7, 7 + n, 11 + n, 11 + 2 * n, 12 + 2 * n, 13 + 2 * n, 14 + 2 * n, 15 + 2 * n):
            raise AssertionError(f"sample layout {lay.columns} is not the order RunRecorder writes")
        self.layout = lay
        self.columns = lay.columns
        self._sink = sink
        self._plan = plan
        self._n = n
        self._rows: list[list[float]] = []
        self._table: npt.NDArray[np.float64] | None = None
        # Fields that change far less often than every tick, converted once per new object.
        self._no_applied = (_NAN,) * n
        self._tel: Telemetry | None = None
        self._applied = self._no_applied
        self._link: LinkState | None = None
        self._link_code = _NAN
        self._state: ControllerState | None = None
        self._state_code = _NAN

    def record(
        self,
        t_s: float,
        planned: Pose2D | None,
        cmd: Twist2D,
        duty: Sequence[float],
        pose: PoseSample | None,
        status: DriverStatus,
        t0_s: float,
    ) -> None:
        """One row at ``t_s`` (s since the start): the planned pose, the command and its duty
        (one per motor), the measured ``pose`` (its capture time made relative to ``t0_s``, the
        run's start on the pose's clock) and the driver's ``status``. What is unknown is NaN."""
        if len(duty) != self._n:
            raise InvalidParameter("duty", tuple(duty), f"must have one value per motor ({self._n})")
        tel = status.telemetry
        if tel is not self._tel:
            self._tel = tel
            if tel is None or len(tel.duty) != self._n:
                self._applied = self._no_applied
            else:
                self._applied = tuple([counts_to_duty(d) for d in tel.duty])
        if status.link is not self._link:
            self._link = status.link
            self._link_code = _LINK_CODE[status.link]
        state = status.state
        if state is not self._state:
            self._state = state
            self._state_code = _NAN if state is None else float(state.value)
        rtt = status.stats.rtt_ms_last
        age = status.telemetry_age_s
        if pose is None:
            meas = _NO_MEAS
        else:
            p = pose.pose
            meas = (p.x_m, p.y_m, p.heading_rad, pose.t_s - t0_s)
        row = [
            t_s,
            *(_NO_PLAN if planned is None else (planned.x_m, planned.y_m, planned.heading_rad)),
            cmd.vx_m_s, cmd.vy_m_s, cmd.wz_rad_s,
            *duty,
            *meas,
            *self._applied,
            self._link_code, self._state_code,
            _NAN if rtt is None else rtt,
            _NAN if age is None else age,
        ]  # fmt: skip
        self._rows.append(row)
        self._table = None
        if self._sink is not None:
            self._sink(np.array([row], dtype=np.float64))

    def rows(self) -> npt.NDArray[np.float64]:
        """Every row recorded so far, (N, len(columns)); read-only."""
        if self._table is None:
            table = np.array(self._rows, dtype=np.float64).reshape(len(self._rows), self.layout.width)
            table.setflags(write=False)
            self._table = table
        return self._table

    def metrics(self, planned_s: float | None) -> dict[str, float]:
        """Final position (m) and heading (deg) error (the mean pose of the last
        ``FINAL_WINDOW_S`` of frames against the last planned pose), RMS and max position
        error (m) of the measured pose against the plan at the capture time, actual and
        planned duration (s)."""
        if not self._rows:
            return {"samples": 0.0}
        return metrics_from_rows(self.rows(), self.layout.motor_count, self._plan, planned_s)
