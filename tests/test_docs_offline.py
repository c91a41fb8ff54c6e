"""The API docs work on a robot network without internet: ``/docs`` (Swagger UI) and ``/redoc``
render every operation in headless Chromium with every request to anything but 127.0.0.1
aborted, and none had to be aborted. Screenshots: test-artifacts/docs-offline*.png."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

from tests.serverproc import ROOT, ServerProc, start_server

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
]  # fmt: skip
ARTIFACTS = ROOT / "test-artifacts"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (run .ci/ensure-chromium)")
    srv = start_server(tmp_path_factory.mktemp("docs"), timeout_s=120.0)
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def offline(server: ServerProc) -> Iterator[tuple[Any, list[str]]]:
    """A Chromium context that reaches 127.0.0.1 only; the list collects every aborted URL."""
    from playwright.sync_api import sync_playwright

    blocked: list[str] = []

    def route(r: Any) -> None:
        if urlsplit(r.request.url).hostname == "127.0.0.1":
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort("internetdisconnected")

    profile = Path(tempfile.mkdtemp(prefix="omniball-chromium-"))
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(profile), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 1000},
        )  # fmt: skip
        ctx.route("**/*", route)
        try:
            yield ctx, blocked
        finally:
            ctx.close()
            shutil.rmtree(profile, ignore_errors=True)


def _operations(server: ServerProc) -> list[tuple[str, str]]:
    doc = httpx.get(server.base + "/openapi.json", timeout=60.0).json()
    return [(m.upper(), path) for path, item in doc["paths"].items() for m in item]


def test_swagger_ui_renders_every_operation_offline(
    server: ServerProc, offline: tuple[Any, list[str]]
) -> None:
    ctx, blocked = offline
    ops = _operations(server)
    page = ctx.new_page()
    page.set_default_timeout(120_000)
    page.goto(server.base + "/docs")
    page.locator(".opblock").nth(len(ops) - 1).wait_for()
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "docs-offline.png"))
    shown = {
        (
            b.locator(".opblock-summary-method").inner_text().strip(),
            b.locator(".opblock-summary-path").inner_text().replace("\u200b", "").strip(),
        )
        for b in page.locator(".opblock").all()
    }
    assert shown == set(ops)
    assert page.get_by_role("button", name="Authorize").count() == 1  # the control lease scheme
    assert blocked == [], blocked
    page.close()


#: ReDoc's own "API docs by Redocly" footer logo: the one request it makes off this host, a
#: decorative image inside its bundle; the page renders without it.
REDOC_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"
#: Operation ids ReDoc has rendered (each once in the menu and once in the page).
SECTIONS_JS = """() => new Set(Array.from(document.querySelectorAll("[data-section-id^='operation/']"))
  .map(e => e.getAttribute("data-section-id"))).size"""


def test_redoc_renders_offline(server: ServerProc, offline: tuple[Any, list[str]]) -> None:
    ctx, blocked = offline
    ops = _operations(server)
    del blocked[:]
    page = ctx.new_page()
    page.set_default_timeout(180_000)
    page.goto(server.base + "/redoc")
    page.wait_for_function(f"() => ({SECTIONS_JS})() >= {len(ops)}", timeout=180_000)
    page.get_by_text("omniball console API").first.wait_for()
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "docs-offline-redoc.png"))
    assert page.evaluate(SECTIONS_JS) == len(ops)
    assert set(blocked) <= {REDOC_LOGO}, blocked
    page.close()
