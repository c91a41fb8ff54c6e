"""The fault and event poll the page runs once for every session (the sessions show its result)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Protocol

from omniball.web.service import EventInfo, FaultInfo, RobotService, ServiceError

#: How many of the newest events the Events tab shows.
EVENTS_SHOWN = 30


class ShowsSafety(Protocol):
    """A session: it shows the current fault and the newest events."""

    def show_fault(self, info: FaultInfo | None, now_s: float) -> None: ...
    def show_events(self, events: Sequence[EventInfo], now_s: float) -> None: ...


class SafetyFeed:
    """Polls ``fault()`` and ``events()`` once for all sessions; sessions get the result."""

    #: Events are polled every this many calls of :meth:`tick` (the page calls it at ~5 Hz).
    EVENTS_EVERY = 5

    def __init__(self, service: RobotService) -> None:
        self.service = service
        self.fault: FaultInfo | None = None
        self.events: tuple[EventInfo, ...] = ()
        self._calls = 0

    def poll_fault(self) -> FaultInfo | None:
        try:
            self.fault = self.service.fault()
        except ServiceError:
            self.fault = None
        return self.fault

    def poll_events(self) -> bool:
        """Re-read the events; True if they changed."""
        try:
            events = tuple(self.service.events(EVENTS_SHOWN))
        except ServiceError:
            return False
        changed = [e.event_id for e in events] != [e.event_id for e in self.events]
        self.events = events
        return changed

    def tick(self, sessions: Sequence[ShowsSafety]) -> None:
        """Show the fault in every session and, about once a second, changed events."""
        now = time.time()
        info = self.poll_fault()
        events_changed = self._calls % self.EVENTS_EVERY == 0 and self.poll_events()
        self._calls += 1
        for s in sessions:
            s.show_fault(info, now)
            if events_changed:
                s.show_events(self.events, now)
