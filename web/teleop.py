"""Scripts injected into the viser client: keyboard/gamepad teleop, the pinned E-STOP, and the
on-screen pad iframe.

viser has no key-up or gamepad API and no way to pin a control outside its panel, so
``static/teleop.js`` and ``static/estop.js`` are run inside each client with viser's own
RunJavascriptMessage (:func:`run_js`; a private API, pinned to viser 1.1.1). teleop.js talks
straight to the jog websocket of the API server, estop.js to ``POST /api/estop``; the pad is a
separate page in an iframe.
"""

from __future__ import annotations

import html
import json
from functools import cache
from pathlib import Path

import viser
import viser._messages as viser_messages

STATIC_DIR = Path(__file__).resolve().parent / "static"
PAD_HEIGHT_PX = 215


@cache
def teleop_js() -> str:
    """The keyboard/gamepad script (without its config line)."""
    return (STATIC_DIR / "teleop.js").read_text(encoding="utf-8")


def teleop_source(socket_url: str, scale: float, enabled: bool) -> str:
    """The script to inject: a config constant followed by ``teleop.js``."""
    cfg = json.dumps({"url": socket_url, "scale": float(scale), "enabled": bool(enabled)})
    return f"const __OMNIBALL_CFG = {cfg};\n{teleop_js()}"


@cache
def estop_js() -> str:
    """The pinned E-STOP overlay script (without its config line)."""
    return (STATIC_DIR / "estop.js").read_text(encoding="utf-8")


def estop_source(api_base: str) -> str:
    """The pinned E-STOP overlay to inject: a config constant followed by ``estop.js``.
    ``api_base`` is the API server's base URL (``RobotService.api_base_url()``)."""
    cfg = json.dumps({"api": api_base.rstrip("/")})
    return f"const __OMNIBALL_ESTOP_CFG = {cfg};\n{estop_js()}"


def set_scale_source(scale: float) -> str:
    return f"window.__omniballTeleop && window.__omniballTeleop.setScale({float(scale)!r});"


def set_enabled_source(enabled: bool) -> str:
    return f"window.__omniballTeleop && window.__omniballTeleop.setEnabled({'true' if enabled else 'false'});"


def pad_iframe_html(pad_url: str) -> str:
    """The iframe that shows the on-screen joystick (scripts inside ``add_html`` do not run)."""
    src = html.escape(pad_url, quote=True)
    return (
        f'<iframe data-omniball-pad="1" src="{src}" title="jog pad" '
        f'style="width:100%;height:{PAD_HEIGHT_PX}px;border:0;display:block" '
        'allow="gamepad"></iframe>'
    )


def run_js(client: viser.ClientHandle, source: str) -> None:
    """Run ``source`` in one client's browser."""
    client._websock_connection.queue_message(viser_messages.RunJavascriptMessage(source=source))


@cache
def static_js(name: str) -> str:
    """A script of ``static/`` by file name."""
    return (STATIC_DIR / name).read_text(encoding="utf-8")


def legend_source(entries: list[dict[str, str]]) -> str:
    """Show the replay's colour legend over the canvas (``[{label, colour}]``; [] hides it)."""
    call = "window.__omniballLegend.hide();"
    if entries:
        call = f"window.__omniballLegend.show({json.dumps(entries)});"
    return f"{static_js('legend.js')}\n{call}"
