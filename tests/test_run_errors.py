"""The one computation of a run's final errors (``omniball.planner.run_errors``) and the sample
table's layout (``omniball.planner.sample_layout``): pure, no hardware."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from omniball.planner.errors import InvalidParameter
from omniball.planner.run_errors import circular_mean, final_error, settled_pose
from omniball.planner.sample_layout import layout_of, sample_layout
from omniball.planner.state import Pose2D

GOAL = Pose2D(3.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("final", "position_m", "heading_deg", "x_m", "y_m"),
    [
        (Pose2D(3.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0),
        (Pose2D(2.88, 0.0, 0.0), 0.12, 0.0, -0.12, 0.0),  # short along x (the paper's line)
        (Pose2D(3.03, 0.04, 0.0), 0.05, 0.0, 0.03, 0.04),
        (Pose2D(3.0, 0.0, math.radians(-4.0)), 0.0, -4.0, 0.0, 0.0),  # the paper's 4° short turn
        (Pose2D(3.0, 0.0, math.radians(350.0)), 0.0, -10.0, 0.0, 0.0),  # wrapped, signed
        (Pose2D(3.0, 0.0, math.radians(190.0)), 0.0, -170.0, 0.0, 0.0),
    ],
)
def test_final_error_table(
    final: Pose2D, position_m: float, heading_deg: float, x_m: float, y_m: float
) -> None:
    e = final_error(final, GOAL)
    assert e.position_m == pytest.approx(position_m, abs=1e-12)
    assert e.heading_deg == pytest.approx(heading_deg, abs=1e-9)
    assert (e.x_m, e.y_m) == pytest.approx((x_m, y_m), abs=1e-12)


finite = st.floats(-50.0, 50.0, allow_nan=False)
angle = st.floats(-20.0, 20.0, allow_nan=False)


@given(finite, finite, angle, finite, finite, angle)
def test_final_error_is_eq_5_and_a_wrapped_eq_6(
    x: float, y: float, th: float, gx: float, gy: float, gth: float
) -> None:
    e = final_error(Pose2D(x, y, th), Pose2D(gx, gy, gth))
    assert e.position_m == pytest.approx(math.hypot(e.x_m, e.y_m))
    assert -180.0 - 1e-9 <= e.heading_deg <= 180.0 + 1e-9
    assert math.isclose(math.cos(math.radians(e.heading_deg)), math.cos(th - gth), abs_tol=1e-9)


def test_settled_pose_averages_the_window_only_and_the_heading_on_the_circle() -> None:
    t = np.array([0.0, 1.0, 1.6, 1.8, 2.0])
    x = np.array([9.0, 9.0, 1.0, 2.0, 3.0])
    y = np.zeros(5)
    # Across ±π: an arithmetic mean would give about 0, the circular mean is π.
    th = np.array([0.0, 0.0, math.pi - 0.1, -math.pi + 0.1, math.pi])
    pose = settled_pose(t, x, y, th, end_s=2.0, window_s=0.5)
    assert pose is not None
    assert pose.x_m == pytest.approx(2.0) and pose.y_m == 0.0
    assert abs(math.remainder(pose.heading_rad - math.pi, math.tau)) < 1e-12
    assert settled_pose(t, x, y, th, end_s=10.0, window_s=0.5) is None
    assert circular_mean(np.array([0.2, 0.4])) == pytest.approx(0.3)


@pytest.mark.parametrize("n", [3, 4, 6])
def test_the_layout_names_every_slice_by_its_columns(n: int) -> None:
    lay = sample_layout(n)
    cols = lay.columns
    assert lay.width == len(cols) == 15 + 2 * n
    assert cols[lay.t] == "t_s"
    assert cols[lay.plan] == ("plan_x_m", "plan_y_m", "plan_heading_rad")
    assert cols[lay.cmd] == ("cmd_vx_m_s", "cmd_vy_m_s", "cmd_wz_rad_s")
    assert cols[lay.duty] == tuple(f"duty_{i}" for i in range(n))
    assert cols[lay.meas] == ("meas_x_m", "meas_y_m", "meas_heading_rad", "meas_t_s")
    assert [cols[i] for i in (lay.meas_x, lay.meas_y, lay.meas_heading, lay.meas_t)] == list(cols[lay.meas])
    assert cols[lay.applied] == tuple(f"applied_duty_{i}" for i in range(n))
    tail = (lay.link_code, lay.controller_state, lay.rtt_ms, lay.telemetry_age_s)
    assert [cols[i] for i in tail] == ["link_code", "controller_state", "rtt_ms", "telemetry_age_s"]
    assert layout_of(list(cols)) is lay


def test_a_table_of_another_layout_is_refused_by_name() -> None:
    with pytest.raises(InvalidParameter, match="sample_columns"):
        layout_of(("t_s", "x_m"))
    cols = list(sample_layout(4).columns)
    cols[8], cols[9] = cols[9], cols[8]
    with pytest.raises(InvalidParameter, match="sample layout"):
        layout_of(cols)
    with pytest.raises(InvalidParameter, match="motor_count"):
        sample_layout(0)
