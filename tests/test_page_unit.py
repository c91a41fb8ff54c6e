"""Page logic without a browser: ground picking, waypoint edits with undo, validation messages,
the shared path and its throttled replan, chart data, markdown tables, replay interpolation and
the teleop injection text. The viser widgets themselves are covered by test_browser.py."""

from __future__ import annotations

import json
import math
import re
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import PRESETS as GEOMETRIES
from omniball.planner.params import ATOM_GEN2, DofLimits, MotionParams
from omniball.planner.plan import Plan, WaypointMode, plan_path
from omniball.planner.profile import ProfileCase
from omniball.planner.state import Pose2D
from omniball.planner.waypoints import Waypoint
from omniball.web.charts import preview_data
from omniball.web.editing import (
    PRESETS,
    EditRefused,
    WaypointList,
    ground_hit,
    nearest_waypoint,
    validate_waypoint,
    wxyz_from_yaw,
    yaw_from_wxyz,
)
from omniball.web.formatting import (
    export_links_md,
    metric_label,
    metrics_compare_md,
    metrics_md,
    metrics_summary_md,
    params_diff_md,
    progress_text,
    runs_table_md,
    segment_table_md,
    status_md,
)
from omniball.web.panels_params import params_from_inputs
from omniball.web.replay import frame_at, measured_xy, trace_duration_s
from omniball.web.service import (
    ClientInfo,
    ClientKind,
    ConsoleStatus,
    ParamSetInfo,
    RunSummary,
    RunTrace,
    Takeover,
)
from omniball.web.shared_path import NO_PLAN, REPLAN_MIN_INTERVAL_S, SharedPath
from omniball.web.teleop import pad_iframe_html, teleop_source

DIAMOND = GEOMETRIES["diamond-4"]
coord = st.floats(-9.0, 9.0, allow_nan=False)


def _plan(waypoints: tuple[Waypoint, ...], params: MotionParams = ATOM_GEN2) -> Plan:
    return plan_path(waypoints, params, DIAMOND, 0.01, WaypointMode.STOP)


# ----- ground picking and headings
@given(coord, coord, st.floats(0.2, 20.0), st.floats(-5, 5), st.floats(-5, 5))
def test_ground_hit_returns_the_point_the_ray_was_aimed_at(
    x: float, y: float, height: float, dx: float, dy: float
) -> None:
    origin = (x + dx, y + dy, height)
    direction = (x - origin[0], y - origin[1], -height)
    hit = ground_hit(origin, direction)
    assert hit is not None
    assert math.isclose(hit.x_m, x, abs_tol=1e-9) and math.isclose(hit.y_m, y, abs_tol=1e-9)
    # Scaling the direction does not move the hit.
    hit2 = ground_hit(origin, tuple(3.0 * d for d in direction))
    assert hit2 is not None and math.isclose(hit2.x_m, x, abs_tol=1e-9)


@pytest.mark.parametrize(
    ("origin", "direction"),
    [
        ((0.0, 0.0, 2.0), (1.0, 0.0, 0.0)),  # parallel to the ground
        ((0.0, 0.0, 2.0), (0.0, 0.0, 1.0)),  # pointing up, away from it
        ((0.0, 0.0, -1.0), (0.0, 0.0, -1.0)),  # below the ground, pointing down
        ((0.0, float("nan"), 2.0), (0.0, 0.0, -1.0)),
        ((0.0, 0.0), (0.0, 0.0, -1.0)),
    ],
)
def test_ground_hit_misses(origin: tuple[float, ...], direction: tuple[float, ...]) -> None:
    assert ground_hit(origin, direction) is None


@given(st.floats(-math.pi + 1e-6, math.pi))
def test_yaw_round_trips_through_the_quaternion(yaw: float) -> None:
    q = wxyz_from_yaw(yaw)
    assert math.isclose(sum(v * v for v in q), 1.0, rel_tol=1e-12)
    assert math.isclose(yaw_from_wxyz(q), yaw, abs_tol=1e-9)


