"""The layout of a run's sample table: one row per control tick, units in the column names,
times in seconds since the run began.

``SampleLayout`` names the column slices, so the recorder, the stored-run readers (metrics,
logs, export) and the page index rows by name (``layout.meas``), never by offset. Duty columns
are fractions of full scale in [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

from omniball.planner.errors import InvalidParameter

_HEAD = ("t_s", "plan_x_m", "plan_y_m", "plan_heading_rad", "cmd_vx_m_s", "cmd_vy_m_s", "cmd_wz_rad_s")
_MEAS = ("meas_x_m", "meas_y_m", "meas_heading_rad", "meas_t_s")
_TAIL = ("link_code", "controller_state", "rtt_ms", "telemetry_age_s")


@dataclass(frozen=True, slots=True)
class SampleLayout:
    """Columns of the sample table for ``motor_count`` motors, in order:

    ``t`` (time), ``plan`` (planned x, y m, heading rad), ``cmd`` (commanded vx, vy m/s,
    wz rad/s), ``duty`` (commanded, per motor), ``meas`` (measured x, y m, heading rad, capture
    time s since the start: ``meas_x`` .. ``meas_t``), ``applied`` (the duty the controller
    reported applying, per motor), then ``link_code``, ``controller_state``, ``rtt_ms``,
    ``telemetry_age_s``. Build it with :func:`sample_layout`."""

    motor_count: int
    columns: tuple[str, ...]
    t: int
    plan: slice
    cmd: slice
    duty: slice
    meas: slice
    meas_x: int
    meas_y: int
    meas_heading: int
    meas_t: int
    applied: slice
    link_code: int
    controller_state: int
    rtt_ms: int
    telemetry_age_s: int

    @property
    def width(self) -> int:
        """Number of columns."""
        return len(self.columns)


@cache
def sample_layout(motor_count: int) -> SampleLayout:
    """The layout for ``motor_count`` motors (one shared instance per count)."""
    n = motor_count
    if not (isinstance(n, int) and n > 0):
        raise InvalidParameter("motor_count", n, "must be a positive integer")
    j = len(_HEAD) + n  # first measured column
    k = j + 4 + n  # first column after the applied duty
    duty = tuple(f"duty_{i}" for i in range(n))
    cols = (*_HEAD, *duty, *_MEAS, *(f"applied_{d}" for d in duty), *_TAIL)
    return SampleLayout(
        n, cols, 0, slice(1, 4), slice(4, 7), slice(len(_HEAD), j), slice(j, j + 4), j, j + 1, j + 2,
        j + 3, slice(j + 4, k), k, k + 1, k + 2, k + 3,
    )  # fmt: skip


def layout_of(columns: tuple[str, ...] | list[str]) -> SampleLayout:
    """The layout a stored table's ``columns`` follow (InvalidParameter if they follow none)."""
    n = sum(1 for c in columns if c.startswith("duty_"))
    if n == 0 or sample_layout(n).columns != tuple(columns):
        raise InvalidParameter("sample_columns", tuple(columns), "are not a run's sample layout")
    return sample_layout(n)
