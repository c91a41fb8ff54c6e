"""Issue 16 in a real headless Chromium against the real ``omniball serve --robot sim``: the live
run view (and its update rate on the wire), the preview on the Path tab, chart PNG/CSV export,
replay controls and the colour legend, jog sessions apart, the shortcut help, the Activate
label, calibration words, and the jog pad round at phone, tablet and desktop widths with a
two-finger touch jog.

One server and one browser for the module; the tests run in file order and build on each
other. Screenshots go to ``test-artifacts/`` (``make screenshots`` also refreshes the README's).
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import re
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zstandard

from tests.readme_shots import readme_shot
from tests.serverproc import ServerProc, start_server
from tests.test_browser import (
    CHROMIUM,
    CHROMIUM_ARGS,
    FIVE_FRAMES_JS,
    Browser,
    _runs,
    _shot,
    _status,
    _tab,
    _wait,
    deprioritise_browsers,
)

pytestmark = pytest.mark.browser

playwright_sync = pytest.importorskip("playwright.sync_api")


class WireLog:
    """The viser messages this browser received, decoded (zstd msgpack, see viser's
    ``_infra._message_producer``), each with its frame's send time on the server's clock
    (``timestampSec``; playwright hands frames over in bursts, so arrival times are useless)."""

    def __init__(self) -> None:
        self.messages: list[tuple[float, dict[str, Any]]] = []
        self._zstd = zstandard.ZstdDecompressor()

    def attach(self, page: Any) -> None:
        page.on("websocket", lambda ws: ws.on("framereceived", self._frame))

    def _frame(self, payload: Any) -> None:
        if not isinstance(payload, bytes) or len(payload) < 16:
            return
        n_inner = int.from_bytes(payload[:8], "little")
        n_comp = int.from_bytes(payload[8:16], "little")
        try:
            inner = self._zstd.decompress(payload[16 : 16 + n_comp], max_output_size=n_inner)
            body = msgspec.msgpack.decode(inner)
        except (zstandard.ZstdError, msgspec.DecodeError):
            return
        sent = float(body.get("timestampSec", math.nan))
        self.messages += [(sent, m) for m in body.get("messages", ()) if isinstance(m, dict)]

    def uplot_uuid(self, title: str) -> str:
        for _, m in self.messages:
            if m.get("type") == "GuiUplotMessage" and (m.get("props") or {}).get("title") == title:
                return str(m["uuid"])
        raise AssertionError(f"no uPlot titled {title!r} was created")

    def update_times(self, uuid: str, after: int = 0) -> list[float]:
        """Send times of the updates of GUI element ``uuid`` among messages[after:]."""
        return [t for t, m in self.messages[after:] if m.get("type") == "GuiUpdateMessage"
                and m.get("uuid") == uuid]  # fmt: skip


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (run .ci/ensure-chromium)")
    tmp = tmp_path_factory.mktemp("operator")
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
def wire() -> WireLog:
    return WireLog()


@pytest.fixture(scope="module")
def console(server: ServerProc, browser: Browser, wire: WireLog) -> Any:
    """The desktop page (1280×800), holding control, its websocket decoded into ``wire``."""
    browser.context.on("page", wire.attach)  # before the page loads: its websocket is seen
    page = browser.open_console(server)
    page.get_by_role("button", name="Take control").click()
    page.get_by_role("button", name="Release control").wait_for()
    return page


def _options(page: Any, label: str) -> list[str]:
    field = page.get_by_label(label, exact=True)
    if field.evaluate("e => e.tagName") == "SELECT":
        return [t.strip() for t in field.locator("option").all_inner_texts()]
    field.click()
    page.get_by_role("option").first.wait_for()
    texts = [t.strip() for t in page.get_by_role("option").all_inner_texts()]
    page.keyboard.press("Escape")
    return texts


def _choose(page: Any, label: str, option: str | re.Pattern[str]) -> None:
    """Pick ``option`` (its text, or the first matching the pattern) in the dropdown ``label``."""
    field = page.get_by_label(label, exact=True)
    if field.evaluate("e => e.tagName") == "SELECT":
        texts = [t.strip() for t in field.locator("option").all_inner_texts()]
        text = option if isinstance(option, str) else next(t for t in texts if option.search(t))
        field.select_option(label=text)
        return
    field.click()
    page.get_by_role("option", name=option, exact=isinstance(option, str)).first.click()


def _load_preset(page: Any, name: str) -> None:
    _tab(page, "Path")
    _choose(page, "Preset", name)
    page.get_by_role("button", name="Load preset").click()


def _download(page: Any, button: str, tmp: Path) -> Path:
    with page.expect_download(timeout=30_000) as info:
        page.get_by_role("button", name=button, exact=True).click()
    dl = info.value
    path = tmp / dl.suggested_filename
    dl.save_as(str(path))
    return path


def test_live_run_view_updates_at_10_hz_and_exports(
    server: ServerProc, console: Any, wire: WireLog, tmp_path: Path
) -> None:
    page = console
    _load_preset(page, "3×3 m L path")
    # The profile preview on the Path tab: its segment table names every column's unit.
    page.get_by_text("Profile preview", exact=True).first.click()  # collapsed by default
    page.locator("th:visible", has_text="peak m/s or °/s").first.wait_for()
    page.locator("th:visible", has_text="WR m or °").first.wait_for()
    page.locator("p:visible", has_text="Total time").first.wait_for()
    _shot(page, "op-1-path-preview")
    _tab(page, "Run")
    readme_shot(page, "console")
    uuid = wire.uplot_uuid("Live position")
    mark = len(wire.messages)
    page.get_by_role("button", name="Run", exact=True).click()
    st = _wait(lambda: (s := _status(server))["active_run"] and s, 15.0, "the run to start")
    run_id = st["active_run"]["id"]
    page.get_by_text(f"Run #{run_id} live:").first.wait_for()
    _shot(page, "op-2-live-running")
    _wait(lambda: _status(server)["active_run"] is None, 60.0, "the run to end")
    run = next(r for r in _runs(server) if r["id"] == run_id)
    assert run["status"] == "completed", run
    page.get_by_text(f"Run #{run_id} finished:").first.wait_for()
    # While it drove, the charts were resent at >= 10 Hz (the server's send times of this
    # browser's frames; the last update is the "finished" one).
    times = wire.update_times(uuid, mark)[:-1]
    rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 2 else 0.0
    size = page.viewport_size
    page.set_viewport_size({"width": 1280, "height": 1700})  # the four charts in one picture
    page.get_by_text("Live run: planned against measured").scroll_into_view_if_needed()
    page.evaluate(FIVE_FRAMES_JS)
    readme_shot(page, "live-run")
    page.set_viewport_size(size)

    # CSV: every header carries its unit, one row per status sample of the run.
    rows = list(csv.reader(io.StringIO(_download(page, "Export live CSV", tmp_path).read_text())))
    head = rows[0]
    assert head[:8] == [
        "t_s", "planned_x_m", "measured_x_m", "planned_y_m", "measured_y_m",
        "planned_heading_deg", "measured_heading_deg", "position_error_mm",
    ]  # fmt: skip
    assert len(head) == 8 + len(_status(server)["duty"]) and all(h.startswith("duty_") for h in head[8:])
    t = [float(r[0]) for r in rows[1:]]
    assert t == sorted(t) and len(t) > 10
    # One sample per status read of the page's loop; the charts are resent on every second
    # read (60 ms after the last push), so at >= 10 Hz unless the loop itself reads slower
    # than 20 Hz (a host loaded far beyond its cores: then at least every second read).
    sample_hz = (len(t) - 1) / (t[-1] - t[0])
    print(f"live chart: {len(times)} updates at {rate:.1f} Hz; the page read status at {sample_hz:.1f} Hz")
    assert rate >= min(10.0, 0.45 * sample_hz), (rate, sample_hz)
    assert float(rows[-1][1]) == pytest.approx(3.0, abs=0.01)  # the plan ends at (3, 3) m
    assert float(rows[-1][3]) == pytest.approx(3.0, abs=0.01)
    assert math.dist((float(rows[-1][2]), float(rows[-1][4])), (3.0, 3.0)) < 0.5  # the robot near it
    png = _download(page, "Export live PNG", tmp_path)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, len(data)
    shutil.copyfile(png, Path(_shot(page, "op-3-live-exported")).with_name("op-3-live-export.png"))
    preview = _download(page, "Export preview CSV", tmp_path).read_text().splitlines()
    assert preview[0].startswith("t_s,vx_m_s,vy_m_s,wz_deg_s,distance_m,angle_deg,duty_")


_STATE = re.compile(
    r"(playing at \S+(?: · loop)?|paused(?: · loop)?) · ([\d.]+) / ([\d.]+) s · waypoint stop (\d+)/(\d+)"
)


def _replay(state: Any) -> tuple[str, float, float, int, int]:
    """(what it does, t s, duration s, stops passed, stops) from the replay's state line."""
    found = _STATE.search(state.first.inner_text())
    assert found is not None, state.first.inner_text()
    return found[1], float(found[2]), float(found[3]), int(found[4]), int(found[5])


