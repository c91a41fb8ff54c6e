"""The map never lies, and path files: the real ``omniball serve --robot sim`` in a real headless
Chromium. One server and one browser for the module; the tests run in file order and build on
each other (click mode → footprints and labels → hit targets → drag, preset, undo/redo with
handles checked against the table → path files → follow robot). Screenshots go to
``test-artifacts/map-*.png``.
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from omniball.planner.waypoints import waypoints_from_json

from tests.serverproc import ServerProc, start_server
from tests.test_browser import (
    CHROMIUM,
    FIVE_FRAMES_JS,
    PROJECT_JS,
    Browser,
    _node,
    _shot,
    _status,
    _tab,
    _wait,
)

pytestmark = pytest.mark.browser

playwright_sync = pytest.importorskip("playwright.sync_api")

ROOT = Path(__file__).resolve().parent.parent
#: Waits are bounds, not speed checks: on a loaded 2-core box a page update has taken 20 s.
WAIT_S = 30.0

#: Every drawn mesh of a node, projected: [min x, max x, min y, max y] in page px.
SCREEN_BOX_JS = """(name) => {
  const m = window.__viserMutable, root = m.nodeRefFromName[name], cam = m.camera;
  if (!root) return null;
  cam.updateMatrixWorld(true); root.updateMatrixWorld(true);
  const mul = (e, v) => [0, 1, 2, 3].map(
    r => e[r] * v[0] + e[4 + r] * v[1] + e[8 + r] * v[2] + e[12 + r] * v[3]);
  const rect = m.canvas.getBoundingClientRect();
  const xs = [], ys = [];
  root.traverse(o => {
    if (!o.isMesh || !o.visible || !o.geometry?.attributes?.position) return;
    const p = o.geometry.attributes.position;
    for (let i = 0; i < p.count; i += 1) {
      let v = mul(o.matrixWorld.elements, [p.getX(i), p.getY(i), p.getZ(i), 1]);
      v = mul(cam.projectionMatrix.elements, mul(cam.matrixWorldInverse.elements, v));
      xs.push(rect.left + (v[0] / v[3] + 1) / 2 * rect.width);
      ys.push(rect.top + (1 - v[1] / v[3]) / 2 * rect.height);
    }
  });
  return xs.length ? [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)] : null;
}"""

#: The handle poses the browser draws: (x m, y m, heading deg) of /wp/0, /wp/1, ...
HANDLES_JS = """() => {
  const d = window.__viserMutable.nodePoseData, s = window.__viserSceneTree.getState(), out = [];
  for (let i = 0; s["/wp/" + i]; i += 1) {
    const p = d["/wp/" + i]?.position ?? [0, 0, 0], q = d["/wp/" + i]?.wxyz ?? [1, 0, 0, 0];
    const yaw = Math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] * q[2] + q[3] * q[3]));
    out.push([p[0], p[1], yaw * 180 / Math.PI]);
  }
  return out;
}"""


#: The floor plan the module's server draws: 8 × 6 m at 2 cm/px, lower-left corner at (-4, -3) m.
PLAN_PX = (400, 300)
PLAN_M_PER_PX = 0.02
PLAN_ORIGIN_M = (-4.0, -3.0)


def floor_plan_png(path: Path) -> Path:
    """A test floor plan: grey walls around the edge, a red block in the image's top-left."""
    import imageio.v3 as iio
    import numpy as np

    w, h = PLAN_PX
    img = np.full((h, w, 3), 250, np.uint8)
    img[:8], img[-8:], img[:, :8], img[:, -8:] = 90, 90, 90, 90
    img[150:158, 100:300] = 90  # an inner wall along y = 0 from x = -2 to 2 m
    img[10:60, 10:60] = (220, 30, 30)  # top-left: world x ≈ -3.5, y ≈ +2.3
    iio.imwrite(path, img)
    return path


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (run .ci/ensure-chromium)")
    tmp = tmp_path_factory.mktemp("map")
    plan = {
        "OMNIBALL_FLOOR_PLAN": str(floor_plan_png(tmp / "floor.png")),
        "OMNIBALL_FLOOR_PLAN_M_PER_PX": str(PLAN_M_PER_PX),
        "OMNIBALL_FLOOR_PLAN_ORIGIN_X_M": str(PLAN_ORIGIN_M[0]),
        "OMNIBALL_FLOOR_PLAN_ORIGIN_Y_M": str(PLAN_ORIGIN_M[1]),
    }
    saved = {k: os.environ.get(k) for k in plan}
    os.environ.update(plan)  # start_server passes the environment on to ``serve``
    try:
        srv = start_server(tmp, "--robot", "sim", db=tmp / "t.db", viser=True, timeout_s=90.0)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def pw() -> Iterator[Any]:
    with playwright_sync.sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def console(server: ServerProc, pw: Any) -> Iterator[Any]:
    """The page (1280×800), holding control, on the Path tab."""
    b = Browser(pw)
    page = b.open_console(server, timeout_ms=180_000)
    page.get_by_role("button", name="Take control").click()
    page.get_by_role("button", name="Release control").wait_for()
    _tab(page, "Path")
    yield page
    b.close()