# ----- validation and the edit list
@pytest.mark.parametrize(
    ("x", "y", "h", "pattern"),
    [
        (float("nan"), 0.0, 0.0, r"^w\.x_m = nan: must be finite$"),
        (0.0, float("inf"), 0.0, r"^w\.y_m = inf: must be finite$"),
        (0.0, 0.0, float("nan"), r"^w\.heading_deg = nan: must be finite$"),
        (5.5, 0.0, 0.0, r"^w\.x_m = 5\.500: must be within ±5 m \(arena\)$"),
        (0.0, -7.25, 0.0, r"^w\.y_m = -7\.250: must be within ±5 m \(arena\)$"),
        (True, 0.0, 0.0, r"^w\.x_m = True: must be a number$"),
    ],
)
def test_invalid_waypoints_are_refused_with_field_value_and_rule(
    x: float, y: float, h: float, pattern: str
) -> None:
    with pytest.raises(EditRefused, match=pattern):
        validate_waypoint(x, y, h, 5.0, where="w")


def test_valid_waypoint_is_converted_to_radians() -> None:
    w = validate_waypoint(1.0, -2.0, 90.0, 5.0)
    assert (w.x_m, w.y_m) == (1.0, -2.0) and math.isclose(w.heading_rad, math.pi / 2)


def test_edits_and_undo_restore_every_previous_list() -> None:
    ed = WaypointList(5.0)
    history = [ed.waypoints]
    ed.add(0.0, 0.0)
    history.append(ed.waypoints)
    ed.add(2.0, 0.0, 45.0)
    history.append(ed.waypoints)
    assert ed.add(2.0, 2.0) == 2
    assert math.isclose(ed.waypoints[2].heading_rad, math.radians(45.0))  # inherits the heading
    history.append(ed.waypoints)
    assert ed.insert_after(0) == 1
    assert (ed.waypoints[1].x_m, ed.waypoints[1].y_m) == (1.0, 0.0)  # halfway to the next
    history.append(ed.waypoints)
    assert ed.move(1, 1) == 2
    assert ed.waypoints[2].x_m == 1.0 and ed.waypoints[1].x_m == 2.0
    history.append(ed.waypoints)
    ed.delete(0)
    history.append(ed.waypoints)
    ed.set(0, 3.0, 3.0, -30.0)
    history.append(ed.waypoints)
    ed.clear()
    assert len(ed) == 0
    for expected in reversed(history):
        assert ed.undo()
        assert ed.waypoints == expected
    assert not ed.undo() and not ed.can_undo


def test_refused_edits_change_nothing_and_record_no_undo() -> None:
    ed = WaypointList(5.0, PRESETS["3 m line"])
    before = ed.waypoints
    for bad in (
        lambda: ed.add(6.0, 0.0),
        lambda: ed.set(1, float("nan"), 0.0, 0.0),
        lambda: ed.set(7, 0.0, 0.0, 0.0),
        lambda: ed.move(0, -1),
        lambda: ed.delete(-1),
        lambda: ed.replace_all((Waypoint(0.0, 0.0, 0.0), Waypoint(9.0, 0.0, 0.0))),
    ):
        with pytest.raises(EditRefused):
            bad()
        assert ed.waypoints == before
    assert not ed.can_undo


def test_a_drag_is_one_undo_step() -> None:
    ed = WaypointList(5.0, PRESETS["3 m line"])
    start = ed.waypoints
    ed.checkpoint()
    for k in range(1, 11):
        ed.set(1, 3.0 - 0.1 * k, 0.1 * k, 0.0, record=False)
    assert ed.waypoints[1].x_m == pytest.approx(2.0)
    assert ed.undo() and ed.waypoints == start


def test_insert_after_the_last_goes_ahead_and_stays_in_the_arena() -> None:
    ed = WaypointList(1.0, (Waypoint(0.9, 0.0, 0.0),))
    ed.insert_after(0)
    assert ed.waypoints[1].x_m == 1.0  # 0.5 m ahead, clamped to the arena edge