def _jog_briefly(page: Any, server: ServerProc) -> int:
    _tab(page, "Jog")
    page.frame_locator("iframe[data-omniball-pad]").get_by_text("connected").wait_for()
    page.keyboard.down("j")
    try:
        st = _wait(lambda: (s := _status(server))["active_run"] and s, 10.0, "the jog session")
        time.sleep(0.6)
        readme_shot(page, "jog")
    finally:
        page.keyboard.up("j")
    run_id = int(st["active_run"]["id"])
    _wait(lambda: _status(server)["active_run"] is None, 20.0, "the jog session to end")
    return run_id


def test_replay_controls_legend_and_jog_sessions_apart(server: ServerProc, console: Any) -> None:
    page = console
    jog_id = _jog_briefly(page, server)
    # A second plan run of the same path, for the overlay.
    _tab(page, "Run")
    page.get_by_role("button", name="Run", exact=True).click()
    st = _wait(lambda: (s := _status(server))["active_run"] and s, 15.0, "the second run")
    second = st["active_run"]["id"]
    _wait(lambda: _status(server)["active_run"] is None, 60.0, "the second run to end")
    plans = [r for r in _runs(server) if r["kind"] == "plan"]
    first = min(r["id"] for r in plans)
    _tab(page, "Runs")
    page.get_by_role("button", name="Refresh list").click()
    jogs = page.locator("table").filter(has=page.locator("th", has_text="status")).last
    page.get_by_text("Jog sessions", exact=True).wait_for()
    jog_row = page.locator("tr:visible").filter(has=page.locator("td", has_text=re.compile(rf"^{jog_id}$")))
    jog_row.first.wait_for()
    assert "mm" not in jog_row.first.inner_text() and "jog" not in jogs.locator("th").all_inner_texts()
    # Replay the first run.
    _choose(page, "Run", re.compile(rf"^#{first} plan "))
    page.get_by_role("button", name="Replay in 3D").click()
    state = page.locator("p", has_text=re.compile(r"(playing|paused) .*waypoint stop"))
    state.first.wait_for()
    assert _replay(state)[0] == "playing at 1×"
    pause = page.get_by_role("button", name="Pause", exact=True)
    pause.click()
    page.get_by_role("button", name="Play", exact=True).wait_for()
    _wait(lambda: _replay(state)[0] == "paused", 10.0, "the paused state")
    # Speed, loop, step to the next waypoint.
    assert _options(page, "Replay speed") == ["0.25×", "0.5×", "1×", "2×", "4×", "8×"]
    _choose(page, "Replay speed", "8×")
    page.get_by_label("Loop", exact=True).check()
    page.get_by_role("button", name="Play", exact=True).click()
    _wait(lambda: _replay(state)[0] == "playing at 8× · loop", 10.0, "playing at 8× with loop")
    seen: list[float] = []
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and not any(b < a for a, b in itertools.pairwise(seen)):
        seen.append(_replay(state)[1])
        time.sleep(0.15)
    assert any(b < a for a, b in itertools.pairwise(seen)), f"no wrap-around at 8× with loop: {seen}"
    page.get_by_role("button", name="Pause", exact=True).click()
    page.get_by_role("button", name="Play", exact=True).wait_for()
    page.get_by_label("Loop", exact=True).uncheck()
    verb, t, duration, passed, stops = _replay(state)
    assert verb == "paused" and stops >= 3, _replay(state)  # the L path stops at its waypoints
    if passed == stops:  # paused right at the end: Play starts over from 0
        page.get_by_role("button", name="Play", exact=True).click()
        page.get_by_role("button", name="Pause", exact=True).click()
        _wait(lambda: _replay(state)[3] < stops, 10.0, "a replay time before the end")
        verb, t, duration, passed, stops = _replay(state)
    for k in range(passed + 1, stops + 1):  # step through every stop left; the last is the end
        page.get_by_role("button", name="Next waypoint").click()
        _wait(lambda: _replay(state)[3] == k, 10.0, f"waypoint stop {k}")  # noqa: B023
        verb, t_k, *_ = _replay(state)
        assert verb == "paused" and t_k > t, (k, t, _replay(state))
        t = t_k
    assert t == pytest.approx(duration, abs=0.01)
    # Overlay the second run: the legend is on the canvas and in the metrics table's header.
    _choose(page, "Overlay run (same path)", re.compile(rf"^#{second} plan "))
    legend = page.locator("#omniball-legend")
    overlay = f"run #{second} (overlay)"
    _wait(lambda: overlay in (legend.inner_text() if legend.count() else ""), 10.0, "the legend")
    text = legend.inner_text()
    assert f"planned, run #{first}" in text and f"measured, run #{first}" in text, text
    def swatch(run: int) -> str:
        cell = page.locator("th", has_text=f"run #{run}").first
        return str(cell.locator("span").first.evaluate("e => getComputedStyle(e).color"))

    assert swatch(first) == "rgb(230, 90, 30)" and swatch(second) == "rgb(150, 40, 180)"  # as drawn
    page.evaluate(FIVE_FRAMES_JS)
    readme_shot(page, "replay")
    page.get_by_role("button", name="Clear replay").click()
    _wait(lambda: legend.count() == 0, 10.0, "the legend to go with the replay")


