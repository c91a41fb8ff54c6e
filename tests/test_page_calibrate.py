"""The Calibrate tab's pure view of a calibration job (web/calibration_view.py): phase, config
validation, progress, status line, convergence series and the diff table. The widgets
themselves are covered by test_browser.py."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from omniball.planner.errors import InvalidParameter
from omniball.server.console.calibrations import calibration_executors
from omniball.server.settings import RobotKind, Settings
from omniball.web.calibration_view import (
    EXECUTOR_BY_LABEL,
    EXECUTOR_LABELS,
    LIMITS,
    JobPhase,
    calibration_config,
    convergence_series,
    diff_table_md,
    executor_note_md,
    job_phase,
    job_status_md,
    progress_value,
    result_md,
)

ALL = {"rotate90": True, "line3m": True, "lpath": True}


def _params(scale: float) -> dict[str, Any]:
    return {
        "linear": {"max_speed_m_s": 1.0 * scale, "accel_m_s2": 0.5 * scale, "decel_m_s2": 0.8},
        "angular": {"max_speed_deg_s": 120.0, "accel_deg_s2": 40.0 * scale, "decel_deg_s2": 90.0},
        "drive": {"latency_s": 0.0},
    }


def _job(status: str = "running", **extra: Any) -> dict[str, Any]:
    job: dict[str, Any] = {
        "id": 7,
        "status": status,
        "progress": {
            "iteration": 2, "max_iterations": 5, "stage": "validating", "runs_done": 3, "runs_max": 12,
            "message": "rotate90 run 1/2", "residual_m": 0.0234, "residual_deg": 3.5, "params": _params(1.0),
        },
        "history": [],
        "result": None,
        "decision": None,
        "error": None,
    }  # fmt: skip
    job.update(extra)
    return job


DIFF = [
    {"name": "linear.max_speed_m_s", "old": 1.143, "new": 1.19776, "sigma": 0.0037, "change_pct": 4.7909},
    {"name": "angular.decel_deg_s2", "old": 92.25, "new": 83.5528, "sigma": 2.0806, "change_pct": -9.4278},
    {"name": "drive.front.deadband_duty", "old": 0.0, "new": 0.0059, "sigma": None, "change_pct": None},
]


# ----- phase
def test_phase_follows_status_result_and_decision() -> None:
    result = {"new_param_set_id": 4, "diff": DIFF, "outcome": "converged", "iterations": [{}]}
    assert job_phase(None) is JobPhase.NONE
    assert job_phase(_job()) is JobPhase.RUNNING
    assert job_phase(_job("converged", result=result)) is JobPhase.AWAITING_DECISION
    assert job_phase(_job("converged", result=result, decision="accepted")) is JobPhase.DONE
    assert job_phase(_job("aborted")) is JobPhase.DONE
    no_set = {**result, "new_param_set_id": None}
    assert job_phase(_job("max_iterations", result=no_set)) is JobPhase.DONE


# ----- config from the inputs
def test_config_keeps_ticked_experiments_in_order_and_converts_counts() -> None:
    ticked = {"lpath": True, "rotate90": True, "line3m": False}
    cfg = calibration_config(ticked, 1.0, 3.0, 2.0, 1.0, "virtual")
    assert cfg == {
        "experiments": ["rotate90", "lpath"], "repeat": 1, "max_iterations": 3,
        "threshold_cm": 2.0, "threshold_deg": 1.0, "executor": "virtual",
    }  # fmt: skip
    assert isinstance(cfg["repeat"], int) and isinstance(cfg["max_iterations"], int)


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (({"rotate90": False}, 5, 5, 2, 1, "virtual"), "experiments"),
        ((ALL, 0, 5, 2, 1, "virtual"), "repeat"),
        ((ALL, 2.5, 5, 2, 1, "virtual"), "repeat"),
        ((ALL, 5, 51, 2, 1, "virtual"), "max_iterations"),
        ((ALL, 5, math.nan, 2, 1, "virtual"), "max_iterations"),
        ((ALL, 5, 5, 0.0, 1, "virtual"), "threshold_cm"),
        ((ALL, 5, 5, 2, math.inf, "virtual"), "threshold_deg"),
        ((ALL, 5, 5, 2, 1, "sim"), "executor"),
        ((ALL, 5, 5, 2, 1, "virtual simulator (fast)"), "executor"),  # a label, not the key
    ],
)
def test_config_rejects_bad_inputs_naming_the_field(args: tuple[Any, ...], field: str) -> None:
    with pytest.raises(InvalidParameter) as err:
        calibration_config(*args)
    assert err.value.field == field and field in str(err.value)


def test_config_passes_either_executor_and_the_labels_map_back_to_it() -> None:
    assert set(EXECUTOR_LABELS) == {"virtual", "live"}
    for key, label in EXECUTOR_LABELS.items():
        assert EXECUTOR_BY_LABEL[label] == key
        assert calibration_config(ALL, 5, 5, 2, 1, key)["executor"] == key
    with pytest.raises(InvalidParameter) as err:
        calibration_config(ALL, 5, 5, 2, 1, "sim")
    assert "'virtual'" in str(err.value) and "'live'" in str(err.value)  # the rule lists the choices


@pytest.mark.parametrize(
    ("robot", "offered"), [(RobotKind.SIM, ("virtual", "live")), (RobotKind.SERIAL, ("live",))]
)
def test_console_offers_the_virtual_clock_only_with_the_simulator(
    robot: RobotKind, offered: tuple[str, ...]
) -> None:
    assert tuple(calibration_executors(Settings(robot=robot))) == offered
    assert all(e in EXECUTOR_LABELS for e in offered)  # the tab has a label for each


def test_executor_note_says_what_each_executor_means() -> None:
    virtual, live = executor_note_md("virtual"), executor_note_md("live")
    assert "virtual clock" in virtual and "idle" in virtual
    for part in ("real time", "returns to its start", "3 m × 3 m", "11 m straight ahead", "idle"):
        assert part in live, (part, live)


# ----- progress and status
@given(st.integers(0, 500), st.integers(0, 500))
def test_progress_is_runs_done_of_runs_max_within_0_100(done: int, most: int) -> None:
    job = _job()
    job["progress"] |= {"runs_done": done, "runs_max": most}
    value = progress_value(job)
    assert 0.0 <= value <= 100.0
    if most:
        assert value == pytest.approx(100.0 * min(done / most, 1.0))


def test_progress_is_full_once_finished_and_empty_without_job() -> None:
    assert progress_value(_job()) == pytest.approx(25.0)
    assert progress_value(_job("converged")) == 100.0
    assert progress_value(None) == 0.0


def test_status_line_names_job_iteration_stage_runs_and_residual_in_cm() -> None:
    text = job_status_md(_job())
    parts = ("#7: running", "iteration 2/5", "validating", "runs 3/12", "2.34 cm", "3.50°", "run 1/2")
    for part in parts:
        assert part in text, (part, text)
    failed = job_status_md(_job("failed", error="RuntimeError: boom", progress=None))
    assert "failed" in failed and "RuntimeError: boom" in failed and "iteration" not in failed
    assert "accepted" in job_status_md(_job("converged", decision="accepted"))
    assert "no calibration" in job_status_md(None)


# ----- convergence chart series
def test_series_converts_residuals_and_normalises_limits_to_first_iteration() -> None:
    history = [
        {"iteration": 2, "residual_m": 0.015, "residual_deg": 1.2, "params": _params(1.1)},
        {"iteration": 1, "residual_m": 0.030, "residual_deg": 4.0, "params": _params(1.0)},
    ]
    s = convergence_series(_job(history=history))
    assert s.count == 2 and len(s.limits_pct) == len(LIMITS) == 6
    np.testing.assert_allclose(s.iteration, [1.0, 2.0])  # sorted by iteration
    np.testing.assert_allclose(s.residual_cm, [3.0, 1.5])
    np.testing.assert_allclose(s.residual_deg, [4.0, 1.2])
    by_label = dict(zip((label for label, _, _ in LIMITS), s.limits_pct, strict=True))
    np.testing.assert_allclose(by_label["lin v"], [100.0, 110.0])
    np.testing.assert_allclose(by_label["ang a"], [100.0, 110.0])
    np.testing.assert_allclose(by_label["lin d"], [100.0, 100.0])


def test_series_is_empty_without_history_and_nan_for_missing_values() -> None:
    assert convergence_series(None).count == 0
    assert convergence_series(_job()).count == 0
    broken = _params(1.0)
    broken["linear"]["accel_m_s2"] = 0.0
    history = [
        {"iteration": 1, "residual_m": None, "residual_deg": 2.0, "params": broken},
        {"iteration": 2, "residual_m": 0.01, "residual_deg": 1.0, "params": {}},
    ]
    s = convergence_series(_job(history=history))
    assert math.isnan(s.residual_cm[0]) and s.residual_cm[1] == pytest.approx(1.0)
    lin_a = s.limits_pct[[label for label, _, _ in LIMITS].index("lin a")]
    assert np.isnan(lin_a).all()  # a zero first value cannot be normalised
    assert s.limits_pct[0][0] == pytest.approx(100.0) and math.isnan(s.limits_pct[0][1])


# ----- diff table
def _cells(table: str, name: str) -> list[str]:
    row = next(line for line in table.splitlines() if line.startswith(f"| {name} "))
    return [c.strip() for c in row.strip("|").split("|")]


def test_diff_table_has_one_row_per_parameter_with_sigma_and_signed_change() -> None:
    table = diff_table_md(DIFF)
    lines = table.splitlines()
    assert lines[0] == "| parameter | old | new | ±σ | change % |"
    assert len(lines) == 2 + len(DIFF)
    assert _cells(table, "linear.max_speed_m_s")[1:] == ["1.143", "1.198", "0.0037", "+4.8"]
    assert _cells(table, "angular.decel_deg_s2")[1:] == ["92.25", "83.55", "2.1", "-9.4"]
    assert _cells(table, "drive.front.deadband_duty")[1:] == ["0", "0.0059", "–", "–"]
    assert "no parameter changes" in diff_table_md([])


def test_result_text_names_outcome_and_new_set_only_once_there_is_a_result() -> None:
    assert result_md(_job()) == ""
    result = {"new_param_set_id": 4, "diff": DIFF, "outcome": "max_iterations", "iterations": [{}, {}]}
    text = result_md(_job("max_iterations", result=result))
    assert "max_iterations after 2 iteration(s)" in text and "#4" in text
    assert "| linear.max_speed_m_s |" in text
    none = result_md(_job("aborted", result={**result, "new_param_set_id": None, "diff": []}))
    assert "no new parameter set" in none
