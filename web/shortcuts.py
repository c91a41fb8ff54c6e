"""The keyboard-shortcut help: one table of what every key does on the page (jog keys, the
E-STOP, viser's camera keys), shown as an overlay by the ``?`` key or the *Keyboard shortcuts*
button (``static/help.js``). The table is data (:data:`SHORTCUTS`), rendered by the pure
:func:`shortcuts_html` (unit-tested); the jog keys are those of ``static/teleop.js``."""

from __future__ import annotations

import html
import json

from omniball.web.teleop import static_js

#: (group, ((keys, what), ...)) in the order shown.
SHORTCUTS: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("Safety", (("Space", "E-STOP: stop the robot now (anyone, from any tab)"),)),
    (
        "Jog (hold; owner only)",
        (
            ("I / K", "drive forward / back (+x / −x, body frame)"),
            ("J / L", "drive left / right (+y / −y)"),
            ("U / O", "rotate counter-clockwise / clockwise"),
            ("Gamepad LB or RB", "dead-man: hold, then left stick moves, right stick rotates"),
        ),
    ),
    (
        "Camera (3D view)",
        (
            ("W / S", "move forward / back"),
            ("A / D", "move left / right"),
            ("Q / E", "move down / up"),
            ("← → ↑ ↓", "orbit round the target"),
            ("drag · right-drag · wheel", "orbit · pan · zoom"),
        ),
    ),
    ("Help", (("?", "show or hide this help"), ("Esc", "close it"))),
)


def shortcuts_html() -> str:
    """The help's body: one table per group, every key in a ``<kbd>``."""
    out = []
    for group, rows in SHORTCUTS:
        cells = "".join(
            f"<tr><td><kbd>{html.escape(keys)}</kbd></td><td>{html.escape(what)}</td></tr>"
            for keys, what in rows
        )
        out.append(f"<h4>{html.escape(group)}</h4><table>{cells}</table>")
    return "".join(out)


#: Opens the help overlay (the *Keyboard shortcuts* button).
OPEN_HELP_JS = "window.__omniballHelp && window.__omniballHelp.open();"


def help_source(open_now: bool = False) -> str:
    """The help script with its content; ``open_now`` also opens the overlay."""
    call = "\nwindow.__omniballHelp.open();" if open_now else ""
    return f"const __OMNIBALL_HELP = {json.dumps(shortcuts_html())};\n{static_js('help.js')}{call}"