def _px(page: Any, *pts: tuple[float, float]) -> list[tuple[float, float]]:
    return [(float(u), float(v)) for u, v in page.evaluate(PROJECT_JS, [list(p) for p in pts])]


def _handles(page: Any) -> list[tuple[float, float, float]]:
    return [(float(x), float(y), float(h)) for x, y, h in page.evaluate(HANDLES_JS)]


def _table(page: Any) -> list[tuple[float, float, float]]:
    """The Path tab's waypoint table: (x m, y m, heading °) per row."""
    table = page.locator("table").filter(has_text="heading °").first
    rows = []
    for row in table.locator("tr").all():
        cells = [c.strip(" *") for c in row.locator("td").all_inner_texts()]
        if len(cells) == 4:
            rows.append((float(cells[1]), float(cells[2]), float(cells[3])))
    return rows


def _handles_match_table(page: Any) -> bool:
    hs, rows = _handles(page), _table(page)
    return len(hs) == len(rows) and all(
        math.dist(h[:2], r[:2]) < 0.01 and abs((h[2] - r[2] + 180.0) % 360.0 - 180.0) < 0.2
        for h, r in zip(hs, rows, strict=True)
    )


def _wait_match(page: Any, what: str, n: int | None = None) -> None:
    def ok() -> bool:
        return _handles_match_table(page) and (n is None or len(_table(page)) == n)

    try:
        _wait(ok, WAIT_S, what)
    except AssertionError:
        raise AssertionError(f"{what}: handles {_handles(page)} vs table {_table(page)}") from None


def _is_red(page: Any, at: tuple[float, float]) -> bool:
    """Whether the rendered view is red around the page pixel ``at`` (median of 7×7 px)."""
    import imageio.v3 as iio
    import numpy as np

    img = np.asarray(iio.imread(page.screenshot(), extension=".png"))
    u, v = round(at[0]), round(at[1])
    r, g, b = (float(np.median(img[v - 3 : v + 4, u - 3 : u + 4, k])) for k in range(3))
    return r > 150.0 and g < 120.0 and b < 120.0


def _add_nodes(page: Any) -> int:
    return len(_handles(page))


