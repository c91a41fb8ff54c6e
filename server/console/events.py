"""Faults the operator can see and clear, and the safety event log the page lists.

:class:`FaultEvents` is the part of :class:`omniball.server.console.service.ConsoleService` behind
``fault()``, ``clear_fault()`` and ``events()`` (``omniball.web.service.RobotService``), and it
logs what the link watch (``omniball.server.console.event_log.LinkWatch``) reports. It reads the
controller state and latched fault flags from the driver status (telemetry) and the e-stop
latch from the loop snapshot; it remembers when it first saw the current fault (UNIX s), so
the page can say since when. Clearing goes through the control host's ``clear_estop`` (the
driver's CLEAR_FAULT command), the same path as clearing an e-stop.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from omniball.drivers.motor_driver import DriverStatus, LinkState
from omniball.drivers.protocol import ControllerState, Fault
from omniball.server.console.event_log import EventLog
from omniball.server.control.hosts import ControlHost
from omniball.server.control.link_loss import LINK_LOSS_S
from omniball.server.storage import Database, Event, EventKind, StorageError
from omniball.web.service import Busy, ClientInfo, EventInfo, FaultInfo, Rejected

#: The event kinds the page's events panel lists (run start/end events are on the Runs tab).
SAFETY_EVENT_KINDS = (
    EventKind.LINK_UP,
    EventKind.LINK_DOWN,
    EventKind.FAULT,
    EventKind.ESTOP,
    EventKind.ESTOP_CLEAR,
    EventKind.OWNERSHIP,
)
MAX_EVENTS = 500
#: Longest summary text of one event (a fault reason can be long).
MAX_TEXT = 160
_STOPPED_STATES = (ControllerState.FAULT, ControllerState.ESTOP)
#: Commands still reach the controller on a stale link (they are retried until acknowledged).
_COMMAND_LINKS = (LinkState.CONNECTED, LinkState.STALE)


def fault_flags(faults: Fault) -> tuple[str, ...]:
    """The names of the set flags, lowest bit first (``Fault.LINK | Fault.ESTOP`` → LINK, ESTOP)."""
    return tuple(f.name or "" for f in Fault if f and f in faults)


def _who(value: object) -> str:
    return str(value) if value not in (None, "") else "nobody"


def event_text(event: Event) -> str:
    """A one-line operator summary of a stored event."""
    d = event.detail
    kind = event.kind
    if kind is EventKind.LINK_UP:
        text = "link connected"
    elif kind is EventKind.LINK_DOWN:
        text = f"link {d.get('link', 'down')}"
    elif kind is EventKind.ESTOP:
        text = f"E-STOP pressed by {_who(d.get('client'))}"
    elif kind is EventKind.ESTOP_CLEAR:
        text = f"e-stop cleared by {_who(d.get('client'))}"
    elif kind is EventKind.OWNERSHIP:
        text = _ownership_text(d)
    elif kind is EventKind.FAULT and "cleared" in d:
        flags = ", ".join(str(f) for f in d.get("cleared") or ()) or "none"
        text = f"fault cleared by {_who(d.get('client'))} (flags {flags})"
    elif kind is EventKind.FAULT:
        run = f"run #{event.run_id} " if event.run_id is not None else ""
        text = f"{run}faulted: {d.get('detail') or 'unknown'}"
    else:
        text = f"{kind.value} {d}"
    return text if len(text) <= MAX_TEXT else text[: MAX_TEXT - 1] + "…"


def _ownership_text(d: Mapping[str, Any]) -> str:
    old, new, why = _who(d.get("from")), _who(d.get("to")), d.get("why")
    if why == "acquired":
        return f"control taken by {new}"
    if why == "takeover":
        return f"control taken over by {new} from {old}"
    if why == "released":
        return f"control released by {old}"
    return f"control {why or 'changed'}: {old} → {new}"


def ownership_logger(db: Database) -> Callable[[ClientInfo | None, ClientInfo | None, str], None]:
    """The lease's ``on_change``: each change of control as an ownership event in ``db``."""

    def log(old: ClientInfo | None, new: ClientInfo | None, why: str) -> None:
        # Readable labels only: the event log is public, the secrets are credentials.
        detail = {"from": old.label if old else None, "to": new.label if new else None, "why": why}
        db.add_event(EventKind.OWNERSHIP, detail)

    return log