def test_shortcut_help_activate_label_and_calibration_words(server: ServerProc, console: Any) -> None:
    page = console
    page.mouse.click(300, 650)  # focus the 3D view (a plain click only selects)
    page.keyboard.press("?")
    help_box = page.get_by_role("dialog", name="Keyboard shortcuts")
    help_box.wait_for()
    text = help_box.inner_text()
    for key in ("I / K", "J / L", "U / O", "Space", "W / S", "Q / E", "E-STOP"):
        assert key in text, key
    _shot(page, "op-4-shortcuts")
    page.keyboard.press("Escape")
    help_box.wait_for(state="detached")
    page.get_by_role("button", name="Keyboard shortcuts (?)").click()
    help_box.wait_for()
    page.keyboard.press("?")
    help_box.wait_for(state="detached")
    # The Activate button says what it activates.
    _tab(page, "Params")
    activate = page.get_by_role("button", name=re.compile(r"^Activate"))
    activate.wait_for()
    assert activate.inner_text().strip() == "Activate: pick a version above"
    assert page.get_by_role("button", name=re.compile("Version")).count() == 0
    _choose(page, "Version", re.compile(r"^#1 "))
    _wait(lambda: re.fullmatch(r"Activate #1 “.+”( \(active now\))?", activate.inner_text().strip()), 10.0,
          "the label of version #1")  # fmt: skip
    # A calibration outcome in words, against the thresholds it ran with.
    _tab(page, "Calibrate")
    for name in ("line3m", "lpath"):
        page.get_by_label(name, exact=True).uncheck()
    for label in ("Repeat", "Max iterations"):
        field = page.get_by_label(label, exact=True)
        field.fill("1")
        field.press("Tab")
    page.get_by_role("button", name="Start calibration").click()
    outcome = re.compile(r"(Converged|Stable|Stopped at the iteration limit)")
    words = page.locator("p").filter(has_text=outcome)
    words.first.wait_for(timeout=90_000)
    said = words.first.inner_text()
    assert re.search(r"residual [\d.]+ cm is (within|above) your 2 cm threshold", said), said
    assert re.search(r"residual [\d.]+° is (within|above) your 1° threshold", said), said
    size = page.viewport_size
    page.set_viewport_size({"width": 1280, "height": 1800})
    page.evaluate(FIVE_FRAMES_JS)
    readme_shot(page, "calibrate")
    page.set_viewport_size(size)
    page.get_by_role("button", name="Reject").click()