def test_a_focus_click_selects_only_shift_or_add_mode_adds(console: Any) -> None:
    page = console
    page.get_by_text("Click mode: select.").wait_for()
    a, b, c = _px(page, (1.0, 1.0), (0.0, 0.0), (1.5, 0.0))
    page.mouse.click(*a)  # a click to give the view the keys
    page.keyboard.down("Shift")
    page.mouse.click(*b)
    page.keyboard.up("Shift")
    page.wait_for_function("(n) => !!window.__viserSceneTree.getState()[n]", arg="/wp/0")
    # Clicks are handled in order: had the plain click added one, it would be waypoint 0.
    rows = _wait(lambda: _table(page), WAIT_S, "the table to show the waypoint")
    time.sleep(1.0)
    rows = _table(page)
    assert len(rows) == 1 and math.dist(rows[0][:2], (0.0, 0.0)) < 0.05, f"a plain click added one: {rows}"
    page.get_by_label("Add waypoints by clicking").check()
    page.get_by_text("Click mode: add.").wait_for()
    # (2.5, 1.5) m: clear of waypoint 1's gizmo, which is 110 px on screen and takes clicks.
    for i, p in enumerate((c, _px(page, (2.5, 1.5))[0]), start=1):
        page.mouse.click(*p)
        try:
            has = "(n) => !!window.__viserSceneTree.getState()[n]"
            page.wait_for_function(has, arg=f"/wp/{i}", timeout=60_000)
        except Exception:
            _shot(page, "map-1-failed")
            raise
    page.get_by_text(re.compile(r"^Last edit: added waypoint 2 at \(2\.\d\d, 1\.\d\d\) m$")).wait_for()
    _wait_match(page, "three clicked waypoints", 3)
    _shot(page, "map-1-click-modes")


def test_footprints_axis_labels_and_arena_are_drawn(console: Any) -> None:
    page = console
    _wait(lambda: _node(page, "/path/footprints"), WAIT_S, "the footprints")
    visible = page.evaluate("() => window.__viserMutable.nodeRefFromName['/path/footprints']?.visible")
    assert visible is True
    half = 10  # the default arena (±10 m): labels every metre on both axes, both signs
    for k in (1, half, -1, -half):
        assert _node(page, f"/ground/tick_x{k}") and _node(page, f"/ground/tick_y{k}"), k
    assert not _node(page, f"/ground/tick_x{half + 1}")
    assert _node(page, "/arena") and _node(page, "/arena/label")
    # The floor plan lies under the grid, centred where its origin and scale put it.
    plan = page.evaluate("() => window.__viserMutable.nodePoseData['/floor_plan']?.position ?? null")
    w, h = PLAN_PX[0] * PLAN_M_PER_PX, PLAN_PX[1] * PLAN_M_PER_PX
    centre = (PLAN_ORIGIN_M[0] + w / 2, PLAN_ORIGIN_M[1] + h / 2)
    assert plan is not None and math.dist(plan[:2], centre) < 1e-6, plan
    assert -0.01 < plan[2] < 0.0
    # Image up is +y, image right +x: the red block of the image's top-left is at (-3.5, 2.35).
    red, other = _px(page, (-3.5, 2.35), (3.5, 2.35))
    assert _is_red(page, red) and not _is_red(page, other), (red, other)
    _shot(page, "map-2-footprints-labels-floor-plan")


def test_hit_targets_are_40_px_at_any_zoom(console: Any) -> None:
    page = console
    sizes = []
    for dolly in (0.0, -4.0, 6.0):  # default, farther, nearer
        page.evaluate("(d) => window.__viserMutable.cameraControl.dolly(d, false)", dolly)
        page.evaluate(FIVE_FRAMES_JS)
        box = page.evaluate(SCREEN_BOX_JS, "/wp/1")
        assert box is not None
        sizes.append((box[1] - box[0], box[3] - box[2]))
        # A click 18 px below where waypoint 1 is drawn (clear of its gizmo, which points up)
        # selects it, in add mode too (the old 0.15 m radius is less than that here).
        (u, v), = _px(page, (1.5, 0.0))
        n = _add_nodes(page)
        page.mouse.click(u, v + 18.0)
        sel = page.get_by_label("Selected", exact=True)
        _wait(lambda: sel.input_value() == "1", WAIT_S, f"select at dolly {dolly}")  # noqa: B023
        time.sleep(0.5)
        assert _add_nodes(page) == n, f"the click beside waypoint 1 added a waypoint (dolly {dolly})"
        _pick_other(page)
    page.evaluate("() => window.__viserMutable.cameraControl.dolly(-2, false)")  # back to 0
    page.evaluate(FIVE_FRAMES_JS)
    # The gizmo keeps its size on screen (old: world-sized, it shrank with distance).
    widths = [min(w, h) for w, h in sizes]
    assert min(widths) >= 40.0, sizes
    assert max(s[0] for s in sizes) / min(s[0] for s in sizes) < 1.25, sizes
    _shot(page, "map-3-hit-targets")


