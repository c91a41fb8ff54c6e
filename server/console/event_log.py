"""Bookkeeping off the paths that must not wait: events written on a thread of their own, and the
link watch that turns driver status into link-up/link-down events.

The e-stop, status reads and the thread that carries control results never write to the
database themselves: a locked or failing database would stall them (SQLite's busy timeout is
5 s) or, raising, stop them. :class:`EventLog` queues each event for one writer thread and logs
a write that fails; :class:`LinkWatch` samples the link state at a fixed rate on its own thread
and reports a change once it has lasted ``debounce_s``, so a status read writes nothing and a
flicker (a few stale periods on a loaded host) is not an event.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor

from omniball.drivers.motor_driver import DriverStatus, LinkState
from omniball.drivers.protocol import ControllerState, Fault
from omniball.server.storage import Database, EventKind

_log = logging.getLogger("omniball.events")

#: A link state must last this long (s) to count: the firmware watchdog's period, as the loop's
#: LINK_LOSS_S, so a stale gap the loop tolerates is not logged as a link loss either.
LINK_DEBOUNCE_S = 0.2
LINK_WATCH_PERIOD_S = 0.02


class EventLog:
    """Writes events to ``db`` on one background thread, in order, best effort."""

    def __init__(self, db: Database) -> None:
        self._db = db
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="omniball-events")

    def add(self, kind: EventKind, detail: Mapping[str, object], run_id: int | None = None) -> None:
        """Queue one event; returns at once. A failed write is logged, never raised."""

        def write() -> None:
            try:
                self._db.add_event(kind, dict(detail), run_id=run_id)
            except Exception as exc:
                _log.error("event %s %s not stored: %s", kind.value, dict(detail), exc)

        try:
            self._pool.submit(write)
        except RuntimeError:  # closed: the console is shutting down
            _log.error("event %s %s not stored: the event log is closed", kind.value, dict(detail))

    def flush(self) -> None:
        """Wait until every event queued so far has been written (or has failed)."""
        self._pool.submit(lambda: None).result()

    def close(self) -> None:
        self._pool.shutdown(wait=True)


class LinkWatch:
    """Calls ``on_change(up, link)`` once per debounced change of the link: down when the link
    has not been CONNECTED for ``debounce_s``, up when it has been CONNECTED for ``debounce_s``.
    The first state that lasts ``debounce_s`` is the baseline and is not reported.

    ``on_fault(faults)``, if given, is called once each time the controller enters FAULT (a
    latched state, so not debounced) with the flags it reported; the first observation is
    the baseline."""

    def __init__(
        self,
        status: Callable[[], DriverStatus],
        on_change: Callable[[bool, LinkState], None],
        *,
        debounce_s: float = LINK_DEBOUNCE_S,
        period_s: float = LINK_WATCH_PERIOD_S,
        clock: Callable[[], float] = time.monotonic,
        on_fault: Callable[[Fault], None] | None = None,
    ) -> None:
        self._status = status
        self._on_change = on_change
        self._on_fault = on_fault
        self._faulted: bool | None = None
        self._debounce = debounce_s
        self._period = period_s
        self._clock = clock
        self._up: bool | None = None
        self._pending: tuple[bool, float] | None = None  # (up, since) of a change not yet reported
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="omniball-link-watch", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def observe(self, link: LinkState, now: float) -> None:
        """Feed one observation (the thread does this every ``period_s``)."""
        up = link is LinkState.CONNECTED
        if up == self._up:
            self._pending = None
            return
        if self._pending is None or self._pending[0] != up:
            self._pending = (up, now)
        if now - self._pending[1] >= self._debounce:
            first, self._up, self._pending = self._up is None, up, None
            if not first:  # the state that first lasts is the baseline (start-up), not a change
                self._on_change(up, link)

    def observe_controller(self, state: ControllerState | None, faults: Fault) -> None:
        """Feed one controller state (the thread does this every ``period_s``)."""
        faulted = state is ControllerState.FAULT
        if self._faulted is False and faulted and self._on_fault is not None:
            self._on_fault(faults)
        self._faulted = faulted

    def _run(self) -> None:
        last_error = ""
        while not self._stop.wait(self._period):
            try:
                st = self._status()
                self.observe(st.link, self._clock())
                self.observe_controller(st.state, st.faults)
                last_error = ""
            except Exception as exc:  # e.g. a dead control host: keep watching, log each new error
                if str(exc) != last_error:
                    last_error = str(exc)
                    _log.warning("link watch: %s", exc)
