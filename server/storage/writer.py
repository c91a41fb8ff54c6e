"""The single sample writer thread: buffers appended rows, cuts chunks, commits on a timer.

``append`` validates in the caller's thread (so errors reach the caller) and enqueues a private
copy without blocking on I/O. The thread cuts chunks of ``chunk_rows`` rows and commits at the
latest ``flush_interval_s`` after the oldest uncommitted row was appended, writing the partial
tail as its own short chunk, or earlier once ``max_pending_chunks`` full chunks are waiting.
A SIGKILL therefore loses at most the rows of the last interval (WAL keeps every commit).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from server.storage.errors import InvalidRecord, StorageError
from server.storage.repo_runs import ChunkRow
from server.storage.samples import (
    Block,
    Row,
    as_sample_block,
    as_sample_row,
    cut_chunks,
    encode_chunk,
    rows_to_block,
)
from server.storage.validate import require_id

if TYPE_CHECKING:
    import numpy.typing as npt

    from server.storage.database import Database

_log = logging.getLogger(__name__)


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
    """Owns every sample write of one Database; at most one open writer per Database."""

    def __init__(
        self,
        db: Database,
        flush_interval_s: float = 0.5,
        chunk_rows: int = 1000,
        max_pending_chunks: int = 64,
    ) -> None:
        if (
            isinstance(flush_interval_s, bool)
            or not isinstance(flush_interval_s, int | float)
            or not 0.0 < flush_interval_s <= 60.0
        ):
            raise InvalidRecord("flush_interval_s", flush_interval_s, "must be in (0, 60] s")
        for field, value in (("chunk_rows", chunk_rows), ("max_pending_chunks", max_pending_chunks)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InvalidRecord(field, value, "must be an integer >= 1")
        self._db = db
        self.flush_interval_s = float(flush_interval_s)
        self.chunk_rows = chunk_rows
        self.max_pending_chunks = max_pending_chunks
        self._queue: queue.SimpleQueue[_Item | _Flush | _Close] = queue.SimpleQueue()
        self._ncols: dict[int, int] = {}
        self._error: StorageError | None = None
        self._closed = False
        self._close_lock = threading.Lock()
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
        """Block until everything appended before this call is committed."""
        self._raise_pending()
        if self._closed or not self._thread.is_alive():
            raise StorageError("sample writer is closed")
        done = threading.Event()
        self._queue.put(_Flush(done))
        if not done.wait(timeout_s):
            raise StorageError(f"sample writer did not flush within {timeout_s} s")
        self._raise_pending()

    def close(self) -> None:
        """Commit everything queued and stop the thread. Idempotent."""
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
        deadline: float | None = None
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
                if len(ready) >= self.max_pending_chunks:
                    self._commit(ready, next_index)
                # A backlog keeps get() from ever timing out, so check the deadline here too.
                if time.monotonic() < deadline:
                    continue
            # Timer expired, flush or close: commit everything, partial tails included.
            for rid, buf in runs.items():
                ready.extend((rid, c) for c in buf.cut(self.chunk_rows, keep_partial=False))
            runs.clear()
            self._commit(ready, next_index)
            deadline = None
            if isinstance(item, _Flush):
                item.done.set()
            elif isinstance(item, _Close):
                return

    def _commit(self, ready: list[tuple[int, Block]], next_index: dict[int, int]) -> None:
        if not ready:
            return
        try:
            rows: list[ChunkRow] = []
            for rid, chunk in ready:
                if rid not in next_index:
                    next_index[rid] = self._db._next_chunk_index(rid)
                t0, n, data = encode_chunk(chunk)
                rows.append((rid, next_index[rid], t0, n, data))
                next_index[rid] += 1
            self._db._insert_sample_chunks(rows)
        except Exception as exc:  # keep the thread alive; the caller sees it on the next call
            _log.exception("sample commit failed; %d chunks dropped", len(ready))
            next_index.clear()  # re-read from the database after a failed transaction
            self._error = exc if isinstance(exc, StorageError) else StorageError(str(exc))
        finally:
            ready.clear()