class TouchBrowser(Browser):
    """A Chromium context with touch input and a given viewport."""

    def __init__(self, pw: Any, width: int, height: int) -> None:
        self.profile = Path(tempfile.mkdtemp(prefix="omniball-chromium-"))
        self.context = pw.chromium.launch_persistent_context(
            str(self.profile), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": width, "height": height}, has_touch=True,
        )  # fmt: skip
        deprioritise_browsers()


def _pad_sticks(page: Any) -> dict[str, dict[str, float]]:
    frame = page.frame_locator("iframe[data-omniball-pad]")
    frame.locator("#move").wait_for()
    return {k: frame.locator(f"#{k}").bounding_box() for k in ("move", "turn")}


def _assert_round(page: Any, what: str) -> dict[str, dict[str, float]]:
    boxes = _pad_sticks(page)
    move = boxes["move"]
    assert move["width"] >= 100 and abs(move["width"] - move["height"]) < 1.0, (what, move)
    return boxes


def _assert_estop_clear_of_pad(page: Any, what: str) -> None:
    """The pinned E-STOP is on screen and covers no part of the jog pad (sticks and status)."""
    estop = page.locator("#omniball-estop button").bounding_box()
    pad = page.locator("iframe[data-omniball-pad]").bounding_box()
    view = page.viewport_size
    assert estop is not None and pad is not None, (what, estop, pad)
    assert estop["x"] >= 0 and estop["x"] + estop["width"] <= view["width"], (what, estop)
    assert estop["y"] >= 0 and estop["y"] + estop["height"] <= view["height"], (what, estop)
    apart = (
        estop["x"] + estop["width"] <= pad["x"] or pad["x"] + pad["width"] <= estop["x"]
        or estop["y"] + estop["height"] <= pad["y"] or pad["y"] + pad["height"] <= estop["y"]
    )  # fmt: skip
    assert apart, (what, "E-STOP over the pad", estop, pad)


