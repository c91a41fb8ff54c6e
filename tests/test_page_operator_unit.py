"""Pure parts of the operator page of issue 16, without a browser: the live run buffer, chart
CSV, replay stepping and clock, the colour legend, jog sessions apart from plan runs, segment
table units, calibration outcomes in words, the shortcut help and the Activate label."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from omniball.planner.geometry import PRESETS as GEOMETRIES
from omniball.planner.params import ATOM_GEN2
from omniball.planner.state import Pose2D
from omniball.web.calibration_view import outcome_words
from omniball.web.chart_export import ChartTable, ExportRefused
from omniball.web.formatting import metrics_compare_md, metrics_md, runs_table_md, segment_table_md
from omniball.web.live_run import LiveRunBuffer, live_caption
from omniball.web.panels_params import activate_label
from omniball.web.replay import (
    SPEEDS,
    advance,
    next_waypoint_time,
    replay_legend,
    speed_label,
    step_to_next,
    stops_passed,
    waypoint_times,
)
from omniball.web.service import ConsoleStatus, ParamSetInfo, RunProgress, RunSummary, RunTrace
from omniball.web.shortcuts import SHORTCUTS, shortcuts_html


def _status(
    run_id: int | None, t: float, planned: Pose2D | None, pose: Pose2D, kind: str = "plan"
) -> ConsoleStatus:
    run = None if run_id is None else RunProgress(run_id, kind, t, 10.0, planned)
    return ConsoleStatus(
        "connected", "ARMED", "run", False, pose, run, None, 1.0, 0, 0, 0, (0.1, -0.2, 0.3, -0.4), run_id, ""
    )


# ----- live run buffer
def test_live_buffer_records_plan_runs_only_and_restarts_per_run() -> None:
    buf = LiveRunBuffer(("a", "b", "c", "d"))
    assert not buf.feed(_status(None, 0.0, None, Pose2D(0, 0, 0)))  # idle
    assert not buf.feed(_status(3, 0.5, None, Pose2D(0, 0, 0), kind="jog"))  # a jog has no plan
    assert buf.feed(_status(4, 0.0, Pose2D(0, 0, 0), Pose2D(0, 0, 0)))
    assert buf.feed(_status(4, 0.1, Pose2D(0.3, 0.4, math.radians(179)), Pose2D(0, 0, math.radians(-179))))
    assert not buf.feed(_status(4, 0.1, Pose2D(9, 9, 0), Pose2D(0, 0, 0)))  # the same read twice
    d = buf.data()
    assert d.count == 2 and d.run_id == 4
    assert d.error_mm.tolist() == pytest.approx([0.0, 500.0])  # 0.3, 0.4 m → 500 mm
    assert abs(d.planned_heading_deg[-1] - 179.0) < 1e-9
    assert [x[-1] for x in d.duty] == pytest.approx([0.1, -0.2, 0.3, -0.4])
    assert "Run #4 live" in live_caption(d, True) and "max 500.0 mm" in live_caption(d, True)
    assert buf.feed(_status(5, 0.0, Pose2D(1, 1, 0), Pose2D(1, 1, 0)))
    assert buf.data().count == 1 and buf.run_id == 5


def test_live_heading_is_unwrapped_across_pi() -> None:
    buf = LiveRunBuffer(("a",))
    for i, deg in enumerate((170.0, 179.0, -179.0, -170.0)):
        p = Pose2D(0, 0, math.radians(deg))
        buf.append(i * 0.1, p, p, (0.0,))
    assert np.diff(buf.data().measured_heading_deg).tolist() == pytest.approx([9.0, 2.0, 9.0])


def test_live_data_is_strided_for_the_charts_but_complete_for_csv() -> None:
    buf = LiveRunBuffer(("a", "b"))
    for i in range(2500):
        buf.append(i * 0.01, Pose2D(i * 1e-3, 0, 0), Pose2D(i * 1e-3, 0.001, 0), (0.5, -0.5))
    shown = buf.data()
    assert shown.count <= 901 and shown.t_s[-1] == pytest.approx(24.99)  # the last sample is kept
    table = buf.data(max_points=None).table()
    lines = table.csv().splitlines()
    assert len(lines) == 2501
    assert lines[0] == (
        "t_s,planned_x_m,measured_x_m,planned_y_m,measured_y_m,planned_heading_deg,"
        "measured_heading_deg,position_error_mm,duty_a,duty_b"
    )
    assert lines[2].split(",")[7] == "1"  # 1 mm off in y


# ----- chart CSV
def test_chart_csv_headers_carry_units_and_nan_is_empty() -> None:
    t = ChartTable((("t_s", np.array([0.0, 0.5])), ("vx_m_s", np.array([1.25, math.nan]))))
    assert t.csv() == "t_s,vx_m_s\n0,1.25\n0.5,\n"


@pytest.mark.parametrize(
    ("columns", "message"),
    [
        ((("t", np.zeros(2)),), "'t': the header must end in its unit"),
        ((("x_m", np.zeros(2)), ("y_m", np.zeros(3))), "different lengths"),
    ],
)
def test_chart_table_refuses_unitless_or_ragged_columns(
    columns: tuple[tuple[str, np.ndarray], ...], message: str
) -> None:
    with pytest.raises(ExportRefused, match=message):
        ChartTable(columns)


def test_preview_csv_has_every_chart_column_with_units() -> None:
    from omniball.planner.plan import WaypointMode, plan_path
    from omniball.planner.waypoints import Waypoint
    from omniball.web.charts import preview_data

    plan = plan_path(
        (Waypoint(0, 0, 0), Waypoint(1, 0, 90)), ATOM_GEN2, GEOMETRIES["diamond-4"], 0.01, WaypointMode.STOP
    )
    head, *rows = preview_data(plan).table().csv().splitlines()
    names = [b.name for b in GEOMETRIES["diamond-4"].balls]
    duty = [f"duty_{n}" for n in names]
    chart = ["t_s", "vx_m_s", "vy_m_s", "wz_deg_s", "distance_m", "angle_deg"]
    assert head.split(",") == [*chart, *duty, "saturated"]
    last = rows[-1].split(",")
    assert float(last[0]) == pytest.approx(plan.duration_s, abs=0.011)
    assert float(last[4]) == pytest.approx(1.0, abs=1e-3)  # m
    assert float(last[5]) == pytest.approx(math.degrees(float(plan.samples.angle_rad[-1])), rel=1e-5)  # °


# ----- replay clock and stepping
def test_speeds_and_labels() -> None:
    assert [speed_label(s) for s in SPEEDS] == ["0.25×", "0.5×", "1×", "2×", "4×", "8×"]


@given(
    st.floats(0.0, 10.0), st.floats(0.0, 0.2), st.sampled_from(SPEEDS), st.floats(0.5, 20.0), st.booleans()
)
def test_advance_stays_within_the_run(t: float, dt: float, speed: float, duration: float, loop: bool) -> None:
    t = min(t, duration)
    new, playing = advance(t, dt, speed, duration, loop)
    assert 0.0 <= new <= duration
    if t + dt * speed < duration:
        assert playing and new == pytest.approx(t + dt * speed)
    elif loop:
        assert playing and new == pytest.approx(math.fmod(t + dt * speed, duration))
    else:
        assert not playing and new == duration


def _stop_trace() -> RunTrace:
    """Two stop-mode moves: 0 → 1 m in 0..2 s (rest at 2 s), then a 90° turn 2..3 s, rest to 3.5 s."""
    t = np.arange(0.0, 3.5001, 0.01)
    s = np.clip(t / 2.0, 0, 1)
    x = 0.5 - 0.5 * np.cos(np.pi * s)  # zero speed at both ends
    r = np.clip(t - 2.0, 0, 1)
    th = (math.pi / 2) * (0.5 - 0.5 * np.cos(np.pi * r))
    z = np.zeros_like(t)
    return RunTrace(1, t + 100.0, x, z, th, x, z, th)


def test_waypoint_times_are_the_plans_stops_and_the_end() -> None:
    times = waypoint_times(_stop_trace())
    assert times.tolist() == pytest.approx([2.0, 3.0, 3.5], abs=0.03)
    assert next_waypoint_time(times, 0.0) == pytest.approx(2.0, abs=0.03)
    assert next_waypoint_time(times, times[0]) == pytest.approx(3.0, abs=0.03)  # strictly after
    assert next_waypoint_time(times, 3.5) == pytest.approx(3.5, abs=0.03)  # none left: the end


def test_next_waypoint_on_a_stepped_slider_reaches_every_stop() -> None:
    times = np.array([2.013, 3.487, 3.71])
    t, seen = 0.0, []
    for _ in range(4):
        t = step_to_next(times, t, 0.05, 3.7)
        seen.append((round(t, 3), stops_passed(times, t, 0.05)))
    # Rounded up to the step, so each stop is counted; the end clamps (3.71 → 3.7 still counts).
    assert seen == [(2.05, 1), (3.5, 2), (3.7, 3), (3.7, 3)]


def test_waypoint_times_of_short_traces() -> None:
    z = np.zeros(1)
    assert waypoint_times(RunTrace(1, z, z, z, z, z, z, z)).size == 0
    assert next_waypoint_time(np.zeros(0), 1.0) == 0.0


def test_legend_names_each_line_and_its_colour() -> None:
    colours = {"planned": (40, 110, 230), "measured": (230, 90, 30), "overlay": (150, 40, 180)}
    entries = replay_legend(7, 9, colours)
    assert [(e.label, e.hex) for e in entries] == [
        ("planned, run #7", "#286ee6"),
        ("measured, run #7", "#e65a1e"),
        ("measured, run #9 (overlay)", "#9628b4"),
    ]
    assert [e.label for e in replay_legend(3, None, colours, jog=True)] == ["measured, run #3"]


# ----- runs, jog sessions, metrics
def _run(run_id: int, kind: str = "plan", **metrics: float) -> RunSummary:
    return RunSummary(run_id, kind, "completed", 1.7e9, 1.7e9 + 11, "L" if kind != "jog" else None, 3, 11.2,
                      10.7 if kind != "jog" else None, metrics)  # fmt: skip


def test_jog_sessions_are_listed_apart_without_an_error() -> None:
    md = runs_table_md([_run(9, "jog", final_position_error_m=0.4), _run(8, final_position_error_m=0.004)])
    plans, jogs = md.split("**Jog sessions**")
    assert "| 8 | plan |" in plans and "| 9 " not in plans
    assert "| 9 |" in jogs and "400 mm" not in md and "final err" not in jogs
    assert "_No plan runs yet._" in runs_table_md([_run(9, "jog")])
    jog = metrics_md(_run(9, "jog", final_position_error_m=0.4, rms_position_error_m=0.1, samples=300))
    assert "error" not in jog and "planned" not in jog and "| samples | 300 |" in jog


def test_metrics_compare_header_carries_the_legend_colours() -> None:
    md = metrics_compare_md(_run(1), _run(2), ("#e65a1e", "#9628b4"))
    head = md.splitlines()[0]
    assert head.index("#e65a1e") < head.index("run #1") < head.index("#9628b4") < head.index("run #2")


def test_segment_table_columns_carry_units() -> None:
    from omniball.planner.plan import WaypointMode, plan_path
    from omniball.planner.waypoints import Waypoint

    plan = plan_path((Waypoint(0, 0, 0), Waypoint(1, 0, 0)), ATOM_GEN2, GEOMETRIES["diamond-4"], 0.01,
                     WaypointMode.STOP)  # fmt: skip
    head = [c.strip() for c in segment_table_md(plan).splitlines()[0].strip("|").split("|")]
    assert head == ["seg", "DOF", "case", "t1 s", "t2 s", "t3 s", "peak m/s or °/s", "WR m or °"]


# ----- calibration outcomes in words
def _job(outcome: str, iterations: list[dict[str, float]]) -> dict[str, object]:
    return {"id": 1, "status": outcome, "result": {"outcome": outcome, "iterations": iterations}}


@pytest.mark.parametrize(
    ("outcome", "iterations", "expected"),
    [
        (
            "stable",
            [{"residual_m": 0.08, "residual_deg": 0.5, "max_change": 0.2},
             {"residual_m": 0.049, "residual_deg": 0.4, "max_change": 0.013}],
            "**Stable** after 2 iterations: the parameters changed < 2 % between iterations (largest change "
            "1.3 %), so another iteration would not help; residual 4.9 cm is above your 2 cm threshold; "
            "residual 0.4° is within your 1° threshold.",
        ),
        (
            "converged",
            [{"residual_m": 0.012, "residual_deg": 0.3}],
            "**Converged** after 1 iteration: residual 1.2 cm is within your 2 cm threshold; "
            "residual 0.3° is within your 1° threshold.",
        ),
        (
            "max_iterations",
            [{"residual_m": 0.05, "residual_deg": 2.5, "max_change": 0.075}],
            "**Stopped at the iteration limit** (1 iteration): residual 5 cm is above your 2 cm threshold; "
            "residual 2.5° is above your 1° threshold; the limits still changed by 7.5 % in the last one.",
        ),
        ("aborted", [], "**Cancelled** after 0 iterations: no new parameter set."),
    ],
)  # fmt: skip
def test_calibration_outcome_in_words(
    outcome: str, iterations: list[dict[str, float]], expected: str
) -> None:
    assert outcome_words(_job(outcome, iterations), 2.0, 1.0) == expected


def test_no_words_before_a_result() -> None:
    assert outcome_words(None, 2.0, 1.0) == ""
    assert outcome_words({"id": 1, "status": "running", "result": None}, 2.0, 1.0) == ""


# ----- help and labels
def test_shortcut_help_lists_jog_estop_and_camera_keys() -> None:
    body = shortcuts_html()
    for key in ("I / K", "J / L", "U / O", "Space", "W / S", "Q / E", "?"):
        assert f"<kbd>{key}</kbd>" in body
    assert [g for g, _ in SHORTCUTS] == ["Safety", "Jog (hold; owner only)", "Camera (3D view)", "Help"]
    # The jog keys are teleop.js's.
    from omniball.web.teleop import teleop_js

    keys = 'i: ["vx", 1], k: ["vx", -1], j: ["vy", 1], l: ["vy", -1], u: ["wz", 1], o: ["wz", -1]'
    assert keys in teleop_js()


def test_activate_label_comes_from_the_chosen_version() -> None:
    info = ParamSetInfo(3, "paper-edit", ATOM_GEN2, "edit", 1, 0.0, False)
    assert activate_label(info) == "Activate #3 “paper-edit”"
    active = ParamSetInfo(1, "paper", ATOM_GEN2, "factory", None, 0.0, True)
    assert activate_label(active) == "Activate #1 “paper” (active now)"
    assert "Version" not in activate_label(None) and "pick a version" in activate_label(None)


# ----- screenshots: `make test` never writes the tracked README pictures
class _FakePage:
    def screenshot(self, path: str) -> None:
        Path(path).write_bytes(b"\x89PNG fake")


def test_readme_shot_writes_docs_only_under_make_screenshots(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tests import readme_shots

    monkeypatch.setattr(readme_shots, "ARTIFACTS", tmp_path / "artifacts")
    monkeypatch.setattr(readme_shots, "README_DIR", tmp_path / "docs")
    monkeypatch.delenv("OMNIBALL_README_SHOTS", raising=False)
    readme_shots.readme_shot(_FakePage(), "x")
    assert (tmp_path / "artifacts" / "x.png").exists() and not (tmp_path / "docs").exists()
    monkeypatch.setenv("OMNIBALL_README_SHOTS", "1")
    readme_shots.readme_shot(_FakePage(), "x")
    assert (tmp_path / "docs" / "x.png").read_bytes() == b"\x89PNG fake"


def test_no_test_names_the_tracked_screenshots_folder() -> None:
    """Only tests/readme_shots.py may write docs/screenshots/ (a test once wrote over
    docs/screenshots/calibrate.png and left every clone dirty)."""
    here = Path(__file__).resolve().parent
    pattern = re.compile(r"""["']docs/screenshots|["']docs["']\s*\)?\s*/\s*["']screenshots""")
    offenders = [
        p.name for p in here.glob("*.py")
        if p.name not in ("readme_shots.py", Path(__file__).name) and pattern.search(p.read_text())
    ]  # fmt: skip
    assert offenders == []
