"""Page safety in a real headless Chromium: the pinned E-STOP, the fault display with *Clear
fault*, the events panel and the arena boundary.

The e-stop test runs against the real ``omniball serve`` (control loop in its child process).
The fault test runs the same app in this process (uvicorn in a thread, the control loop in a
thread) so that it can reach the firmware emulator and make it deaf to the setpoint stream:
its watchdog trips and latches a real LINK fault. Screenshots go to ``test-artifacts/``.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from omniball.drivers.protocol import ControllerState

from tests.readme_shots import readme_shot
from tests.serverproc import ServerProc, free_port, start_server, tls
from tests.test_browser import (
    CHROMIUM,
    FIVE_FRAMES_JS,
    Browser,
    _shot,
    _status,
    _tab,
    _wait,
    deprioritise_browsers,
)

pytestmark = pytest.mark.browser

playwright_sync = pytest.importorskip("playwright.sync_api")

#: Where the pinned button is and whether it is what the pointer hits at its centre.
OVERLAY_JS = """() => {
  const api = window.__omniballEstop;
  if (!api || !api.element.isConnected) return null;
  const b = api.element, r = b.getBoundingClientRect();
  const x = r.left + r.width / 2, y = r.top + r.height / 2;
  const hit = document.elementFromPoint(x, y);
  return {
    inside: r.width > 40 && r.height > 40 && r.left >= 0 && r.top >= 0
      && r.right <= innerWidth && r.bottom <= innerHeight,
    onTop: hit === b || b.contains(hit),
    hit: hit ? hit.tagName + " " + String(hit.className).slice(0, 60) : null,
    x: x, y: y,
  };
}"""

#: Scroll every scrollable container to its end; returns how many moved.
SCROLL_JS = """() => {
  let n = 0;
  for (const el of document.querySelectorAll("*")) {
    const oy = getComputedStyle(el).overflowY;
    if ((oy === "auto" || oy === "scroll") && el.scrollHeight > el.clientHeight + 20) {
      el.scrollTop = el.scrollHeight;
      n += 1;
    }
  }
  return n;
}"""

#: True if viser's own E-STOP button (in the panel) is hidden from view: scrolled out of its
#: scroll container or removed (viser's settings view replaces the panel's contents).
VISER_ESTOP_HIDDEN_JS = """() => {
  const b = [...document.querySelectorAll("button")].find(
    e => !e.closest("[data-omniball-estop]") && e.textContent.trim() === "E-STOP");
  if (!b) return true;
  const r = b.getBoundingClientRect();
  for (let p = b.parentElement; p; p = p.parentElement) {
    const oy = getComputedStyle(p).overflowY;
    if (oy === "auto" || oy === "scroll") {
      const c = p.getBoundingClientRect();
      return r.bottom <= c.top || r.top >= c.bottom;
    }
  }
  return r.bottom <= 0 || r.top >= innerHeight;
}"""

#: A full-window layer above every z-index viser uses (Mantine tooltips 300, modals 200).
COVER_JS = """() => {
  const d = document.createElement("div");
  d.id = "test-cover";
  d.style.cssText = "position:fixed;inset:0;z-index:99999;background:rgba(0,0,0,.1)";
  document.body.appendChild(d);
}"""


#: The fault block's title (case-sensitive: the status line says "controller FAULT" too).
FAULT_TITLE = re.compile("⚠ CONTROLLER FAULT")


def _overlay_ok(page: Any, where: str) -> dict[str, Any]:
    info: dict[str, Any] | None = page.evaluate(OVERLAY_JS)
    assert info is not None, f"no pinned E-STOP ({where})"
    assert info["inside"] and info["onTop"], (where, info)
    return info


@pytest.fixture(scope="module")
def pw() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (run .ci/ensure-chromium)")
    with playwright_sync.sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def browser(pw: Any) -> Iterator[Browser]:
    b = Browser(pw)
    yield b
    b.close()


def _open(browser: Browser, srv: Any) -> Any:
    """The readiness recipe of tests/test_browser.py with deadlines for a loaded 2-core box
    (the panel has taken 70 s to appear while other test suites ran)."""
    page = browser.context.new_page()
    page.set_default_timeout(300_000)
    page.set_viewport_size({"width": 1200, "height": 640})  # less software WebGL to render
    page.goto(f"http://127.0.0.1:{srv.viser_port}/")
    deprioritise_browsers()
    page.wait_for_function("() => window.__viserPointer?.hasSceneClickFilter()")
    page.get_by_role("button", name="E-STOP", exact=True).wait_for()
    page.wait_for_function("() => !!window.__omniballEstop")
    page.evaluate(FIVE_FRAMES_JS)
    toast = page.locator(".mantine-Notification-root").filter(has_text="Software WebGL")
    if toast.count():
        toast.first.locator("button").first.click()
    return page


def _take_control(page: Any) -> None:
    page.get_by_role("button", name="Take control").click()
    page.get_by_role("button", name="Release control").wait_for()


def test_pinned_estop_stays_visible_on_top_and_stops_a_jog(tmp_path: Path, browser: Browser) -> None:
    srv = start_server(tmp_path, "--robot", "sim", db=tmp_path / "estop.db", viser=True, timeout_s=180.0)
    try:
        page = _open(browser, srv)
        _take_control(page)
        _overlay_ok(page, "page loaded")
        for name in ("Path", "Run", "Jog", "Runs", "Params", "Events", "Calibrate"):
            _tab(page, name)
            _overlay_ok(page, f"tab {name}")
        # The Calibrate tab is taller than the window: scrolled down, viser's own button is gone.
        assert page.evaluate(SCROLL_JS) >= 1
        page.evaluate(FIVE_FRAMES_JS)
        assert page.evaluate(VISER_ESTOP_HIDDEN_JS), "the panel did not scroll its E-STOP away"
        _overlay_ok(page, "panel scrolled")
        _shot(page, "safety-1-scrolled")
        # A tooltip, and any layer above every z-index viser uses, stay below it.
        page.get_by_role("button", name="Start calibration").hover()
        page.evaluate(COVER_JS)
        _overlay_ok(page, "covering layer")
        page.evaluate("() => document.getElementById('test-cover').remove()")
        # viser's settings view replaces the whole panel, its E-STOP button included.
        page.locator(".tabler-icon-adjustments").first.click()
        _wait(lambda: page.evaluate(VISER_ESTOP_HIDDEN_JS), 10.0, "viser's settings view")
        where = _overlay_ok(page, "settings view")

        x0, y0, _ = _xy(srv)
        page.keyboard.down("i")
        try:
            _wait(lambda: _status(srv)["mode"] == "jog", 10.0, "jog mode")
            _wait(lambda: math.dist(_xy(srv)[:2], (x0, y0)) > 0.05, 10.0, "the robot to move")
            page.mouse.click(where["x"], where["y"])  # a real click at the button's centre
            _wait(lambda: _status(srv)["estopped"], 5.0, "the e-stop")
            _wait(lambda: _all_zero(_status(srv)), 5.0, "zero duty")
        finally:
            page.keyboard.up("i")
        # The settings view has no viser E-STOP to fall back on: this went straight to the API.
        state = page.evaluate("() => window.__omniballEstop.state")
        assert state["lastPath"] == "api", state
        page.get_by_role("status").filter(has_text="E-stopped at").wait_for()
        _shot(page, "safety-2-estopped-from-settings-view")
        page.locator(".tabler-icon-arrow-back").first.click()
        page.get_by_role("button", name="Clear e-stop").click()
        _wait(lambda: not _status(srv)["estopped"], 10.0, "the e-stop to clear")
    finally:
        srv.stop()


def _xy(srv: ServerProc) -> tuple[float, float, float]:
    p = _status(srv)["pose"] or {"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}
    return float(p["x_m"]), float(p["y_m"]), float(p["heading_deg"])


def _all_zero(st: dict[str, Any]) -> bool:
    applied = st["applied_duty"] if st["applied_duty"] is not None else [1.0]
    return all(d == 0.0 for d in st["duty"]) and all(d == 0.0 for d in applied)


class InProcessConsole:
    """``create_app`` served by uvicorn in a thread, with the control loop in a thread too."""

    def __init__(self, tmp: Path) -> None:
        import uvicorn
        from omniball.server.app import create_app
        from omniball.server.settings import Settings

        self.http_port, self.viser_port = free_port(), free_port()
        settings = Settings(
            db=str(tmp / "fault.db"), control="thread", http_port=self.http_port, viser_port=self.viser_port
        ).validated()
        self.app = create_app(settings, announce=False)
        self.server = uvicorn.Server(
            uvicorn.Config(self.app, host="127.0.0.1", port=self.http_port, log_level="warning")
        )
        self.thread = threading.Thread(target=self.server.run, name="test-uvicorn", daemon=True)
        self.thread.start()
        _wait(lambda: self.server.started, 60.0, "uvicorn")
        self.base = f"http://127.0.0.1:{self.http_port}"
        status = lambda: httpx.get(self.base + "/api/status", verify=tls()).json()  # noqa: E731
        _wait(lambda: status()["link"] == "connected", 30.0, "the link")

    @property
    def service(self) -> Any:
        return self.app.state.service

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=15.0)


def test_link_fault_shown_with_flags_and_since_cleared_by_the_owner_events_and_boundary(
    tmp_path: Path, browser: Browser
) -> None:
    con = InProcessConsole(tmp_path)
    srv: Any = con  # _status() and open_console() read .base / .viser_port
    try:
        page = _open(browser, srv)
        _take_control(page)
        # The boundary is drawn: the wall at ±arena_half_size_m and the wall less the radius.
        tree = "(n) => !!window.__viserSceneTree.getState()[n]"
        for node in ("/arena", "/arena/inner", "/arena/label"):
            assert page.evaluate(tree, node), node
        emu = con.service.host.hardware.firmware.emulator
        page.keyboard.down("i")
        try:
            _wait(lambda: _status(srv)["mode"] == "jog", 30.0, "jog mode")
        finally:
            # Released first: a held key would start a new jog, and arming clears the fault.
            page.keyboard.up("i")
        t0 = time.time()
        # The jog session is still open (it ends 2 s after the last input) when the controller
        # stops hearing the setpoints: its watchdog trips and latches LINK; the jog ends faulted.
        emu.inject_rx_garble(1.0)
        try:
            _wait(lambda: emu.state is ControllerState.FAULT, 5.0, "the watchdog fault")
        finally:
            emu.inject_rx_garble(0.0)
        block = page.locator("strong").filter(has_text=FAULT_TITLE)
        block.wait_for()
        text = page.locator("p").filter(has_text=FAULT_TITLE).first.inner_text()
        assert "LINK" in text and "watchdog" in text and " ago)" in text, text
        since = time.strftime("%H:%M:%S", time.localtime(con.service.fault().since_s))
        assert f"since {since}" in text and con.service.fault().since_s >= t0 - 1.0, text
        clear = page.get_by_role("button", name="Clear fault")
        assert clear.is_enabled()
        _tab(page, "Events")
        page.get_by_text("faulted: ").first.wait_for()  # the jog that the fault ended
        page.get_by_text("control taken by browser").first.wait_for()
        _shot(page, "safety-3-fault")
        readme_shot(page, "fault")  # docs/screenshots/fault.png under `make screenshots` only

        other = _open(browser, srv)  # another browser tab: not the owner
        try:
            other.locator("strong").filter(has_text=FAULT_TITLE).wait_for()
            assert other.get_by_role("button", name="Clear fault").is_disabled()
            other.get_by_text("Only the client holding control can clear it").wait_for()
        finally:
            other.close()

        clear.click()
        _wait(lambda: emu.state is ControllerState.DISARMED and emu.faults == 0, 5.0, "the fault to clear")
        block.wait_for(state="hidden")
        assert not clear.is_visible()
        page.get_by_text("fault cleared by").first.wait_for()  # the events panel, within ~1 s
        rows = page.locator("tr").all_inner_texts()
        cleared = next(i for i, r in enumerate(rows) if "fault cleared by" in r)
        faulted = next(i for i, r in enumerate(rows) if "faulted: " in r)
        assert cleared < faulted  # newest first
        _shot(page, "safety-4-fault-cleared")
        # The whole arena in view, for the boundary.
        for client in con.app.state.page.server.get_clients().values():
            client.camera.position = (0.0, -16.0, 17.0)
            client.camera.look_at = (0.0, 0.0, 0.0)
        _tab(page, "Path")
        time.sleep(1.0)
        _shot(page, "safety-5-arena")
    finally:
        con.stop()