def test_jog_pad_round_at_any_width_and_two_finger_touch(server: ServerProc, pw: Any, console: Any) -> None:
    _tab(console, "Jog")
    _assert_round(console, "desktop 1280 px")
    phone = TouchBrowser(pw, 390, 844)
    try:
        page = phone.open_console(server)
        _tab(page, "Jog")
        _assert_round(page, "phone 390 px")
        _assert_estop_clear_of_pad(page, "phone 390 px")
        _shot(page, "op-5-phone-pad")
        page.set_viewport_size({"width": 820, "height": 1180})  # a tablet
        page.evaluate(FIVE_FRAMES_JS)
        _tab(page, "Jog")  # viser rebuilds its panel when it leaves the phone layout
        boxes = _assert_round(page, "tablet 820 px")
        _assert_estop_clear_of_pad(page, "tablet 820 px")
        page.get_by_role("button", name="Take control").click()
        page.get_by_role("button", name="Take over").click()
        page.get_by_role("button", name="Release control").wait_for()
        page.frame_locator("iframe[data-omniball-pad]").get_by_text("connected").wait_for()
        # Two fingers: one pushes the move stick forward, the other the turn stick right.
        move, turn = boxes["move"], boxes["turn"]
        centre = (move["x"] + move["width"] / 2, move["y"] + move["height"] / 2)
        turn_c = (turn["x"] + turn["width"] / 2, turn["y"] + turn["height"] / 2)
        cdp = page.context.new_cdp_session(page)

        def touch(kind: str, k: float) -> None:
            pts = [
                {"x": centre[0], "y": centre[1] - k * move["height"] * 0.4, "id": 1},
                {"x": turn_c[0] + k * turn["width"] * 0.4, "y": turn_c[1], "id": 2},
            ]
            points = [] if kind == "touchEnd" else pts
            cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": points})

        touch("touchStart", 0.05)
        try:
            for i in range(1, 6):
                touch("touchMove", i / 5)
                time.sleep(0.05)
            pad = page.frame_locator("iframe[data-omniball-pad]")
            status = pad.locator("#status")
            _wait(lambda: re.search(r"vx 0\.[1-9]\d.*wz -0\.[1-9]", status.inner_text()), 10.0,
                  "both sticks held")  # fmt: skip
            start = _status(server)
            _wait(lambda: _status(server)["mode"] == "jog", 10.0, "jog mode")
            p0, h0 = start["pose"], start["pose"]["heading_deg"]

            def moved_and_turned() -> tuple[float, float]:
                touch("touchMove", 1.0)  # both fingers stay down while the robot moves
                p1 = _status(server)["pose"]
                return math.dist((p0["x_m"], p0["y_m"]), (p1["x_m"], p1["y_m"])), (
                    p1["heading_deg"] - h0 + 180.0
                ) % 360.0 - 180.0

            # Translates and rotates (the turn stick right: clockwise) at once.
            _wait(lambda: (m := moved_and_turned())[0] > 0.03 and m[1] < -1.0, 15.0, "a move and a turn")
            _shot(page, "op-6-tablet-two-finger-jog")
        finally:
            touch("touchEnd", 0.0)
        _wait(lambda: all(d == 0.0 for d in _status(server)["duty"]), 10.0, "zero duty after lifting")
    finally:
        phone.close()
