"""The single sample writer thread: buffers appended rows, cuts chunks, commits on a timer.

``append`` validates in the caller's thread (so errors reach the caller) and enqueues a private
copy without blocking on I/O. The thread cuts chunks of ``chunk_rows`` rows and commits at the
latest ``flush_interval_s`` after the oldest uncommitted row was appended, writing the partial
tail as its own short chunk, or earlier once ``max_pending_chunks`` full chunks are waiting.
A SIGKILL therefore loses at most the rows of the last interval (WAL keeps every commit).

No silent loss: while the file is locked by another connection (``SQLITE_BUSY`` after the
busy timeout) the rows stay in memory and the commit is retried with back-off (50 ms doubling
to 1 s), so a lock of seconds loses nothing. Only when the rows held exceed
``max_buffer_bytes`` are the oldest dropped; any dropped rows (also on a failure that is not a
lock) are recorded as a gap of their run (``sample_gaps``: from t, to t, rows, with a ``run``
event), committed with the next successful write, and a completed run with gaps ends as
``completed_with_gaps``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from omniball.server.storage.errors import InvalidRecord, StorageError
from omniball.server.storage.records import SampleGap
from omniball.server.storage.repo_runs import ChunkRow
from omniball.server.storage.samples import (
    Block,
    Row,
    as_sample_block,
    as_sample_row,
    cut_chunks,
    encode_chunk,
    rows_to_block,
)
from omniball.server.storage.validate import require_id

if TYPE_CHECKING:
    import numpy.typing as npt

_log = logging.getLogger(__name__)


class ChunkStore(Protocol):
    """What a :class:`SampleWriter` needs of its database (``Database`` is one).

    Named here, not imported, so the writer does not depend on the database that owns it.
    """

    def _attach_writer(self, writer: SampleWriter) -> None: ...
    def _row_width(self, run_id: int) -> int: ...
    def _next_chunk_index(self, run_id: int) -> int: ...
    def _insert_sample_chunks(self, rows: Sequence[ChunkRow], gaps: Sequence[SampleGap] = ()) -> None: ...

#: Rows held while the database cannot be written (s of a 100 Hz run of 23 columns: ~6 h).
DEFAULT_BUFFER_BYTES = 64 * 1024 * 1024
#: The commit interval (s): a SIGKILL of the server loses at most the rows appended in the
#: last one (and the control process's 20 ms batch in flight). 0.25 s keeps commits cheap
#: (4 a second, no fsync with WAL + synchronous=NORMAL); a short run's tail is its own chunk.
FLUSH_INTERVAL_S = 0.25
_RETRY_FIRST_S = 0.05
_RETRY_MAX_S = 1.0
#: On close, retry a locked database this long before the rows are dropped as gaps.
CLOSE_RETRY_S = 10.0
_SQLITE_BUSY, _SQLITE_LOCKED = 5, 6


def is_busy(exc: BaseException) -> bool:
    """True if ``exc`` (or its cause) is SQLite's BUSY or LOCKED: another connection holds the
    file, so waiting helps."""
    cause = exc.__cause__ if isinstance(exc, StorageError) else exc
    code = getattr(cause, "sqlite_errorcode", None)
    return isinstance(code, int) and code & 0xFF in (_SQLITE_BUSY, _SQLITE_LOCKED)


# Queued data: (run_id, one fast-path row or a block, time.monotonic() of the append). A plain
# tuple, because building a dataclass per appended row costs as much as the rest of append().
_Item = tuple[int, Row | Block, float]


@dataclass(frozen=True, slots=True)
class _Flush:
    done: threading.Event


@dataclass(frozen=True, slots=True)
class _Close:
    pass


class _RunBuffer:
    """Rows of one run not yet cut into chunks, in append order."""

    __slots__ = ("count", "parts", "rows")

    def __init__(self) -> None:
        self.parts: list[Block] = []
        self.rows: list[Row] = []  # fast-path rows after the last block in ``parts``
        self.count = 0

    def add(self, payload: Row | Block) -> None:
        if isinstance(payload, tuple):
            self.rows.append(payload)
            self.count += 1
            return
        self._stack_rows()
        self.parts.append(payload)
        self.count += int(payload.shape[0])

    def cut(self, chunk_rows: int, *, keep_partial: bool) -> list[Block]:
        self._stack_rows()
        chunks = cut_chunks(self.parts, chunk_rows, keep_partial=keep_partial)
        self.count = sum(int(p.shape[0]) for p in self.parts)
        return chunks

    def _stack_rows(self) -> None:
        if self.rows:
            self.parts.append(rows_to_block(self.rows))
            self.rows = []


class SampleWriter:
    """Owns every sample write of one Database; at most one open writer per Database.

    ``max_buffer_bytes`` (settable while running) bounds the rows held while commits fail.
    """

    def __init__(
        self,
        db: ChunkStore,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        chunk_rows: int = 1000,
        max_pending_chunks: int = 64,
        max_buffer_bytes: int = DEFAULT_BUFFER_BYTES,
    ) -> None:
        if (
            isinstance(flush_interval_s, bool)
            or not isinstance(flush_interval_s, int | float)
            or not 0.0 < flush_interval_s <= 60.0
        ):
            raise InvalidRecord("flush_interval_s", flush_interval_s, "must be in (0, 60] s")
        for field, value in (
            ("chunk_rows", chunk_rows),
            ("max_pending_chunks", max_pending_chunks),
            ("max_buffer_bytes", max_buffer_bytes),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InvalidRecord(field, value, "must be an integer >= 1")
        self._db = db
        self.flush_interval_s = float(flush_interval_s)
        self.chunk_rows = chunk_rows
        self.max_pending_chunks = max_pending_chunks
        self.max_buffer_bytes = max_buffer_bytes
        self._queue: queue.SimpleQueue[_Item | _Flush | _Close] = queue.SimpleQueue()
        self._ncols: dict[int, int] = {}
        self._error: StorageError | None = None
        self._closed = False
        self._close_lock = threading.Lock()
        self._gaps: dict[int, SampleGap] = {}  # dropped rows per run, not yet stored
        self._failing_since: float | None = None
        db._attach_writer(self)
        self._thread = threading.Thread(target=self._loop, name="omniball-sample-writer", daemon=True)
        self._thread.start()

    @property
    def closed(self) -> bool:
        """True once ``close()`` has been called."""
        return self._closed

    # -- caller side ---------------------------------------------------------------------------

    def append(self, run_id: int, rows: npt.ArrayLike) -> None:
        """Queue one row (ncols,) or a block (n, ncols) for ``run_id``; returns without I/O.

        Raises InvalidRecord (shape, dtype, non-finite time column), NotFound (run), StorageError (writer
        closed or an earlier commit failed).
        """
        self._raise_pending()
        if self._closed:
            raise StorageError("sample writer is closed")
        run_id = require_id("run_id", run_id)
        ncols = self._ncols.get(run_id)
        if ncols is None:
            ncols = self._db._row_width(run_id)
            if ncols == 0:
                raise InvalidRecord("run_id", run_id, "run was started without sample_columns")
            self._ncols[run_id] = ncols
        row = as_sample_row(rows, ncols)
        payload = as_sample_block("rows", rows, ncols) if row is None else row
        self._queue.put((run_id, payload, time.monotonic()))

    def flush(self, timeout_s: float | None = None) -> None:
        """Block until everything appended before this call is committed (or, the database
        staying locked beyond the memory budget, recorded as a gap)."""
        self._raise_pending()
        if self._closed or not self._thread.is_alive():
            raise StorageError("sample writer is closed")
        done = threading.Event()
        self._queue.put(_Flush(done))
        if not done.wait(timeout_s):
            raise StorageError(f"sample writer did not flush within {timeout_s} s")
        self._raise_pending()

    def close(self) -> None:
        """Commit everything queued and stop the thread. Idempotent. A database locked for
        longer than ``CLOSE_RETRY_S`` loses the rows still held (recorded as gaps if it can)."""
        with self._close_lock:
            if not self._closed:
                self._closed = True
                self._queue.put(_Close())
                self._thread.join()
        self._raise_pending()

    def _raise_pending(self) -> None:
        error, self._error = self._error, None
        if error is not None:
            raise StorageError(f"an earlier sample commit failed: {error}") from error

    # -- writer thread -------------------------------------------------------------------------

    def _loop(self) -> None:
        runs: dict[int, _RunBuffer] = {}
        ready: list[tuple[int, Block]] = []  # cut chunks awaiting commit
        next_index: dict[int, int] = {}
        waiters: list[threading.Event] = []
        deadline: float | None = None
        backoff = 0.0  # > 0 while commits fail on a locked file
        close_by: float | None = None
        while True:
            timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if isinstance(item, tuple):
                rid, payload, enqueued_at = item
                buf = runs.get(rid)
                if buf is None:
                    buf = runs[rid] = _RunBuffer()
                buf.add(payload)
                if deadline is None:
                    # Under a backlog enqueued_at is old; the floor keeps commits >= 1/10
                    # interval apart instead of one commit per queued item.
                    floor = time.monotonic() + self.flush_interval_s / 10
                    deadline = max(enqueued_at + self.flush_interval_s, floor)
                if buf.count >= self.chunk_rows:
                    ready.extend((rid, c) for c in buf.cut(self.chunk_rows, keep_partial=True))
                full = len(ready) >= self.max_pending_chunks
                if full and not backoff and not self._commit(ready, next_index):
                    backoff, deadline = _RETRY_FIRST_S, time.monotonic() + _RETRY_FIRST_S
                # A backlog keeps get() from ever timing out, so check the deadline here too.
                if time.monotonic() < deadline:
                    continue
            elif isinstance(item, _Flush):
                waiters.append(item.done)
            elif isinstance(item, _Close):
                close_by = time.monotonic() + CLOSE_RETRY_S
            # While retrying, a flush or close waits for the next attempt.
            if backoff and item is not None and time.monotonic() < (deadline or 0.0):
                continue
            # Timer expired, flush or close: commit everything, partial tails included.
            for rid, buf in runs.items():
                ready.extend((rid, c) for c in buf.cut(self.chunk_rows, keep_partial=False))
            runs.clear()
            self._hold_within_budget(ready)
            if close_by is not None and time.monotonic() >= close_by:
                self._drop(ready, "the database stayed locked while closing")
            if self._commit(ready, next_index):
                backoff, deadline = 0.0, None
                for done in waiters:
                    done.set()
                waiters.clear()
                if close_by is not None:
                    return
            elif close_by is not None and time.monotonic() >= close_by:
                _log.error("sample writer closed with the database locked; gaps not stored: %s", self._gaps)
                for done in waiters:
                    done.set()
                return
            else:
                backoff = min(max(2 * backoff, _RETRY_FIRST_S), _RETRY_MAX_S)
                deadline = time.monotonic() + backoff

    def _hold_within_budget(self, ready: list[tuple[int, Block]]) -> None:
        """Drop the oldest rows (recorded as gaps) while more than the budget is held; the
        chunk at the boundary keeps its newest rows."""
        excess = sum(c.nbytes for _, c in ready) - self.max_buffer_bytes
        dropped: list[tuple[int, Block]] = []
        while excess > 0 and ready:
            rid, chunk = ready[0]
            row_bytes = chunk.nbytes // chunk.shape[0]
            n = min(int(chunk.shape[0]), -(-excess // row_bytes))
            dropped.append((rid, chunk[:n]))
            if n == chunk.shape[0]:
                del ready[0]
            else:
                ready[0] = (rid, chunk[n:])
            excess -= n * row_bytes
        self._drop(dropped, f"more than max_buffer_bytes = {self.max_buffer_bytes} held")

    def _drop(self, chunks: list[tuple[int, Block]], why: str) -> None:
        """Forget ``chunks`` (emptied) and add their rows to their runs' pending gaps."""
        if not chunks:
            return
        for rid, chunk in chunks:
            t0, t1, n = float(chunk[0, 0]), float(chunk[-1, 0]), int(chunk.shape[0])
            gap = self._gaps.get(rid)
            if gap is None:
                self._gaps[rid] = SampleGap(rid, t0, t1, n)
            else:  # contiguous: nothing of this run was stored since the gap began
                self._gaps[rid] = SampleGap(rid, min(gap.from_t_s, t0), max(gap.to_t_s, t1), gap.rows + n)
        _log.error(
            "sample rows dropped (%s): %s",
            why,
            ", ".join(f"run {rid}: {c.shape[0]} rows from t = {c[0, 0]:.3f} s" for rid, c in chunks),
        )
        chunks.clear()

    def _commit(self, ready: list[tuple[int, Block]], next_index: dict[int, int]) -> bool:
        """Commit ``ready`` (emptied) and the pending gaps in one transaction. False: the
        file is locked, ``ready`` is kept for a retry. Any other failure drops the rows (as a
        gap) and reaches the caller on its next call."""
        if not ready and not self._gaps:
            return True
        try:
            rows: list[ChunkRow] = []
            for rid, chunk in ready:
                if rid not in next_index:
                    next_index[rid] = self._db._next_chunk_index(rid)
                t0, n, data = encode_chunk(chunk)
                rows.append((rid, next_index[rid], t0, n, data))
                next_index[rid] += 1
            self._db._insert_sample_chunks(rows, list(self._gaps.values()))
        except Exception as exc:
            next_index.clear()  # re-read from the database after a failed transaction
            if is_busy(exc):
                if self._failing_since is None:
                    self._failing_since = time.monotonic()
                    _log.warning("sample commit: %s; holding %d chunks and retrying", exc, len(ready))
                return False
            _log.exception("sample commit failed; %d chunks dropped", len(ready))
            self._error = exc if isinstance(exc, StorageError) else StorageError(str(exc))
            self._drop(ready, f"commit failed: {exc}")
            return True
        if self._failing_since is not None:
            _log.warning(
                "sample commit succeeded after %.2f s of a locked database",
                time.monotonic() - self._failing_since,
            )
            self._failing_since = None
        self._gaps.clear()
        ready.clear()
        return True
