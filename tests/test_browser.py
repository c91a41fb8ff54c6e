"""The operator page in a real headless Chromium against the real ``omniball serve --robot sim``.

One server and one browser for the module; the tests run in file order and build on each
other (waypoints → run → jog → e-stop → second read-only client → closed-loop run →
calibration). Screenshots of every step go to ``test-artifacts/``.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.serverproc import ServerProc, start_server, tls

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
#: The three waypoints clicked in (m, world frame); the first is where the robot starts. The
#: third is clear of the second's gizmo (110 px on screen at any zoom, and it takes clicks).
CLICKS_M = ((0.0, 0.0), (1.5, 0.0), (2.5, 1.5))

FIVE_FRAMES_JS = """() => new Promise(resolve => {
  let n = 0;
  const step = () => (++n >= 5 ? resolve(true) : requestAnimationFrame(step));
  requestAnimationFrame(step);
})"""

# Ground point (viser world, z = 0) → page pixel, through the grid node's world matrix (which
# carries viser's z-up root rotation) and the three.js camera. Matrices are column-major.
PROJECT_JS = """(pts) => {
  const m = window.__viserMutable;
  const g = m.nodeRefFromName["/ground"], cam = m.camera;
  g.updateMatrixWorld(true); cam.updateMatrixWorld(true);
  const mul = (e, v) => [0, 1, 2, 3].map(
    r => e[r] * v[0] + e[4 + r] * v[1] + e[8 + r] * v[2] + e[12 + r] * v[3]);
  const rect = m.canvas.getBoundingClientRect();
  return pts.map(([x, y]) => {
    let v = mul(g.matrixWorld.elements, [x, y, 0, 1]);
    v = mul(cam.matrixWorldInverse.elements, v);
    v = mul(cam.projectionMatrix.elements, v);
    return [rect.left + (v[0] / v[3] + 1) / 2 * rect.width, rect.top + (1 - v[1] / v[3]) / 2 * rect.height];
  });
}"""

playwright_sync = pytest.importorskip("playwright.sync_api")


def _wait(pred: Callable[[], Any], timeout_s: float, what: str, interval_s: float = 0.1) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _status(srv: ServerProc) -> dict[str, Any]:
    data: dict[str, Any] = httpx.get(srv.base + "/api/status", timeout=5.0, verify=tls()).json()
    return data


def _runs(srv: ServerProc) -> list[dict[str, Any]]:
    data: list[dict[str, Any]] = httpx.get(srv.base + "/api/runs", timeout=5.0, verify=tls()).json()
    return data


def _run_events(srv: ServerProc, run_id: int) -> list[dict[str, Any]]:
    url = srv.base + "/api/events?limit=500"
    events: list[dict[str, Any]] = httpx.get(url, timeout=5.0, verify=tls()).json()
    return [e for e in events if e.get("run_id") == run_id]


def _pose(srv: ServerProc) -> tuple[float, float, float]:
    p = _status(srv)["pose"] or {"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}
    return float(p["x_m"]), float(p["y_m"]), float(p["heading_deg"])


def _shot(page: Any, name: str) -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path))
    return path


def _descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def deprioritise_browsers(nice: int = 10) -> None:
    """Lower the CPU priority of every thread of our Chromium (and its Playwright driver).

    On a 2-CPU box software WebGL takes a whole core while the robot moves, and the simulated
    controller behind the server then misses its 200 ms watchdog (measured: 2 of 3 runs
    faulted at equal priority, 0 of 8 with the browser at nice 10). In use the browser runs on
    the operator's machine, so the test gives the server the CPU first. Best effort: Linux only.
    """
    if not Path("/proc").is_dir():
        return
    for pid in _descendants(os.getpid()):
        try:
            comm = Path(f"/proc/{pid}/comm").read_text().strip()
            if "chrom" not in comm and "node" not in comm:
                continue
            for tid in os.listdir(f"/proc/{pid}/task"):
                os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        except (OSError, ValueError):
            continue


class Browser:
    """A persistent Chromium context with a fresh profile (closed and deleted at the end)."""

    def __init__(self, pw: Any) -> None:
        self.profile = Path(tempfile.mkdtemp(prefix="omniball-chromium-"))
        self.context = pw.chromium.launch_persistent_context(
            str(self.profile),
            executable_path=str(CHROMIUM),
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 800},
        )
        deprioritise_browsers()

    def open_console(self, srv: ServerProc, timeout_ms: float = 60_000) -> Any:
        page = self.context.new_page()
        page.set_default_timeout(timeout_ms)
        page.goto(f"http://127.0.0.1:{srv.viser_port}/")
        deprioritise_browsers()  # renderer processes started for this page
        page.wait_for_function("() => window.__viserPointer?.hasSceneClickFilter()")
        page.get_by_role("button", name="E-STOP", exact=True).wait_for()
        page.get_by_role("tab", name="Run", exact=True).wait_for()
        page.evaluate(FIVE_FRAMES_JS)
        # viser's "Software WebGL rendering detected" toast would cover every screenshot.
        toast = page.locator(".mantine-Notification-root").filter(has_text="Software WebGL")
        if toast.count():
            toast.first.locator("button").first.click()
        return page

    def close(self) -> None:
        self.context.close()
        shutil.rmtree(self.profile, ignore_errors=True)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (run .ci/ensure-chromium)")
    tmp = tmp_path_factory.mktemp("browser")
    srv = start_server(tmp, "--robot", "sim", db=tmp / "t.db", viser=True, timeout_s=60.0)
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def pw() -> Iterator[Any]:
    with playwright_sync.sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def browser(pw: Any) -> Iterator[Browser]:
    b = Browser(pw)
    yield b
    b.close()


@pytest.fixture(scope="module")
def console(server: ServerProc, browser: Browser) -> Any:
    """The first page, holding control."""
    page = browser.open_console(server)
    page.get_by_role("button", name="Take control").click()
    page.get_by_role("button", name="Release control").wait_for()
    owner = _wait(lambda: _status(server)["owner"], 10.0, "an owner")
    assert re.fullmatch(r"browser \d+ \(127\.0\.0\.1\)", owner), owner  # a readable name
    return page


def _tab(page: Any, name: str) -> None:
    page.get_by_role("tab", name=name, exact=True).click()
    page.evaluate(FIVE_FRAMES_JS)


def _node(page: Any, name: str) -> bool:
    return bool(page.evaluate("(n) => !!window.__viserSceneTree.getState()[n]", name))


def _node_xy(page: Any, name: str) -> tuple[float, float] | None:
    pos = page.evaluate("(n) => window.__viserMutable.nodePoseData[n]?.position ?? null", name)
    return None if pos is None else (float(pos[0]), float(pos[1]))


def test_click_adds_waypoints_path_and_preview(console: Any) -> None:
    page = console
    _tab(page, "Path")
    page.get_by_label("Add waypoints by clicking").check()  # a plain click only selects
    pixels = page.evaluate(PROJECT_JS, [list(p) for p in CLICKS_M])
    for i, (px, py) in enumerate(pixels):
        page.mouse.click(px, py)
        page.wait_for_function("(n) => !!window.__viserSceneTree.getState()[n]", arg=f"/wp/{i}")
    for i, (x, y) in enumerate(CLICKS_M):
        xy = _node_xy(page, f"/wp/{i}")
        assert xy is not None and math.dist(xy, (x, y)) < 0.08, (i, xy)
    assert _node(page, "/wp/2/label") and _node(page, "/path/planned")
    _tab(page, "Run")
    total = page.locator("p:visible", has_text="Total time")
    total.wait_for()
    table = total.inner_text()
    assert "3 waypoints" in table and "stop mode" in table
    assert page.get_by_text("lin m").filter(visible=True).count() == 2  # one row per segment and DOF
    _shot(page, "1-waypoints")


def _drag(page: Any, start_m: tuple[float, float], end_m: tuple[float, float]) -> None:
    a, b = page.evaluate(PROJECT_JS, [list(start_m), list(end_m)])
    page.mouse.move(*a)
    page.mouse.down()
    for k in range(1, 9):
        page.mouse.move(a[0] + (b[0] - a[0]) * k / 8, a[1] + (b[1] - a[1]) * k / 8)
        time.sleep(0.05)
    page.mouse.up()


def test_drag_moves_waypoint_updates_preview_and_undo_restores(console: Any) -> None:
    page = console
    total = page.locator("p:visible", has_text="Total time")
    before = total.inner_text()
    x, y = CLICKS_M[2]
    moved: tuple[float, float] | None = None
    # Grab the gizmo's x arrow (it starts a little off the handle's centre); a miss orbits the
    # camera instead, which is harmless because positions are re-projected every time.
    for grab in (0.3, 0.22, 0.36):
        _drag(page, (x + grab, y), (x + grab + 0.6, y))
        time.sleep(1.0)
        xy = _node_xy(page, "/wp/2")
        if xy is not None and xy[0] > x + 0.2:
            moved = xy
            break
    assert moved is not None, "dragging the x arrow of waypoint 2 did not move it"
    assert abs(moved[1] - y) < 0.02  # the x arrow moves along x only
    _wait(lambda: total.inner_text() != before, 10.0, "the preview to follow the drag")
    _shot(page, "1b-dragged")
    _tab(page, "Path")
    row = page.locator("tr").filter(has=page.locator("td", has_text=re.compile(r"^2$")))
    _wait(lambda: abs(float(row.first.locator("td").nth(1).inner_text()) - moved[0]) < 0.01, 10.0, "table")
    page.get_by_role("button", name="Undo last edit").click()
    _wait(lambda: (p := _node_xy(page, "/wp/2")) is not None and math.dist(p, (x, y)) < 0.08, 10.0, "undo")
    _tab(page, "Run")
    _wait(lambda: total.inner_text() == before, 10.0, "the preview to return after undo")


def test_run_moves_robot_and_lists_run(server: ServerProc, console: Any) -> None:
    page = console
    start = _pose(server)
    page.get_by_role("button", name="Run", exact=True).click()
    st = _wait(lambda: (s := _status(server))["active_run"] and s, 15.0, "the run to start")
    run_id = st["active_run"]["id"]
    assert st["active_run"]["kind"] == "plan"
    _wait(lambda: math.dist(_pose(server)[:2], start[:2]) > 0.1, 15.0, "the robot to move")
    _wait(lambda: _status(server)["active_run"] is None, 30.0, "the run to end")
    run = next(r for r in _runs(server) if r["id"] == run_id)
    assert run["status"] == "completed", f"{run}\n{_run_events(server, run_id)}"
    end = _pose(server)
    # The run went to the clicked waypoint: the robot ends near it (the simulated robot has
    # realistic tracking error), and the server's final error is measured from that point.
    error_m = math.dist(end[:2], CLICKS_M[-1])
    assert error_m < 0.35, end
    assert abs(error_m - run["metrics"]["final_position_error_m"]) < 0.03, (end, run["metrics"])
    assert math.dist(end[:2], start[:2]) > 1.0
    page.get_by_text(f"Run #{run_id}").first.wait_for()
    _tab(page, "Runs")
    id_cell = page.locator("td", has_text=re.compile(rf"^{run_id}$"))
    row = page.locator("tr").filter(has=id_cell).filter(has_text="completed").filter(has_text="plan")
    row.first.wait_for()
    _tab(page, "Run")
    _shot(page, "2-run-complete")


def test_jog_key_i_moves_and_release_stops(server: ServerProc, console: Any) -> None:
    page = console
    _tab(page, "Jog")
    pad = page.frame_locator("iframe[data-omniball-pad]")
    pad.get_by_text("connected").wait_for()
    _shot(page, "3-jog-tab")
    x0, y0, h0 = _pose(server)
    page.keyboard.down("i")
    try:
        _wait(lambda: _status(server)["mode"] == "jog", 10.0, "jog mode")
        _wait(lambda: math.dist(_pose(server)[:2], (x0, y0)) > 0.05, 10.0, "the robot to move")
        pad.get_by_text("keyboard · vx 0.50").wait_for()  # the pad echoes the held key at scale 0.5
        _shot(page, "4-jogging")
    finally:
        page.keyboard.up("i")
    x1, y1, _ = _pose(server)
    heading = math.radians(h0)
    forward = (x1 - x0) * math.cos(heading) + (y1 - y0) * math.sin(heading)
    assert forward > 0.04, (x0, y0, x1, y1)

    # Key-up: the command ramps to zero and the controller applies zero duty...
    def zero_duty() -> bool:
        st = _status(server)
        return all(d == 0.0 for d in st["duty"]) and all(d == 0.0 for d in (st["applied_duty"] or [1.0]))

    _wait(zero_duty, 10.0, "zero duty after key-up")

    # ...and the robot stays put: the mean of ten camera poses (σ 5 mm each) does not move.
    def mean_xy() -> tuple[float, float]:
        pts = []
        for _ in range(10):
            pts.append(_pose(server)[:2])
            time.sleep(0.04)
        return sum(p[0] for p in pts) / 10, sum(p[1] for p in pts) / 10

    a = mean_xy()
    time.sleep(0.3)
    b = mean_xy()
    assert math.dist(a, b) < 0.01, (a, b)


def test_estop_during_run(server: ServerProc, console: Any) -> None:
    page = console
    _wait(lambda: _status(server)["active_run"] is None, 15.0, "the jog session to end")
    _tab(page, "Run")
    page.get_by_role("button", name="Run", exact=True).click()
    st = _wait(lambda: (s := _status(server))["active_run"] and s, 15.0, "the second run to start")
    run_id = st["active_run"]["id"]
    time.sleep(0.5)
    page.get_by_role("button", name="E-STOP", exact=True).click()
    _wait(lambda: _status(server)["estopped"], 10.0, "the e-stop")
    _wait(lambda: _status(server)["active_run"] is None, 10.0, "the run to end")
    run = next(r for r in _runs(server) if r["id"] == run_id)
    assert run["status"] == "estopped", run
    _shot(page, "5-estopped")
    page.get_by_role("button", name="Clear e-stop").click()
    _wait(lambda: not _status(server)["estopped"], 10.0, "the e-stop to clear")


def test_second_client_is_read_only(server: ServerProc, pw: Any, console: Any) -> None:
    other = Browser(pw)
    try:
        page = other.open_console(server)
        page.get_by_role("button", name="Take control").wait_for()
        _tab(page, "Run")
        run = page.get_by_role("button", name="Run", exact=True)
        _wait(run.is_disabled, 10.0, "Run to be disabled for the second client")
        owner = _status(server)["owner"]
        # The status names the owner and since when.
        named = re.compile(rf"{re.escape(owner)} since \d\d:\d\d:\d\d \(read-only here\)")
        page.get_by_text(named).first.wait_for()
        _shot(page, "6-second-client")
        _tab(page, "Jog")
        page.frame_locator("iframe[data-omniball-pad]").get_by_text("read-only").wait_for()
        page.get_by_text("take control to jog").wait_for()
        # E-stop works for everyone (button and space bar); clearing it needs the lease.
        for how in ("button", "space bar"):
            if how == "button":
                page.get_by_role("button", name="E-STOP", exact=True).click()
            else:
                page.keyboard.press("Space")
            _wait(lambda: _status(server)["estopped"], 10.0, f"the read-only client's e-stop ({how})")
            clear = page.get_by_role("button", name="Clear e-stop")
            clear.wait_for()
            assert clear.is_disabled()
            console.get_by_role("button", name="Clear e-stop").click()
            _wait(lambda: not _status(server)["estopped"], 10.0, "the owner to clear the e-stop")
    finally:
        other.close()
    assert console.get_by_role("button", name="Release control").is_visible()  # still the owner


def test_closed_loop_run_from_the_run_tab_ends_on_the_goal(server: ServerProc, console: Any) -> None:
    page = console
    _wait(lambda: _status(server)["active_run"] is None, 15.0, "the robot to be idle")
    # A short path from where the robot stands, so that the run takes a few seconds.
    _tab(page, "Path")
    page.get_by_role("button", name="Clear all").click()
    _wait(lambda: not _node(page, "/wp/0"), 10.0, "the path to clear")
    page.get_by_label("Add waypoints by clicking").check()  # a plain click only selects
    x, y, _ = _pose(server)
    # The goal is clicked clear of waypoint 0's gizmo, which is drawn 110 px wide at any zoom:
    # the shortest step along +x that is 150 px away on screen.
    for step_m in (0.6, 0.9, 1.2, 1.5):
        here, there = page.evaluate(PROJECT_JS, [[x, y], [x + step_m, y]])
        if math.dist(here, there) >= 150:
            break
    for i, (px, py) in enumerate((here, there)):
        page.mouse.click(px, py)
        page.wait_for_function("(n) => !!window.__viserSceneTree.getState()[n]", arg=f"/wp/{i}")
    assert not _node(page, "/wp/2")
    goal = _node_xy(page, "/wp/1")
    assert goal is not None and math.dist(goal, (x + step_m, y)) < 0.08, goal
    _tab(page, "Run")
    closed = page.get_by_label("Closed loop", exact=True)
    closed.check()
    assert closed.is_checked()
    page.get_by_role("button", name="Run", exact=True).click()
    page.get_by_text("(closed loop)").first.wait_for()  # the Run notification
    st = _wait(lambda: (s := _status(server))["active_run"] and s, 15.0, "the run to start")
    run_id = st["active_run"]["id"]
    _wait(lambda: _status(server)["active_run"] is None, 30.0, "the run to end")
    run = httpx.get(f"{server.base}/api/runs/{run_id}", timeout=5.0, verify=tls()).json()
    assert run["status"] == "completed", f"{run}\n{_run_events(server, run_id)}"
    assert run["meta"]["closed_loop"] is True, run["meta"]
    # Closed loop ends on the goal (the open-loop run above is allowed 35 cm).
    assert run["metrics"]["final_position_error_m"] <= 0.02, run["metrics"]
    page.get_by_text(f"Run #{run_id}").first.wait_for()
    _shot(page, "8-closed-loop")


def test_calibrate_tab_runs_a_job_shows_the_diff_and_accepts(server: ServerProc, console: Any) -> None:
    page = console
    _tab(page, "Calibrate")
    for name in ("line3m", "lpath"):
        page.get_by_label(name, exact=True).uncheck()
    for label in ("Repeat", "Max iterations"):
        field = page.get_by_label(label, exact=True)
        field.fill("1")
        field.press("Tab")
    # Both executors are offered with --robot sim; the note follows the choice, and the job
    # runs on the one chosen (the virtual clock: the whole job takes seconds).
    run_on = page.get_by_label("Run on", exact=True)
    assert run_on.input_value() == "virtual simulator (fast)"  # the default with --robot sim
    page.get_by_text("simulator's virtual clock").first.wait_for()
    for label, note in (
        ("robot, real time", "11 m straight ahead"),
        ("virtual simulator (fast)", "virtual clock"),
    ):
        run_on.click()
        options = page.get_by_role("option")
        options.first.wait_for()
        assert options.all_inner_texts() == ["virtual simulator (fast)", "robot, real time"]
        page.get_by_role("option", name=label, exact=True).click()
        _wait(lambda: run_on.input_value() == label, 10.0, f"Run on = {label}")  # noqa: B023
        page.get_by_text(note).first.wait_for()
    page.get_by_role("button", name="Start calibration").click()
    status = page.get_by_text(re.compile(r"Calibration #\d+: ")).first
    status.wait_for()
    found = re.search(r"#(\d+)", status.inner_text())
    assert found is not None
    url = f"{server.base}/api/calibrations/{found[1]}"
    job = lambda: httpx.get(url, timeout=5.0, verify=tls()).json()  # noqa: E731
    body = _wait(lambda: (b := job())["status"] != "running" and b, 60.0, "the calibration to finish")
    assert body["status"] in ("converged", "stable", "max_iterations"), body
    result = body["result"]
    # The tab's inputs reached the server: one iteration of rotate90, run once.
    (iteration,) = result["iterations"]
    assert [(e["experiment"], e["repeat"]) for e in iteration["experiments"]] == [("rotate90", 1)]
    (run,) = iteration["experiments"][0]["runs"]
    stored = httpx.get(f"{server.base}/api/runs/{run['run_id']}", timeout=5.0, verify=tls()).json()
    assert stored["meta"]["executor"].startswith("virtual "), stored["meta"]
    table = page.locator("table").filter(has_text="linear.max_speed_m_s")
    table.wait_for()
    text = table.inner_text()
    assert "±σ" in text and "change %" in text
    assert all(f"{c['new']:.4g}" in text for c in result["diff"])
    page.get_by_role("button", name="Accept (activate)").wait_for()
    # The tab is taller than the viewport: grow it for the shot so the charts and diff show.
    size = page.viewport_size
    page.set_viewport_size({"width": 1280, "height": 1800})
    page.evaluate(FIVE_FRAMES_JS)
    _shot(page, "7-calibrate")  # test-artifacts/, never over the tracked docs/screenshots
    page.set_viewport_size(size)
    page.get_by_role("button", name="Accept (activate)").click()
    new_id = result["new_param_set_id"]
    params = lambda: httpx.get(server.base + "/api/params", timeout=5.0, verify=tls()).json()  # noqa: E731
    _wait(lambda: any(p["active"] and p["id"] == new_id for p in params()), 10.0, "the new set to be active")
    page.get_by_text("New parameter set accepted").wait_for()
    _tab(page, "Params")
    page.get_by_text(f"Active: #{new_id}").first.wait_for()  # the Params tab refreshed
