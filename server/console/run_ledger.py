"""The stored end of every run: the control host's callbacks (sample rows, run finished) write
to the database here, and callers wait here for a run to end.

A :class:`RunLedger` depends on the database only, so it exists before the control host that
calls it; :class:`omniball.server.console.runs.Runs` starts runs and waits through it."""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import numpy.typing as npt
from omniball.server.control.status import EndStatus
from omniball.server.lab.metrics import metrics_from_rows, motor_count_of
from omniball.server.storage import Database, EventKind, RunStatus, StorageError, is_busy

_log = logging.getLogger("omniball.service")

#: How long (s) the end of a run is retried while another connection holds the database.
END_RETRY_S = 60.0

END_TO_STATUS = {
    EndStatus.COMPLETED: RunStatus.COMPLETED,
    EndStatus.ABORTED: RunStatus.ABORTED,
    EndStatus.ESTOPPED: RunStatus.ESTOPPED,
    EndStatus.FAULTED: RunStatus.FAULTED,
}
#: How many ended runs' statuses are remembered for waiters.
_REMEMBERED = 1000


class RunLedger:
    """Run ends, stored and told to waiters. Thread-safe: the host calls :meth:`finished` from
    its own thread while handlers wait in :meth:`wait`."""

    def __init__(self, db: Database) -> None:
        self._db = db
        self._ended = threading.Condition()
        self._end_status: dict[int, RunStatus] = {}
        self._end_reason: dict[int, str | None] = {}
        self._last_run_id: int | None = None

    # -- the control host's callbacks ----------------------------------------------------------

    def rows(self, run_id: int, block: npt.NDArray[np.float64]) -> None:
        """A block of sample rows of run ``run_id``."""
        self._db.append_samples(run_id, block)

    def finished(self, run_id: int, status: EndStatus, metrics: dict[str, float], reason: str | None) -> None:
        """Run ``run_id`` ended: store its end (best effort) and wake its waiters either way."""
        clean = {k: v for k, v in metrics.items() if math.isfinite(v)}
        try:
            self._store_end(run_id, status, clean, reason)
        except Exception as exc:
            # Bookkeeping only: the robot has stopped either way. Waiters are still told below.
            _log.error("run %d ended %s but its record was not updated: %s", run_id, status.value, exc)
        finally:
            with self._ended:
                self._last_run_id = run_id
                self._end_status[run_id] = END_TO_STATUS[status]
                self._end_reason[run_id] = reason
                if len(self._end_status) > _REMEMBERED:
                    oldest = min(self._end_status)
                    del self._end_status[oldest], self._end_reason[oldest]
                self._ended.notify_all()

    # -- waiting -------------------------------------------------------------------------------

    @property
    def last_run_id(self) -> int | None:
        """The run that ended last in this process (None before the first)."""
        with self._ended:
            return self._last_run_id

    def end_reason(self, run_id: int) -> str | None:
        """Why run ``run_id`` ended faulted or e-stopped (None otherwise, or not ended here)."""
        with self._ended:
            return self._end_reason.get(run_id)

    def wait(self, run_id: int, timeout_s: float) -> RunStatus | None:
        """Block until run ``run_id`` has ended and its samples are stored; its status, or
        None on timeout."""
        with self._ended:
            self._ended.wait_for(lambda: run_id in self._end_status, timeout=timeout_s)
            status = self._end_status.get(run_id)
        if status is not None:
            self._db.flush_samples()
        return status

    # -- storing -------------------------------------------------------------------------------

    def recover_interrupted(self) -> None:
        """Close the runs a console that is gone left ``running``. Only under the database lock:
        a run still ``running`` then belongs to a console that is gone, never to one that is
        live. Its end is its last stored sample and its metrics come from the stored samples."""
        for rid in self._db.mark_interrupted_runs():
            metrics = self._stored_metrics(rid)
            with self._db.transaction():
                self._db.add_run_metrics(rid, metrics)
                self._db.add_event(EventKind.RUN, {"status": "interrupted"}, run_id=rid)
            self._db.compact_samples(rid)  # its short chunks, one per commit, become full ones

    def _store_end(
        self, run_id: int, status: EndStatus, metrics: dict[str, float], reason: str | None
    ) -> None:
        """The run's end and its events, one transaction, retried with back-off while another
        connection holds the file (up to END_RETRY_S), so a lock does not leave it running.
        Its samples are stored first (or their gaps recorded): a run that has ended has all
        its samples, and ``completed_with_gaps`` is known when it ends."""
        db = self._db
        give_up, delay = time.monotonic() + END_RETRY_S, 0.05
        try:
            db.sample_writer().flush(timeout_s=END_RETRY_S)
        except StorageError as exc:  # a failed commit (its rows are a gap) or a lock that stays
            _log.error("run %d ended %s; its samples: %s", run_id, status.value, exc)
        while True:
            try:
                with db.transaction():
                    db.finish_run(run_id, END_TO_STATUS[status], metrics)
                    db.add_event(EventKind.RUN, {"status": status.value, "reason": reason}, run_id=run_id)
                    if status is EndStatus.FAULTED:
                        db.add_event(EventKind.FAULT, {"detail": reason}, run_id=run_id)
                break
            except StorageError as exc:
                if not is_busy(exc) or time.monotonic() + delay > give_up:
                    raise
                _log.warning("run %d ended %s; storing it: %s; retrying", run_id, status.value, exc)
                time.sleep(delay)
                delay = min(2 * delay, 1.0)
        try:  # best effort: the samples are stored either way, only their chunking changes
            db.compact_samples(run_id)
        except StorageError as exc:
            _log.warning("run %d: its sample chunks were not compacted: %s", run_id, exc)

    def _stored_metrics(self, run_id: int) -> dict[str, float]:
        """The end-of-run metrics of a run from its stored samples (an interrupted run)."""
        run, table = self._db.get_run(run_id), self._db.load_samples(run_id)
        planned = run.meta.get("planned_duration_s")
        planned_s = float(planned) if isinstance(planned, int | float) else None
        metrics = metrics_from_rows(table.data, motor_count_of(table.columns), None, planned_s)
        return {k: v for k, v in metrics.items() if math.isfinite(v)}
