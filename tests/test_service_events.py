"""Faults the operator can see and clear, and the safety event log: ConsoleService in-process
with the real stack below it (serial driver ↔ pty ↔ firmware emulator ↔ simulated robot) and a
real SQLite file. The faults are real: the emulator stops hearing the setpoints and its
watchdog trips, the pty is unplugged, the e-stop is pressed."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from omniball.drivers.protocol import ControllerState, Fault
from omniball.server.app import open_console
from omniball.server.console.events import event_text, fault_flags
from omniball.server.console.service import ConsoleService
from omniball.server.control.hardware import Hardware
from omniball.server.control.hosts import ThreadHost
from omniball.server.settings import Settings
from omniball.server.storage import Event, EventKind, open_database
from omniball.web.service import Busy, NotOwner, Rejected

from tests.serverproc import wait_for


def _session(svc: ConsoleService, name: str) -> str:
    """A client key the service accepts: a server-issued lease secret where the service issues
    them (``open_session``), else the name itself."""
    open_session = getattr(svc, "open_session", None)
    if open_session is None:
        return name
    from omniball.web.service import ClientInfo, ClientKind  # type: ignore[attr-defined,unused-ignore]

    key: str = open_session(ClientInfo(name, ClientKind.API))
    return key


@pytest.fixture
def console(tmp_path: Path) -> Iterator[tuple[ConsoleService, Hardware]]:
    # The thread host runs the loop in-process, so the test can reach the emulator.
    settings = Settings(db=str(tmp_path / "ev.db"), control="thread").validated()
    db = open_database(settings.db)
    svc = open_console(settings, db, api_base="http://127.0.0.1:1")
    assert isinstance(svc.host, ThreadHost)
    svc.start()
    try:
        yield svc, svc.host.hardware
    finally:
        svc.close()
        db.close()


def _watchdog_fault(svc: ConsoleService, hw: Hardware) -> Any:
    """Arm, then make the emulator deaf to the setpoint stream until its watchdog trips."""
    assert hw.firmware is not None
    emu = hw.firmware.emulator
    svc.host.arm()
    assert wait_for(lambda: emu.state is ControllerState.ARMED, 2.0)
    emu.inject_rx_garble(1.0)
    try:
        assert wait_for(lambda: emu.state is ControllerState.FAULT, 2.0)
    finally:
        emu.inject_rx_garble(0.0)
    return emu


def test_link_fault_is_shown_with_flags_and_since_and_the_owner_clears_it(
    console: tuple[ConsoleService, Hardware],
) -> None:
    svc, hw = console
    owner, other = _session(svc, "op"), _session(svc, "bystander")
    svc.take_control(owner)
    assert wait_for(lambda: svc.host.driver_status().link.value == "connected", 5.0)
    assert svc.fault() is None  # a healthy, idle console has nothing to show
    t0 = time.time()
    emu = _watchdog_fault(svc, hw)
    info = _wait_fault(svc, lambda f: f.controller == "FAULT")
    assert info.flags == ("LINK",)
    # A loaded host misses telemetry periods now and then: the link may read stale meanwhile.
    assert info.link in ("connected", "stale") and not info.estopped and info.clearable
    assert t0 - 0.5 <= info.since_s <= time.time()
    time.sleep(0.3)
    again = svc.fault()
    assert again is not None and again.since_s == info.since_s  # the same fault, the same onset

    with pytest.raises(NotOwner):
        svc.clear_fault(other)
    assert emu.faults == Fault.LINK  # still latched
    svc.clear_fault(owner)
    assert wait_for(lambda: emu.state is ControllerState.DISARMED and emu.faults == Fault.NONE, 2.0)
    assert wait_for(lambda: svc.fault() is None, 2.0)
    events = svc.events(5)
    newest = events[0]
    assert newest.kind == "fault" and "fault cleared" in newest.text and "LINK" in newest.text
    # Who cleared it, by the session's readable name: never its secret, which would let any
    # reader of the log act as the owner.
    assert owner not in newest.text and "op" in newest.text, newest.text
    assert all(owner not in str(e.detail) for e in svc.db.list_events(limit=50))
    # The onset was logged too, once, although no run was active to log it.
    onsets = [e for e in svc.events(20) if e.kind == "fault" and "while idle" in e.text]
    assert len(onsets) == 1 and "LINK" in onsets[0].text, [e.text for e in events]


def _wait_fault(svc: ConsoleService, pred: Any, timeout_s: float = 3.0) -> Any:
    found: list[Any] = []

    def check() -> bool:
        f = svc.fault()
        if f is not None and pred(f):
            found.append(f)
            return True
        return False

    assert wait_for(check, timeout_s), svc.fault()
    return found[0]


def test_estop_is_a_fault_cleared_as_an_estop_and_a_dead_link_cannot_be_cleared(
    console: tuple[ConsoleService, Hardware],
) -> None:
    svc, hw = console
    assert hw.firmware is not None
    owner = _session(svc, "op")
    svc.take_control(owner)
    assert wait_for(lambda: svc.host.driver_status().link.value == "connected", 5.0)
    svc.estop(owner)
    info = _wait_fault(svc, lambda f: f.controller == "ESTOP")
    assert info.estopped and info.clearable and "ESTOP" in info.flags
    assert "e-stop" in svc.status().message
    svc.clear_fault(owner)
    assert not svc.host.snapshot().estopped
    assert "e-stop" not in svc.status().message  # cleared: the status no longer says it
    assert wait_for(lambda: svc.fault() is None, 2.0)
    kinds = [e.kind for e in svc.events(10)]
    assert kinds[:2] == ["estop_clear", "estop"]  # recorded as an e-stop, newest first

    hw.firmware.unplug()
    try:
        info = _wait_fault(svc, lambda f: f.link in ("disconnected", "connecting"))
        assert not info.clearable
        with pytest.raises(Busy, match="link is"):
            svc.clear_fault(owner)
    finally:
        hw.firmware.replug()
    assert wait_for(lambda: svc.host.driver_status().link.value == "connected", 5.0)


def test_events_are_the_safety_kinds_newest_first_and_the_limit_is_checked(
    console: tuple[ConsoleService, Hardware],
) -> None:
    svc, _hw = console
    db = svc.db
    db.add_event(EventKind.ESTOP, {"client": "browser 1 (127.0.0.1)"}, t=100.0)
    db.add_event(EventKind.RUN, {"status": "completed"}, t=101.0)
    db.add_event(EventKind.LINK_DOWN, {"link": "stale"}, t=102.0)
    db.add_event(EventKind.OWNERSHIP, {"from": None, "to": "browser 2", "why": "take"}, t=103.0)
    old = [e for e in svc.events(50) if e.t_s < 1000.0]
    assert [e.kind for e in old] == ["ownership", "link_down", "estop"]  # no run events
    assert [e.t_s for e in old] == [103.0, 102.0, 100.0]
    assert old[0].text == "control take: nobody → browser 2"
    assert len(svc.events(1)) == 1
    for bad in (0, 501, True, 2.5):
        with pytest.raises(Rejected, match="limit"):
            svc.events(bad)  # type: ignore[arg-type]


def _event(kind: EventKind, detail: dict[str, Any], run_id: int | None = None) -> Event:
    return Event(1, 0.0, kind, run_id, detail)


def test_event_text_and_fault_flags() -> None:
    assert fault_flags(Fault.NONE) == ()
    assert fault_flags(Fault.LINK | Fault.ESTOP | Fault.RESET) == ("LINK", "ESTOP", "RESET")
    fault = _event(EventKind.FAULT, {"detail": "link connected, controller FAULT (faults LINK)"}, 7)
    assert event_text(fault) == "run #7 faulted: link connected, controller FAULT (faults LINK)"
    cleared = _event(EventKind.FAULT, {"cleared": ["LINK"], "client": "browser 1"})
    assert event_text(cleared) == "fault cleared by browser 1 (flags LINK)"
    assert event_text(_event(EventKind.LINK_UP, {"link": "connected"})) == "link connected"
    assert event_text(_event(EventKind.ESTOP_CLEAR, {})) == "e-stop cleared by nobody"
    assert len(event_text(_event(EventKind.FAULT, {"detail": "x" * 500}))) == 160
    took = {"from": "browser 1 (127.0.0.1)", "to": "API client curl/8 (127.0.0.1)", "why": "takeover"}
    assert event_text(_event(EventKind.OWNERSHIP, took)) == (
        "control taken over by API client curl/8 (127.0.0.1) from browser 1 (127.0.0.1)"
    )
    assert event_text(_event(EventKind.OWNERSHIP, {"to": "browser 2", "why": "acquired"})) == (
        "control taken by browser 2"
    )


def test_page_fault_and_events_text() -> None:
    from omniball.web.panels_events import age_text, events_md, fault_md
    from omniball.web.service import EventInfo, FaultInfo

    now = time.mktime((2026, 12, 17, 12, 0, 30, 0, 0, -1))
    info = FaultInfo(("LINK",), "connected", "FAULT", False, now - 95.0, "controller FAULT", True)
    text = fault_md(info, now, is_owner=True)
    assert text.startswith("**⚠ CONTROLLER FAULT** since 11:58:55 (1 min 35 s ago)")
    assert "`LINK` setpoint watchdog" in text and "**controller** FAULT" in text
    assert "Only the client holding control" in fault_md(info, now, is_owner=False)
    down = FaultInfo((), "disconnected", None, False, now - 2.0, "link disconnected: EIO", False)
    assert fault_md(down, now, is_owner=True).startswith("**⚠ LINK DISCONNECTED**")
    assert "Nothing to clear yet" in fault_md(down, now, is_owner=True)
    assert age_text(-3.0) == "0 s" and age_text(7300.0) == "2 h 01 min"
    rows = events_md([EventInfo(2, now - 1.0, "estop", None, "E-STOP pressed by a|b")], now).splitlines()
    assert rows[2] == "| 12:00:29 | E-STOP | E-STOP pressed by a\\|b |"
    yesterday = events_md([EventInfo(1, now - 86400.0, "link_up", None, "link connected")], now)
    assert "2026-12-16 12:00:30" in yesterday
