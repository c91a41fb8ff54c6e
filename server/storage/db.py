"""Connections, pragmas and transactions shared by every repository.

Threading model: one *write* connection guarded by a lock carries every write (repository calls
from any thread and the sample writer thread), so in-process writers never race for SQLite's
write lock. Reads borrow a connection from a pool (one per concurrent reader, created on
demand), so FastAPI handlers and viser callbacks read concurrently with the writer under WAL
snapshot isolation. All connections use ``check_same_thread=False``; the lock/pool make that safe.
Transactions are explicit (``isolation_level=None`` plus ``BEGIN IMMEDIATE``/``COMMIT``).
``transaction()`` joins several repository calls of one thread into one transaction (a request
that writes in several steps is all or nothing); inside it each call is a SAVEPOINT, and reads
on that thread use the write connection, so they see the transaction's own writes.
"""

from __future__ import annotations

import queue
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from omniball.server.storage import fileformat
from omniball.server.storage.errors import Conflict, InvalidRecord, NotFound, StorageError
from omniball.server.storage.schema import migrate

BUSY_TIMEOUT_MS = 5000
# Read connections map the file: a 360k x 20 run loads in ~17 ms instead of ~28 ms (no pread
# per page). Address space only; pages come from the OS page cache.
READ_MMAP_BYTES = 1 << 30

# Record kind (as named in NotFound) -> existence query; fixed strings, no SQL built from input.
_EXISTS_SQL = {
    "param_set": "SELECT 1 FROM param_sets WHERE id = ?",
    "geometry": "SELECT 1 FROM geometries WHERE id = ?",
    "path": "SELECT 1 FROM paths WHERE id = ?",
    "run": "SELECT 1 FROM runs WHERE id = ?",
    "calibration_session": "SELECT 1 FROM calibration_sessions WHERE id = ?",
}


def _connect(path: Path, *, mmap_bytes: int = 0) -> sqlite3.Connection:
    try:
        conn = sqlite3.connect(
            path, timeout=BUSY_TIMEOUT_MS / 1000, isolation_level=None, check_same_thread=False
        )
        conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS:d}")
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA synchronous = NORMAL")
        conn.execute(f"PRAGMA mmap_size = {mmap_bytes:d}")
    except sqlite3.Error as exc:
        raise StorageError(f"cannot open database {str(path)!r}: {exc}") from exc
    return conn


class DatabaseCore:
    """Owns the connections of one SQLite file; repositories are mixins on top of this."""

    def __init__(self, path: str | Path, *, clock: Callable[[], float] = time.time) -> None:
        if not isinstance(path, str | Path):
            raise InvalidRecord("path", path, "must be a str or Path")
        text = str(path)
        if text == "" or text == ":memory:" or text.startswith("file:"):
            raise InvalidRecord("path", path, "must be a file path (one file shared by threads)")
        self.path = Path(path)
        self._clock = clock
        self._write_lock = threading.RLock()
        self._tx_depth = 0  # nesting of _write() on the thread that holds _write_lock
        self._tx_thread: int | None = None
        self._pool: queue.SimpleQueue[sqlite3.Connection] = queue.SimpleQueue()
        self._all_lock = threading.Lock()
        self._all: list[sqlite3.Connection] = []
        self._closed = False
        fileformat.check_file(self.path)  # before SQLite writes to a wrong --db
        self._wconn = _connect(self.path)
        self._all.append(self._wconn)
        try:
            fileformat.check_not_foreign(self._wconn, self.path)
            mode = self._wconn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise StorageError(f"{text!r}: journal_mode is {mode!r}, WAL is required")
            migrate(self._wconn)
            fileformat.check_schema(self._wconn, self.path)
        except sqlite3.Error as exc:
            self._close_all()
            raise StorageError(f"cannot open database {text!r}: {exc}") from exc
        except BaseException:
            self._close_all()
            raise

    # -- lifecycle -----------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        """True once ``close()`` has run."""
        return self._closed

    def close(self) -> None:
        """Close every connection. Idempotent; later calls on this object raise StorageError."""
        with self._write_lock:
            self._closed = True
            self._close_all()

    def _close_all(self) -> None:
        with self._all_lock:
            for conn in self._all:
                conn.close()
            self._all.clear()

    def _check_open(self) -> None:
        if self._closed:
            raise StorageError(f"database {str(self.path)!r} is closed")

    def now(self) -> float:
        """The current time in UNIX seconds from the injected clock."""
        return float(self._clock())

    # -- connections ---------------------------------------------------------------------------

    @contextmanager
    def transaction(self) -> Iterator[None]:
        """One write transaction around every repository call made in it on this thread:
        committed when the block ends, rolled back whole when it raises. Other threads' writes
        wait for it (keep it short: no waiting on the robot or the network inside)."""
        with self._write():
            yield

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: commits on success, rolls back on any exception. Nested in
        another (``transaction()``) it is a SAVEPOINT, rolled back alone when it raises.

        ``sqlite3.IntegrityError`` becomes Conflict and other ``sqlite3.Error`` StorageError, so
        callers only ever see the storage hierarchy.
        """
        with self._write_lock:
            self._check_open()
            conn = self._wconn
            nested = self._tx_depth > 0
            try:
                conn.execute("SAVEPOINT nested" if nested else "BEGIN IMMEDIATE")
            except sqlite3.Error as exc:
                raise StorageError(f"cannot begin write transaction: {exc}") from exc
            self._tx_depth += 1
            self._tx_thread = threading.get_ident()
            try:
                yield conn
                conn.execute("RELEASE nested" if nested else "COMMIT")
            except BaseException as exc:
                if conn.in_transaction:
                    conn.execute("ROLLBACK TO nested" if nested else "ROLLBACK")
                    if nested:
                        conn.execute("RELEASE nested")
                if isinstance(exc, sqlite3.IntegrityError):
                    raise Conflict(f"constraint violated: {exc}") from exc
                if isinstance(exc, sqlite3.Error):
                    raise StorageError(f"write failed: {exc}") from exc
                raise
            finally:
                self._tx_depth -= 1
                if self._tx_depth == 0:
                    self._tx_thread = None

    @contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        """A pooled read connection in autocommit mode (each statement sees the latest commit);
        inside this thread's ``transaction()``, the write connection (it sees its own writes)."""
        self._check_open()
        if self._tx_thread == threading.get_ident():
            try:
                yield self._wconn
            except sqlite3.Error as exc:
                raise StorageError(f"read failed: {exc}") from exc
            return
        try:
            conn = self._pool.get_nowait()
        except queue.Empty:
            conn = _connect(self.path, mmap_bytes=READ_MMAP_BYTES)
            with self._all_lock:
                if self._closed:
                    conn.close()
                    raise StorageError(f"database {str(self.path)!r} is closed") from None
                self._all.append(conn)
        try:
            yield conn
        except sqlite3.Error as exc:
            raise StorageError(f"read failed: {exc}") from exc
        finally:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            self._pool.put(conn)

    @staticmethod
    def _require_row(conn: sqlite3.Connection, kind: str, id: int) -> None:
        """Raise NotFound(kind, id) unless the table holding ``kind`` records has this id."""
        row = conn.execute(_EXISTS_SQL[kind], (id,)).fetchone()
        if row is None:
            raise NotFound(kind, id)