def _pick_other(page: Any) -> None:
    sel = page.get_by_label("Selected", exact=True)
    sel.click()
    page.get_by_role("option", name="0", exact=True).click()
    _wait(lambda: sel.input_value() == "0", WAIT_S, "select waypoint 0")


def _drag_px(page: Any, a: tuple[float, float], b: tuple[float, float]) -> None:
    page.mouse.move(*a)
    page.mouse.down()
    for k in range(1, 9):
        page.mouse.move(a[0] + (b[0] - a[0]) * k / 8, a[1] + (b[1] - a[1]) * k / 8)
        time.sleep(0.05)
    page.mouse.up()


def _drag_x_arrow(page: Any, index: int, x: float, y: float, by_m: float) -> tuple[float, float]:
    """Drag waypoint ``index``'s x arrow by about ``by_m``; its new (x, y) from the browser."""
    for grab_px in (40.0, 55.0, 70.0, 30.0):
        (u0, v0), (u1, v1) = _px(page, (x, y), (x + 1.0, y))
        n = math.hypot(u1 - u0, v1 - v0)
        du, dv = (u1 - u0) / n, (v1 - v0) / n
        start = (u0 + du * grab_px, v0 + dv * grab_px)
        _drag_px(page, start, (start[0] + du * n * by_m, start[1] + dv * n * by_m))
        time.sleep(1.0)
        hs = _handles(page)
        if len(hs) > index and abs(hs[index][0] - x) > 0.2:
            return hs[index][0], hs[index][1]
    raise AssertionError(f"dragging the x arrow of waypoint {index} did not move it")


def test_drag_is_undoable_and_a_preset_replaces_and_moves_every_handle(console: Any) -> None:
    page = console
    page.get_by_label("Add waypoints by clicking").uncheck()
    page.get_by_text("Click mode: select.").wait_for()
    # Waypoint 0 is at the origin, where "3 m line" puts its first waypoint again: the old
    # page left its handle where it had been dragged (the view and the plan disagreed).
    x0, _ = _drag_x_arrow(page, 0, 0.0, 0.0, 0.6)
    moved = r"^Last edit: moved waypoint 0: \(-?0\.0\d, -?0\.0\d\) → \(\d\.\d\d, -?0\.0\d\) m$"
    page.get_by_text(re.compile(moved)).wait_for()
    _wait_match(page, "the dragged handle and its row")
    dragged = _table(page)
    assert abs(dragged[0][0] - x0) < 0.01
    folder = page.get_by_text("Presets (paper experiments)")
    preset = page.get_by_label("Preset", exact=True)
    if not preset.is_visible():
        folder.click()
    preset.click()
    page.get_by_role("option", name="3 m line", exact=True).click()
    page.get_by_role("button", name="Load preset").click()
    replaced = "replaced 3 waypoints with preset “3 m line” (2 waypoints)"
    page.get_by_text(f"Last edit: {replaced}").wait_for()
    _wait_match(page, "handles after Load preset", 2)
    assert _table(page) == [(0.0, 0.0, 0.0), (3.0, 0.0, 0.0)]
    assert not _node(page, "/wp/2")
    _shot(page, "map-4-preset-replaced")
    page.get_by_role("button", name="Undo last edit").click()
    page.get_by_text(f"Last edit: undid: {replaced}").wait_for()
    _wait_match(page, "handles after undo", 3)
    assert _table(page) == dragged
    page.get_by_role("button", name="Redo").click()
    page.get_by_text(f"Last edit: redid: {replaced}").wait_for()
    _wait_match(page, "handles after redo", 2)
    page.get_by_role("button", name="Undo last edit").click()
    _wait_match(page, "handles after the second undo", 3)
    page.get_by_role("button", name="Undo last edit").click()  # the drag itself
    page.get_by_text(re.compile(r"^Last edit: undid: moved waypoint 0: ")).wait_for()
    _wait_match(page, "handles after undoing the drag", 3)
    assert math.dist(_table(page)[0][:2], (0.0, 0.0)) < 0.02
    _shot(page, "map-5-undo-redo")