def test_nearest_waypoint_picks_within_the_radius() -> None:
    wps = (Waypoint(0.0, 0.0, 0.0), Waypoint(1.0, 0.0, 0.0))
    assert nearest_waypoint(wps, 0.95, 0.05) == 1
    assert nearest_waypoint(wps, 0.5, 0.0) is None
    assert nearest_waypoint(wps, 0.5, 0.0, radius_m=0.6) in (0, 1)


def test_presets_are_the_papers_experiments() -> None:
    as_deg = {
        k: [(w.x_m, w.y_m, round(math.degrees(w.heading_rad), 9)) for w in v] for k, v in PRESETS.items()
    }
    assert as_deg["3×3 m L path"] == [(0, 0, 0), (3, 0, 0), (3, 0, 90), (3, 3, 90)]
    assert as_deg["3 m line"] == [(0, 0, 0), (3, 0, 0)]
    assert as_deg["90° rotation in place"] == [(0, 0, 0), (0, 0, 90)]


# ----- shared path and the throttled replan
class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_shared_path_replans_edits_at_once_and_drags_throttled() -> None:
    clock = FakeClock()
    path = SharedPath(5.0, clock)
    calls: list[int] = []

    def planner(wps: object, mode: WaypointMode) -> Plan:
        calls.append(1)
        return _plan(tuple(wps))  # type: ignore[arg-type]

    first = path.replan(planner)
    assert first is not None and first.plan is None and first.error == NO_PLAN and not calls
    path.edit(lambda ed: ed.replace_all(PRESETS["3 m line"]))
    result = path.replan(planner)
    assert result is not None and result.plan is not None and len(calls) == 1
    assert path.replan(planner) is None  # nothing changed

    clock.t += 0.01
    def drag(ed: WaypointList) -> int:
        ed.set(1, 2.0, 0.0, 0.0, record=False)
        return 1

    path.drag(drag)
    assert path.replan(planner) is None  # throttled
    clock.t += REPLAN_MIN_INTERVAL_S
    dragged = path.replan(planner)
    assert dragged is not None and dragged.plan is not None
    assert dragged.plan.samples.x_m[-1] == pytest.approx(2.0)
    assert path.snapshot().selected == 1

    clock.t += 0.01
    path.edit(lambda ed: ed.set(1, 1.0, 0.0, 0.0))
    assert path.replan(planner) is not None  # a plain edit is not throttled


def test_shared_path_reports_planner_errors() -> None:
    path = SharedPath(5.0, FakeClock())
    path.edit(lambda ed: ed.replace_all(PRESETS["3 m line"]))

    def failing(wps: object, mode: WaypointMode) -> Plan:
        raise InvalidParameter("waypoints", 2, "rejected for the test")

    result = path.replan(failing)
    assert result is not None and result.plan is None and result.error is not None
    assert "rejected for the test" in result.error
    assert path.plan_result() == result


def test_mode_change_replans_in_that_mode() -> None:
    path = SharedPath(5.0, FakeClock())
    path.edit(lambda ed: ed.replace_all(PRESETS["3×3 m L path"]))

    def planner(wps: object, mode: WaypointMode) -> Plan:
        return plan_path(tuple(wps), ATOM_GEN2, DIAMOND, 0.01, mode)  # type: ignore[arg-type]

    stop = path.replan(planner)
    path.set_mode(WaypointMode.BLEND)
    blend = path.replan(planner)
    assert stop is not None and stop.plan is not None and blend is not None and blend.plan is not None
    assert blend.plan.mode is WaypointMode.BLEND and path.snapshot().mode is WaypointMode.BLEND
    assert blend.plan.duration_s < stop.plan.duration_s  # blending overlaps the segments


def test_failed_edit_keeps_selection_and_path() -> None:
    path = SharedPath(5.0, FakeClock())
    path.edit(lambda ed: ed.replace_all(PRESETS["3 m line"]))
    path.select(1)
    with pytest.raises(EditRefused):
        path.edit(lambda ed: ed.add(50.0, 0.0))
    snap = path.snapshot()
    assert snap.selected == 1 and len(snap.waypoints) == 2


