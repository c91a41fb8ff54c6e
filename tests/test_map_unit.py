"""The map's pure parts without a browser: path files (JSON the CLI reads, CSV), the undo/redo
stack and its lines, hit-target sizes, and the footprint sampling along a plan."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from omniball.drivers.json_file import InputFileError, load_json_file
from omniball.planner.arena import robot_radius_m
from omniball.planner.geometry import PRESETS as GEOMETRIES
from omniball.planner.params import ATOM_GEN2
from omniball.planner.path_file import (
    CSV_HEADER,
    PathFileError,
    parse_path_file,
    waypoints_to_csv,
    waypoints_to_json,
)
from omniball.planner.plan import WaypointMode, plan_path
from omniball.planner.waypoints import Waypoint, waypoints_from_json
from omniball.server.settings import SettingsError, load_settings
from omniball.web.editing import (
    HIT_TARGET_PX,
    PICK_RADIUS_M,
    PRESETS,
    CameraView,
    WaypointList,
    describe_move,
    nearest_on_screen,
)
from omniball.web.floor_plan import FloorPlanError, load_floor_plan, png_size
from omniball.web.footprint import MAX_FOOTPRINTS, footprint_poses, footprint_segments
from omniball.web.history import History

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("*.json"))
WAYPOINT_EXAMPLES = [p for p in EXAMPLES if "waypoints" in json.loads(p.read_text())]


# ----- path files
@pytest.mark.parametrize("example", WAYPOINT_EXAMPLES, ids=lambda p: p.name)
def test_the_page_reads_every_example_as_the_cli_does(example: Path) -> None:
    cli = waypoints_from_json(load_json_file(example, "waypoints"))
    assert parse_path_file(example.name, example.read_bytes()) == cli


@given(
    st.lists(
        st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-179.9, 180.0)), min_size=2, max_size=20
    )
)
def test_json_and_csv_export_read_back_to_the_same_path(rows: list[tuple[float, float, float]]) -> None:
    wps = tuple(Waypoint(x, y, math.radians(h)) for x, y, h in rows)
    for name, text in (("p.json", waypoints_to_json(wps)), ("p.csv", waypoints_to_csv(wps))):
        back = parse_path_file(name, text.encode())
        assert [(w.x_m, w.y_m) for w in back] == [(w.x_m, w.y_m) for w in wps]
        pairs = zip(back, wps, strict=True)
        assert all(math.isclose(a.heading_rad, b.heading_rad, abs_tol=1e-9) for a, b in pairs)
    # The JSON export is what ``omniball plan`` reads.
    assert waypoints_from_json(json.loads(waypoints_to_json(wps)))[0].x_m == wps[0].x_m
    assert waypoints_to_csv(wps).splitlines()[0] == ",".join(CSV_HEADER) == "x_m,y_m,heading_deg"


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("p.csv", "x_m,y_m,heading_deg\n0,0,0\n1,2,abc\n",
         "p.csv row 3 waypoints[1].heading_deg = 'abc': must be a number"),
        ("p.csv", "x_m,y_m,heading_deg\n0,0,0\n\n1,nan,0\n",
         "p.csv row 4 waypoints[1].y_m = nan: must be finite"),
        ("p.csv", "x_m,y_m\n0,0\n1,1\n", "p.csv row 1 (header) = 'x_m,y_m': must be x_m,y_m,heading_deg"),
        ("p.csv", "x_m,y_m,heading_deg\n0,0,0\n1,1\n", "p.csv row 3 = '1,1': must have 3 fields"),
        ("p.csv", "x_m,y_m,heading_deg\n0,0,0\n",
         "p.csv waypoints = 1: needs at least 2 rows after the header"),
        ("p.csv", "", "p.csv = '': is empty: the first row must be the header x_m,y_m,heading_deg"),
        ("p.csv", "x_m,y_m,heading_deg\n0,0,0\n2e4,0,0\n",
         "p.csv row 3 waypoints[1].x_m = 20000.0: must be within ±10000"),
        ("p.json", '{"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}, {"x_m": 1, "y_m": 0}]}',
         "p.json waypoints[1].heading_deg = None: is required"),
        ("p.json", '{"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": NaN}, {}]}',
         "p.json = '…': NaN is not allowed (numbers must be finite)"),
        ("p.json", '{"waypoints": [', "p.json = '…': invalid JSON at line 1 col 16: Expecting value"),
        ("p.json", '{"points": []}', "p.json waypoints = None: is required"),
        ("p.txt", "0,0,0", "file name = 'p.txt': must end in .json or .csv"),
    ],
)
def test_bad_files_are_refused_naming_row_and_field(name: str, text: str, message: str) -> None:
    with pytest.raises(PathFileError) as err:
        parse_path_file(name, text.encode())
    assert str(err.value) == message


def test_non_utf8_and_deep_json_are_refused_the_same_way_as_the_cli(tmp_path: Path) -> None:
    deep = b"[" * 100 + b"]" * 100
    cases = ((b"\xff\xfe", "not UTF-8 text (byte 0xff at offset 0)"), (deep, "nested deeper than 64 levels"))
    for data, rule in cases:
        f = tmp_path / "p.json"
        f.write_bytes(data)
        with pytest.raises(PathFileError, match=rf"^p\.json = '…': {re.escape(rule)}$"):
            parse_path_file("p.json", data)
        with pytest.raises(InputFileError, match=re.escape(rule)):
            load_json_file(f, "waypoints")


# ----- undo / redo
def test_history_undo_redo_and_a_new_edit_forks() -> None:
    h: History[int] = History(depth=3)
    assert h.undo(0) is None and h.redo(0) is None
    for state in range(5):
        h.record(state, f"edit {state}")  # the state before edit k is k
    assert h.undo_label == "edit 4"
    assert h.undo(5) == (4, "edit 4") and h.undo(4) == (3, "edit 3") and h.undo(3) == (2, "edit 2")
    assert h.undo(2) is None  # depth 3: older edits forgotten
    assert h.redo_label == "edit 2" and h.redo(2) == (3, "edit 2") and h.redo(3) == (4, "edit 3")
    h.record(4, "fork")
    assert not h.can_redo and h.undo_label == "fork"


def test_edit_list_redo_replays_every_undone_edit() -> None:
    ed = WaypointList(5.0)
    states = [ed.waypoints]
    for op in (lambda: ed.add(0, 0), lambda: ed.add(2, 0), lambda: ed.set(1, 2, 1, 90), lambda: ed.delete(0),
               lambda: ed.replace_all(PRESETS["3 m line"], "preset “3 m line”"), ed.clear):
        op()
        states.append(ed.waypoints)
    for expected in reversed(states[:-1]):
        assert ed.undo()
        assert ed.waypoints == expected
    for expected in states[1:]:
        assert ed.redo()
        assert ed.waypoints == expected
    assert ed.redo() is None


def test_each_edit_says_what_it_did() -> None:
    ed = WaypointList(5.0)
    ed.add(1.5, 1.0)
    assert ed.last_line == "added waypoint 0 at (1.50, 1.00) m"
    ed.add(2.0, 1.0)
    ed.set(1, 2.0, 1.0, 90.0)
    assert ed.last_line == "moved waypoint 1: heading 0.0° → 90.0°"
    ed.replace_all(PRESETS["3×3 m L path"], "preset “3×3 m L path”")
    assert ed.last_line == "replaced 2 waypoints with preset “3×3 m L path” (4 waypoints)"
    assert ed.undo() == "replaced 2 waypoints with preset “3×3 m L path” (4 waypoints)"
    assert ed.last_line == "undid: replaced 2 waypoints with preset “3×3 m L path” (4 waypoints)"
    assert len(ed) == 2 and ed.redo_label is not None and ed.redo()
    assert len(ed) == 4 and ed.last_line is not None and ed.last_line.startswith("redid: replaced 2")


def test_a_drag_is_one_step_named_by_what_it_changed() -> None:
    ed = WaypointList(5.0, (Waypoint(0, 0, 0), Waypoint(1.5, 1.0, math.radians(90.0))))
    ed.start_drag(1)
    for k in range(1, 6):  # the ring turned a little on each update
        ed.set(1, 1.5, 1.0, 90.0 - 0.66 * k, record=False)
    assert ed.end_drag(1) == "moved waypoint 1: heading 90.0° → 86.7°"
    assert ed.undo_label == "moved waypoint 1: heading 90.0° → 86.7°"
    ed.start_drag(0)
    assert ed.end_drag(0) is None  # a click on the gizmo that moved nothing records nothing
    assert ed.undo() and math.isclose(ed.waypoints[1].heading_rad, math.radians(90.0))
    assert not ed.can_undo


def test_describe_move_names_position_and_heading() -> None:
    a, b = Waypoint(1.5, 1.0, 0.0), Waypoint(2.1, 1.0, math.radians(-30.0))
    assert describe_move(3, a, b) == "moved waypoint 3: (1.50, 1.00) → (2.10, 1.00) m, heading 0.0° → -30.0°"
    assert describe_move(3, a, a) is None


# ----- hit targets
#: Looking straight down from 5 m (OpenCV axes: x right = world +x, y down = world -y).
DOWN = CameraView((0.0, 0.0, 5.0), (0.0, 1.0, 0.0, 0.0), math.radians(60.0), 800.0, 600.0)


def test_projection_of_a_known_camera() -> None:
    f = 300.0 / math.tan(math.radians(30.0))
    assert DOWN.project(0.0, 0.0) == pytest.approx((400.0, 300.0))
    assert DOWN.project(1.0, 0.0) == pytest.approx((400.0 + f / 5.0, 300.0))
    assert DOWN.project(0.0, 1.0) == pytest.approx((400.0, 300.0 - f / 5.0))  # +y is up the image
    assert DOWN.project(0.0, 0.0, 6.0) is None  # behind the camera


@given(st.floats(1.0, 200.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0))
def test_a_waypoint_is_picked_within_20_px_at_any_zoom(height_m: float, x: float, y: float) -> None:
    cam = CameraView((x, y - 0.5 * height_m, height_m), DOWN.wxyz, DOWN.fov_rad, 800.0, 600.0)
    wps = (Waypoint(x, y, 0.0),)
    c = cam.project(x, y)
    assert c is not None
    for dx, dy, hit in ((19.0, 0.0, True), (0.0, -19.0, True), (14.0, 14.0, True), (21.0, 0.0, False)):
        pos = ((c[0] + dx) / 800.0, (c[1] + dy) / 600.0)
        assert (nearest_on_screen(wps, cam, pos) == 0) is hit, (dx, dy)
    assert HIT_TARGET_PX <= 2 * 20.0  # the target is 40 px wide


def test_the_nearest_of_two_close_waypoints_is_picked() -> None:
    wps = (Waypoint(0.0, 0.0, 0.0), Waypoint(0.05, 0.0, 0.0))
    c = DOWN.project(0.04, 0.0)
    assert c is not None
    assert nearest_on_screen(wps, DOWN, (c[0] / 800.0, c[1] / 600.0)) == 1
    assert nearest_on_screen((), DOWN, (0.5, 0.5)) is None
    assert PICK_RADIUS_M > 0  # the ground fallback for a far camera


# ----- footprints
def test_footprints_every_half_second_and_at_each_waypoint() -> None:
    wps = PRESETS["3×3 m L path"]
    plan = plan_path(wps, ATOM_GEN2, GEOMETRIES["diamond-4"], 0.01, WaypointMode.STOP)
    s = plan.samples
    poses = footprint_poses(s.t_s, s.x_m, s.y_m, s.heading_rad, wps)
    n_time = math.floor(s.t_s[-1] / 0.5 + 1e-9) + 1
    n_time += 0 if math.isclose(s.t_s[-1] % 0.5, 0.0, abs_tol=1e-9) else 1  # the end
    assert poses.shape == (n_time + len(wps), 3)
    assert np.allclose(poses[-len(wps):], [[w.x_m, w.y_m, w.heading_rad] for w in wps])
    # Plan footprints sit on the plan: consecutive ones ≤ 0.5 s of motion apart.
    k = np.searchsorted(s.t_s, 0.5 * np.arange(n_time - 1) - 1e-9)
    assert np.allclose(poses[: n_time - 1, 0], s.x_m[k]) and np.allclose(poses[n_time - 1, :2], [3.0, 3.0])


def test_a_long_plan_is_capped_and_an_empty_one_draws_the_waypoints_only() -> None:
    t = np.arange(0.0, 1000.0, 0.01)
    z = np.zeros_like(t)
    assert footprint_poses(t, z, z, z, ()).shape[0] <= MAX_FOOTPRINTS
    only = footprint_poses(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), PRESETS["3 m line"])
    assert only.shape == (2, 3)


def test_footprint_outline_is_the_true_size_with_a_heading_tick() -> None:
    geometry = GEOMETRIES["diamond-4"]
    r = robot_radius_m(geometry)
    segs = footprint_segments(np.array([[1.0, 2.0, math.pi / 2]]), r, sides=16)
    assert segs.shape == (17, 2, 3)
    rim = segs[:16].reshape(-1, 3)
    assert np.allclose(np.hypot(rim[:, 0] - 1.0, rim[:, 1] - 2.0), r)
    assert np.allclose(segs[16, :, :2], [[1.0, 2.0], [1.0, 2.0 + r]])  # the tick points along +y
    assert footprint_segments(np.zeros((0, 3)), r).shape == (0, 2, 3)



# ----- floor plan
def _png(path: Path, w: int = 40, h: int = 20) -> Path:
    import imageio.v3 as iio

    iio.imwrite(path, np.zeros((h, w, 3), np.uint8))
    return path


def test_floor_plan_is_read_sized_and_placed(tmp_path: Path) -> None:
    plan = load_floor_plan(str(_png(tmp_path / "f.png")), 0.05, -1.0, 2.0)
    assert (plan.width_px, plan.height_px) == (40, 20) and png_size(plan.png) == (40, 20)
    assert plan.size_m == pytest.approx((2.0, 1.0)) and plan.centre_m == pytest.approx((0.0, 2.5))
    assert plan.pixels().shape == (20, 40, 3)


@pytest.mark.parametrize(
    ("name", "args", "message"),
    [
        ("missing.png", (0.01, 0.0, 0.0), "floor_plan = '{p}': file not found"),
        ("text.png", (0.01, 0.0, 0.0),
         "floor_plan = '{p}': not a PNG file (no PNG signature and IHDR header)"),
        ("f.png", (0.0, 0.0, 0.0), "floor_plan_m_per_px = 0.0: must be > 0 and <= 10 (m per pixel)"),
        ("f.png", (math.nan, 0.0, 0.0), "floor_plan_m_per_px = nan: must be > 0 and <= 10 (m per pixel)"),
        ("f.png", (0.01, math.inf, 0.0), "floor_plan_origin_x_m = inf: must be finite and within ±10000 m"),
        ("f.png", (0.01, 0.0, -2e4), "floor_plan_origin_y_m = -20000.0: must be finite and within ±10000 m"),
        ("f.png", (10.0, 9990.0, 0.0),
         "floor_plan_m_per_px = 10.0: the image reaches 10390 m from the origin (at most 10000)"),
    ],
)
def test_bad_floor_plans_are_refused_naming_the_setting(
    tmp_path: Path, name: str, args: tuple[float, float, float], message: str
) -> None:
    _png(tmp_path / "f.png")
    (tmp_path / "text.png").write_text("not an image")
    p = str(tmp_path / name)
    with pytest.raises(FloorPlanError) as err:
        load_floor_plan(p, *args)
    assert str(err.value) == message.format(p=p)


def test_settings_check_the_floor_plan_where_they_enter(tmp_path: Path) -> None:
    png = str(_png(tmp_path / "f.png"))
    env = {"OMNIBALL_FLOOR_PLAN": png, "OMNIBALL_FLOOR_PLAN_M_PER_PX": "0.05"}
    plan = load_settings({}, env=env).floor_plan_image()
    assert plan is not None and plan.size_m == pytest.approx((2.0, 1.0))
    assert load_settings({}, env={}).floor_plan_image() is None
    with pytest.raises(SettingsError, match=r"^floor_plan_m_per_px = -1\.0: must be > 0"):
        load_settings({}, env={**env, "OMNIBALL_FLOOR_PLAN_M_PER_PX": "-1"})
    with pytest.raises(SettingsError, match=r"^floor_plan = '.*nope\.png': file not found$"):
        load_settings({}, env={"OMNIBALL_FLOOR_PLAN": str(tmp_path / "nope.png")})