class FaultEvents:
    """Fault state, fault clearing and the safety event log. Thread-safe.

    ``events`` queues event writes (off the caller's thread); ``require_owner(client)`` raises
    ``NotOwner``; ``clear_estop(client)`` is the service's
    e-stop clearing (used when the stop is an e-stop, so it is recorded as one); ``label(client)``
    is the session's readable name, what the log records (never the session's secret)."""

    def __init__(
        self,
        host: ControlHost,
        db: Database,
        events: EventLog,
        require_owner: Callable[[str], None],
        clear_estop: Callable[[str], None],
        label: Callable[[str], str],
        *,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self._host = host
        self._label = label
        self._db = db
        self._events = events
        self._require_owner = require_owner
        self._clear_estop = clear_estop
        self._clock = clock
        self._lock = threading.Lock()
        self._since_s: float | None = None

    def link_changed(self, up: bool, link: LinkState) -> None:
        """The link went up or down (debounced by the link watch); log it once."""
        self._events.add(EventKind.LINK_UP if up else EventKind.LINK_DOWN, {"link": link.value})

    def controller_faulted(self, faults: Fault) -> None:
        """The controller latched FAULT. A run logs its own fault when it ends; an idle console
        logs it here, so a fault nobody was driving through is on the record too."""
        if self._host.snapshot().run_id is not None:
            return
        flags = list(fault_flags(faults))
        what = ", ".join(flags) or "no flags"
        self._events.add(
            EventKind.FAULT,
            {"detail": f"controller fault while idle ({what})", "flags": flags, "controller": "FAULT"},
        )

    def fault(self) -> FaultInfo | None:
        """See ``RobotService.fault``; None when the link is connected, the controller is not in
        FAULT or ESTOP and no e-stop is latched."""
        drv = self._host.driver_status()
        snap = self._host.snapshot()
        state = drv.state
        stopped = state in _STOPPED_STATES
        if _link_ok(drv) and not stopped and not snap.estopped:
            with self._lock:
                self._since_s = None
            return None
        now = self._clock()
        with self._lock:
            if self._since_s is None:
                self._since_s = now - _quiet_s(drv)
            since = self._since_s
        return FaultInfo(
            flags=fault_flags(drv.faults) + drv.detail,  # detail: faults with no Fault bit
            link=drv.link.value,
            controller=state.name if state is not None else None,
            estopped=snap.estopped,
            since_s=since,
            message=_message(drv, snap.last_fault),
            clearable=drv.link in _COMMAND_LINKS and (stopped or snap.estopped),
        )

    def clear_fault(self, client: str) -> None:
        """See ``RobotService.clear_fault``. An e-stop is cleared (and recorded) as an e-stop."""
        self._require_owner(client)
        info = self.fault()
        if info is None:
            return
        if not info.clearable:
            raise Busy(
                f"cannot clear the fault: the link is {info.link}; "
                "it recovers by itself when the controller answers again"
            )
        if info.estopped or info.controller == ControllerState.ESTOP.name:
            self._clear_estop(client)
        else:
            try:
                self._host.clear_estop()
            except Exception as exc:
                raise Busy(f"cannot clear the fault: {exc}") from None
            try:
                self._db.add_event(
                    EventKind.FAULT,
                    {
                        "cleared": list(info.flags),
                        "controller": info.controller,
                        "client": self._label(client),
                    },
                )
            except StorageError:
                pass  # the fault is cleared; a failed log write must not say otherwise
        with self._lock:
            self._since_s = None

    def events(self, limit: int = 50) -> Sequence[EventInfo]:
        """See ``RobotService.events``: ``limit`` in 1..500, newest first."""
        if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= MAX_EVENTS:
            raise Rejected(f"limit = {limit!r}: must be an integer in 1..{MAX_EVENTS}")
        rows: list[Event] = []
        for kind in SAFETY_EVENT_KINDS:
            rows.extend(self._db.list_events(limit=limit, kind=kind))
        rows.sort(key=lambda e: (e.t, e.id), reverse=True)
        return [EventInfo(e.id, e.t, e.kind.value, e.run_id, event_text(e)) for e in rows[:limit]]


def _link_ok(drv: DriverStatus) -> bool:
    """Connected, or stale for less than the loop tolerates mid-run (a loaded host misses a few
    telemetry periods now and then; that is no fault to show)."""
    if drv.link is LinkState.CONNECTED:
        return True
    age = drv.telemetry_age_s
    return drv.link is LinkState.STALE and age is not None and age <= LINK_LOSS_S


def _quiet_s(drv: DriverStatus) -> float:
    """How long the link has been quiet (s) when it is stale: the fault began that long ago."""
    if drv.link is LinkState.STALE and drv.telemetry_age_s is not None:
        return max(0.0, drv.telemetry_age_s)
    return 0.0


def _message(drv: DriverStatus, last_fault: str | None) -> str:
    if drv.link is not LinkState.CONNECTED and drv.last_error:
        return f"link {drv.link.value}: {drv.last_error}"
    return last_fault or ""
