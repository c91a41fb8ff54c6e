"""Faults the operator can see and clear, and the events panel.

:class:`FaultPanel` sits above the tabs: when the service reports a fault
(``RobotService.fault()``: controller FAULT or ESTOP, e-stop latched, link down or stale) it
says why (the latched flags and what they mean, the link and controller state, since when:
wall-clock time and age) with a *Clear fault* button, enabled for the owner only.
:class:`EventsPanel` is the Events tab: link, fault, e-stop and ownership events, newest first,
with their wall-clock time. :class:`SafetyFeed` polls the service once for every session (the
page's update thread): the fault at the GUI rate, the events at ~1 Hz, resent only on change.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

from omniball.web.service import EventInfo, FaultInfo

if TYPE_CHECKING:
    from omniball.web.panel_host import PanelHost

#: What each controller fault flag means (docs/protocol.md), for the operator.
FLAG_MEANING = {
    "LINK": "setpoint watchdog: the controller got no setpoint within its watchdog period",
    "ESTOP": "e-stop latched in the controller",
    "OVERCURRENT": "motor over-current",
    "UNDERVOLTAGE": "supply under-voltage",
    "RESET": "the controller rebooted",
}
_KIND_LABEL = {
    "link_up": "link",
    "link_down": "link",
    "fault": "fault",
    "estop": "E-STOP",
    "estop_clear": "e-stop",
    "ownership": "control",
}


def clock_text(t_s: float, now_s: float) -> str:
    """Local wall-clock time ``HH:MM:SS``, with the date when it is not today."""
    t, now = time.localtime(t_s), time.localtime(now_s)
    if (t.tm_year, t.tm_yday) == (now.tm_year, now.tm_yday):
        return time.strftime("%H:%M:%S", t)
    return time.strftime("%Y-%m-%d %H:%M:%S", t)


def age_text(age_s: float) -> str:
    """``4 s``, ``3 min 05 s``, ``2 h 07 min`` (negative ages, from clock skew, read 0 s)."""
    s = max(0, int(age_s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s // 60 % 60:02d} min"


def fault_title(info: FaultInfo) -> str:
    """What stops the robot, most fundamental first: no link, e-stop, controller fault."""
    if info.link in ("disconnected", "connecting"):
        return f"LINK {info.link.upper()}"
    if info.estopped or info.controller == "ESTOP":
        return "E-STOPPED"
    if info.controller == "FAULT":
        return "CONTROLLER FAULT"
    return f"LINK {info.link.upper()}"


def fault_md(info: FaultInfo, now_s: float, *, is_owner: bool) -> str:
    """The fault block: title, flags with their meaning, link and controller, since when."""
    lines = [f"**⚠ {fault_title(info)}** since {clock_text(info.since_s, now_s)} "
             f"({age_text(now_s - info.since_s)} ago)"]
    if info.flags:
        flags = "; ".join(f"`{f}` {FLAG_MEANING.get(f, '')}".rstrip() for f in info.flags)
        lines.append(f"**Flags** {flags}")
    else:
        lines.append("**Flags** none latched")
    lines.append(f"**Link** {info.link} · **controller** {info.controller or '–'}")
    if info.message:
        lines.append(f"_{info.message}_")
    if not info.clearable:
        lines.append("_Nothing to clear yet: the link recovers by itself when the controller answers._")
    elif not is_owner:
        lines.append("_Only the client holding control can clear it._")
    return "  \n".join(lines)


def events_md(events: Sequence[EventInfo], now_s: float) -> str:
    """The events as a table, in the order given (the service gives newest first)."""
    if not events:
        return "_No link, fault, e-stop or control events yet._"
    rows = ["| time | | event |", "|---|---|---|"]
    for e in events:
        text = e.text.replace("|", "\\|")
        rows.append(f"| {clock_text(e.t_s, now_s)} | {_KIND_LABEL.get(e.kind, e.kind)} | {text} |")
    return "\n".join(rows)


class FaultPanel:
    """The fault block and its *Clear fault* button (hidden while nothing is wrong)."""

    def __init__(self, session: PanelHost) -> None:
        self.s = session
        gui = session.gui
        self.text = gui.add_markdown("", visible=False)
        self.clear = gui.add_button("Clear fault", color="orange", visible=False, disabled=True,
                                    hint="Clear the latched fault (the holder of control only)")
        session.on_click(self.clear, self._clear, "Clear fault refused")
        self._content = ""

    def _clear(self) -> None:
        self.s.service.clear_fault(self.s.key)
        self.s.notify("Fault cleared", "the controller is DISARMED; a run or jog arms it again", error=False)

    def show(self, info: FaultInfo | None, now_s: float) -> None:
        if info is None:
            if self.text.visible:
                self.text.visible = False
                self.clear.visible = False
                self._content = ""
            return
        content = fault_md(info, now_s, is_owner=self.s.is_owner)
        if content != self._content:
            self._content = content
            self.text.content = content
        disabled = not (self.s.is_owner and info.clearable)
        if self.clear.disabled != disabled:
            self.clear.disabled = disabled
        if not self.text.visible:
            self.text.visible = True
            self.clear.visible = True


class EventsPanel:
    """The Events tab: a table of the newest safety events."""

    def __init__(self, session: PanelHost) -> None:
        self.table = session.gui.add_markdown(events_md((), time.time()))

    def show(self, events: Sequence[EventInfo], now_s: float) -> None:
        self.table.content = events_md(events, now_s)