def _upload(page: Any, name: str, content: bytes) -> None:
    with page.expect_file_chooser() as fc:
        page.get_by_role("button", name="Import path file").click()
    fc.value.set_files(files=[{"name": name, "mimeType": "text/plain", "buffer": content}])


def _download(page: Any, button: str, tmp: Path) -> Path:
    with page.expect_download(timeout=30_000) as info:
        page.get_by_role("button", name=button, exact=True).click()
    path = tmp / info.value.suggested_filename
    info.value.save_as(str(path))
    return path


def test_path_files_export_import_and_bad_rows_refused(console: Any, tmp_path: Path) -> None:
    page = console
    if not page.get_by_role("button", name="Export CSV").is_visible():
        page.get_by_text("Path files (JSON, CSV)").click()
    csv_file = _download(page, "Export CSV", tmp_path)
    lines = csv_file.read_text().splitlines()
    assert lines[0] == "x_m,y_m,heading_deg" and len(lines) == 1 + len(_table(page))
    json_file = _download(page, "Export JSON", tmp_path)
    exported = waypoints_from_json(json.loads(json_file.read_text()))  # what `omniball plan` reads
    rows = _table(page)
    assert len(exported) == len(rows)
    assert all(math.dist((w.x_m, w.y_m), r[:2]) < 0.001 for w, r in zip(exported, rows, strict=True))
    # A bad row is refused, naming the file, the row and the field; the path is unchanged.
    before = _table(page)
    _upload(page, "bad.csv", b"x_m,y_m,heading_deg\n0,0,0\n1.0,0.5,north\n")
    page.get_by_text("bad.csv row 3 waypoints[1].heading_deg = 'north': must be a number").wait_for()
    _upload(page, "far.json", b'{"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0},'
            b' {"x_m": 12.5, "y_m": 0, "heading_deg": 0}]}')
    page.get_by_text("far.json waypoints[1].x_m = 12.500: must be within ±10 m (arena)").wait_for()
    _shot(page, "map-6-import-refused")
    assert _table(page) == before
    # The CLI's example file imports as the CLI reads it, as one undoable replace.
    example = ROOT / "examples" / "l_path_3x3.json"
    _upload(page, example.name, example.read_bytes())
    page.get_by_text(f"Last edit: replaced 3 waypoints with file “{example.name}” (4 waypoints)").wait_for()
    _wait_match(page, "handles after the import", 4)
    assert _table(page) == [(0.0, 0.0, 0.0), (3.0, 0.0, 0.0), (3.0, 0.0, 90.0), (3.0, 3.0, 90.0)]
    # And a CSV round trip: what was exported comes back.
    _upload(page, csv_file.name, csv_file.read_bytes())
    _wait_match(page, "handles after the CSV import", 3)
    assert _table(page) == before
    _shot(page, "map-7-imported")


def test_follow_robot_keeps_the_robot_in_the_middle(server: ServerProc, console: Any) -> None:
    page = console
    pose = _status(server)["pose"]
    x, y = float(pose["x_m"]), float(pose["y_m"])
    rect = page.evaluate("() => { const r = window.__viserMutable.canvas.getBoundingClientRect();"
                         " return [r.left + r.width / 2, r.top + r.height / 2]; }")

    def off_centre() -> float:
        (u, v), = _px(page, (x, y))
        return math.hypot(u - rect[0], v - rect[1])

    assert off_centre() > 60.0  # the default view looks past the robot
    follow = page.get_by_label("Follow robot")
    if not follow.is_visible():
        page.get_by_text("View", exact=True).click()
    follow.check()
    _wait(lambda: off_centre() < 8.0, WAIT_S, "the camera to look at the robot")
    _shot(page, "map-8-follow-robot")
    page.get_by_label("Follow robot").uncheck()
