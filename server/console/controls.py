"""Driving the robot directly: the e-stop and its clearing, jogging, and aborting the run in
progress. :class:`Controls` depends on the control host, the database and its event queue,
the control lease, and the runs (a first jog input opens a jog run)."""

from __future__ import annotations

import logging
import math

from omniball.server.console.event_log import EventLog
from omniball.server.console.ownership import Ownership
from omniball.server.console.records import Records
from omniball.server.console.runs import Runs
from omniball.server.control.hosts import ControlHost
from omniball.server.storage import Database, EventKind
from omniball.web.service import Busy, Rejected

_log = logging.getLogger("omniball.service")


class Controls:
    """E-stop, jog and abort of one robot (see module doc). Thread-safe."""

    def __init__(
        self,
        host: ControlHost,
        db: Database,
        events: EventLog,
        lease: Ownership,
        records: Records,
        runs: Runs,
    ) -> None:
        self._host = host
        self._db = db
        self._events = events
        self._lease = lease
        self._records = records
        self._runs = runs

    def abort_run(self, client: str, run_id: int | None = None) -> None:
        """Abort the run in progress; with ``run_id`` only that one (NotFound for no such run,
        Busy when it is not the one in progress). Rejected when no run is in progress."""
        if run_id is not None:
            self._records.run_record(run_id)
            if self._host.snapshot().run_id != run_id:
                raise Busy(f"run {run_id} is not in progress")
        self._lease.require(client)
        if not self._host.abort():
            raise Rejected("no run is in progress")

    def estop(self, client: str) -> None:
        """Stop now, whatever else has failed: the control host first (it zeroes the duty and
        latches the e-stop, and answers within 100 ms; see ProcessHost.estop), then the event,
        queued for the event thread (best effort), so a failing database cannot delay or fail it."""
        try:
            self._host.estop()
        except Exception as exc:
            # ThreadHost: the duty is zeroed before the controller's ESTOP is confirmed, so an
            # unconfirmed ESTOP (a bad link) still leaves the robot stopped; say so in the log.
            _log.error("e-stop: %s", exc)
        self._events.add(EventKind.ESTOP, {"client": self._lease.label(client)})

    def clear_estop(self, client: str) -> None:
        self._lease.require(client)
        try:
            self._host.clear_estop()
        except Exception as exc:
            raise Busy(f"cannot clear the e-stop: {exc}") from None
        self._db.add_event(EventKind.ESTOP_CLEAR, {"client": self._lease.label(client)})

    def jog(self, vx: float, vy: float, wz: float, client: str, *, received_s: float | None = None) -> None:
        """Jog input, each in [-1, 1]; the first non-zero input opens a jog run. ``received_s``:
        when the input reached the server (time.monotonic()); the dead-man counts from it."""
        for name, v in (("vx", vx), ("vy", vy), ("wz", wz)):
            if not (isinstance(v, int | float) and math.isfinite(v) and -1.0 <= v <= 1.0):
                raise Rejected(f"{name} = {v!r}: must be a number in [-1, 1]")
        self._lease.require(client)
        if self._host.jog(vx, vy, wz, received_s):
            return
        if vx == 0 and vy == 0 and wz == 0:
            return
        self._runs.start_jog(client)
        self._host.jog(vx, vy, wz, received_s)

    def jog_release(self, client: str) -> None:
        if self._lease.is_owner(client):
            self._host.jog_release()