# ----- markdown
def _cells(md: str, row_prefix: str) -> list[list[str]]:
    lines = [line for line in md.splitlines() if line.startswith(row_prefix)]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines]


def test_segment_table_matches_the_plan_and_the_profile_cases() -> None:
    plan = _plan(PRESETS["3×3 m L path"])
    md = segment_table_md(plan)
    rows = [line for line in md.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert len(rows) == 2 * len(plan.segments)
    lin = ATOM_GEN2.linear
    # 3 m with the paper's limits: accelerating and braking take 1.14²/(2·0.65) + 1.14²/(2·0.95)
    # ≈ 1.69 m < 3 m, so the straight segments cruise (case I).
    assert lin.max_speed**2 / (2 * lin.accel) + lin.max_speed**2 / (2 * lin.decel) < 3.0
    ang = ATOM_GEN2.angular
    # 90° is shorter than the angular ramp to full speed alone: the turn is a triangle (case II).
    assert ang.max_speed**2 / (2 * ang.accel) > math.pi / 2
    cases = [r.split("|")[3].strip() for r in rows]
    assert cases == ["I", "–", "–", "II", "I", "–"]
    for seg, (lin_row, ang_row) in zip(plan.segments, zip(rows[::2], rows[1::2], strict=True), strict=True):
        lc = [c.strip() for c in lin_row.strip("|").split("|")]
        assert lc[0] == f"{seg.from_index}→{seg.to_index}"
        if seg.linear.case is ProfileCase.TRAPEZOID:
            assert float(lc[3]) == pytest.approx(seg.linear.t1_s, abs=0.005)
            assert float(lc[6]) == pytest.approx(seg.linear.peak, rel=1e-2)
        if seg.angular.case is ProfileCase.TRIANGLE:
            ac = [c.strip() for c in ang_row.strip("|").split("|")]
            assert float(ac[4]) == 0.0  # no cruise in a triangle
            assert float(ac[6]) == pytest.approx(math.degrees(seg.angular.peak), rel=1e-2)
    assert f"**Total time {plan.duration_s:.2f} s**" in md and "4 waypoints" in md


def _status(owner: str | None, **kw: object) -> ConsoleStatus:
    base: dict[str, object] = dict(
        link="connected", controller="ARMED", mode="idle", estopped=False, pose=Pose2D(1.0, 2.0, math.pi / 2),
        run=None, owner=owner, rtt_ms=3.25, crc_errors=2, frames_sent=10, frames_received=9, duty=(0.0,),
        last_run_id=None, message="",
    )
    base.update(kw)
    return ConsoleStatus(**base)  # type: ignore[arg-type]


def test_status_text_names_link_health_and_owner() -> None:
    me = status_md(_status("browser 1 (127.0.0.1)"), True)
    assert "RTT 3.2 ms" in me and "CRC errors 2" in me and "**you**" in me and "90.0°" in me
    other = status_md(_status("browser 2 (127.0.0.1)", estopped=True, controller="ESTOP"), False)
    assert "`browser 2 (127.0.0.1)` (read-only here)" in other and "E-STOPPED" in other
    assert "nobody" in status_md(_status(None, rtt_ms=None), False)
    # Since when, and who took control from this page.
    since = time.mktime((2026, 1, 2, 10, 31, 2, 0, 0, -1))
    held = status_md(_status("API client `curl`/8.5 (10.0.0.2)", owner_since_s=since), False)
    assert "`API client 'curl'/8.5 (10.0.0.2)` since 10:31:02 (read-only here)" in held
    taken = Takeover(ClientInfo("curl/8.5", ClientKind.API, "10.0.0.2"), since + 1)
    assert "**Control taken by `API client curl/8.5 (10.0.0.2)` at 10:31:03**" in status_md(
        _status("API client curl/8.5 (10.0.0.2)"), False, taken
    )
    assert "taken" not in status_md(_status("browser 1 (127.0.0.1)"), True, None)


def test_progress_text() -> None:
    value, text = progress_text(2.5, 10.0)
    assert value == 25.0 and "remaining 7.5 s" in text
    assert progress_text(12.0, 10.0)[0] == 100.0
    assert progress_text(1.0, 0.0)[0] == 100.0


def _run(run_id: int, **metrics: float) -> RunSummary:
    return RunSummary(run_id, "plan", "completed", 1.7e9, 1.7e9 + 11, "L", 3, 11.2, 10.7, metrics)


def test_metrics_are_shown_with_units_and_side_by_side() -> None:
    a = _run(4, final_position_error_m=0.0123, final_heading_error_deg=1.5, duration_s=11.2)
    md = metrics_md(a)
    assert "12.3 mm" in md and "1.5 °" in md and "+0.50 s" in md
    assert md.count("| duration |") == 1  # duration_s is not listed twice
    b = _run(5, final_position_error_m=0.02, rms_position_error_m=0.01)
    cmp = metrics_compare_md(a, b)
    rows = {r[0]: r[1:] for r in _cells(cmp, "| ")}
    assert rows["final position error"] == ["12.3 mm", "20.0 mm"]
    assert rows["rms position error"] == ["–", "10.0 mm"]
    assert metric_label("final_heading_error_deg") == ("final heading error", "°")
    summary = metrics_summary_md(b)
    assert "final error **20.0 mm**" in summary and "RMS 10.0 mm" in summary
    assert "11.20 s (plan 10.70 s, +0.50 s)" in summary and "**completed**" in summary


def test_runs_table_and_export_links() -> None:
    md = runs_table_md([_run(7, final_position_error_m=0.004)])
    (row,) = _cells(md, "| 7")
    assert row[1] == "plan" and row[3] == "L" and row[6] == "4 mm" and row[7] == "completed"
    links = export_links_md(7, {"csv": "http://h/a.csv", "mcap": "http://h/a.mcap"})
    assert "[CSV](http://h/a.csv)" in links and "[MCAP](http://h/a.mcap)" in links


def test_param_diff_lists_changed_fields_only() -> None:
    a = ParamSetInfo(1, "paper", ATOM_GEN2, "factory", None, 0.0, True)
    faster = MotionParams(DofLimits(1.5, ATOM_GEN2.linear.accel, 1.0), ATOM_GEN2.angular)
    b = ParamSetInfo(2, "fast", faster, "edit", 1, 0.0, False)
    diff = params_diff_md(a, b)
    rows = {r[0]: r[1:] for r in _cells(diff, "| linear") + _cells(diff, "| ang")}
    assert set(rows) == {"linear.max_speed_m_s", "linear.decel_m_s2"}
    assert rows["linear.max_speed_m_s"][2] == f"{(1.5 - 1.143) / 1.143 * 100:+.1f} %"
    assert "identical" in params_diff_md(a, a)


def test_params_from_inputs_converts_degrees_and_names_bad_fields() -> None:
    edge = {f"{s}.{k}": v for s, d in ATOM_GEN2.to_json().items() for k, v in d.items()}
    p = params_from_inputs(edge)
    assert p.angular.max_speed == pytest.approx(ATOM_GEN2.angular.max_speed)
    with pytest.raises(InvalidParameter, match=r"angular\.accel_deg_s2 = -1\.0: must be > 0"):
        params_from_inputs({**edge, "angular.accel_deg_s2": -1.0})


# ----- charts
def test_preview_data_is_strided_and_keeps_every_saturated_window() -> None:
    fast = MotionParams(DofLimits(4.0, 4.0, 4.0), DofLimits(6.0, 8.0, 8.0))
    plan = _plan(PRESETS["3×3 m L path"], fast)
    assert plan.samples.saturated.any() and not plan.samples.saturated.all()
    data = preview_data(plan, max_points=100)
    n = data.t.shape[0]
    assert n <= 102 and data.t[0] == 0.0 and data.t[-1] == plan.samples.t_s[-1]
    assert all(a.shape == (n,) for a in (data.vx_m_s, data.wz_deg_s, data.angle_deg, *data.duty))
    assert len(data.duty) == DIAMOND.motor_count and data.motor_names == tuple(b.name for b in DIAMOND.balls)
    marked = np.isfinite(data.saturated_duty)
    # A kept sample is marked exactly when its stride window holds a saturated sample.
    idx = np.searchsorted(plan.samples.t_s, data.t)
    bounds = np.append(idx, plan.sample_count)
    sat = plan.samples.saturated
    windows = [bool(sat[bounds[k] : max(bounds[k + 1], bounds[k] + 1)].any()) for k in range(n)]
    assert marked.tolist() == windows
    peak = np.abs(np.stack(data.duty, 1)[marked]).max(axis=1)
    assert np.allclose(np.abs(data.saturated_duty[marked]), peak)
    assert data.wz_deg_s.max() == pytest.approx(math.degrees(plan.samples.wz_rad_s.max()), rel=0.05)


def test_unsaturated_plan_marks_nothing() -> None:
    data = preview_data(_plan(PRESETS["3 m line"]))
    assert not np.isfinite(data.saturated_duty).any()


# ----- replay
def test_replay_interpolates_clamps_and_unwraps_heading() -> None:
    t = np.array([10.0, 11.0, 12.0])
    th = np.array([3.0, -3.0, -2.9])  # crosses ±π going counter-clockwise
    trace = RunTrace(1, t, np.array([0.0, 1.0, 2.0]), np.zeros(3), th, np.array([0.0, 1.1, np.nan]),
                     np.zeros(3), th)
    assert trace_duration_s(trace) == 2.0
    f = frame_at(trace, 0.5)
    assert f.planned.x_m == pytest.approx(0.5) and f.measured.x_m == pytest.approx(0.55)
    half_way = (3.0 + (2 * math.pi - 3.0)) / 2  # the short way round, not through 0
    assert f.planned.heading_rad == pytest.approx(half_way)
    assert frame_at(trace, 99.0).t_s == 2.0 and frame_at(trace, -1.0).planned.x_m == 0.0
    assert measured_xy(trace).shape == (2, 2)


# ----- teleop text
def test_teleop_source_carries_the_socket_url_and_the_script() -> None:
    url = 'ws://127.0.0.1:8000/api/jog?lease=ab"c'
    src = teleop_source(url, 0.4, enabled=False)
    first = src.splitlines()[0]
    cfg = json.loads(re.fullmatch(r"const __OMNIBALL_CFG = (.*);", first).group(1))  # type: ignore[union-attr]
    assert cfg == {"url": url, "scale": 0.4, "enabled": False}
    for key in ('i: ["vx", 1]', 'u: ["wz", 1]', "keyup", "visibilitychange", "getGamepads"):
        assert key in src


def test_pad_iframe_escapes_the_url() -> None:
    html = pad_iframe_html('http://h/pad?lease=a&token="x"')
    assert 'src="http://h/pad?lease=a&amp;token=&quot;x&quot;"' in html and "data-omniball-pad" in html


def test_lease_renewal_never_takes_control_back() -> None:
    from omniball.server.console.ownership import Ownership

    now = [0.0]
    events: list[tuple[str | None, str | None, str]] = []
    lease = Ownership(
        lambda a, b, why: events.append((a.name if a else None, b.name if b else None, why)),
        ttl_s=30.0,
        clock=lambda: now[0],
    )
    page_a = lease.open(ClientInfo("page-a", ClientKind.PAGE))
    page_b = lease.open(ClientInfo("page-b", ClientKind.PAGE))
    lease.take(page_a)
    now[0] = 20.0
    lease.renew(page_a)  # the page's periodic renewal keeps its lease alive past the TTL
    now[0] = 45.0
    assert lease.is_owner(page_a)
    owner = lease.owner()
    assert owner is not None and owner.client.name == "page-a"
    lease.take(page_b)  # a takeover lands between two renewals
    lease.renew(page_a)
    assert lease.is_owner(page_b) and not lease.is_owner(page_a)
    assert events == [(None, "page-a", "acquired"), ("page-a", "page-b", "takeover")]
