"""The Database facade: every repository plus the sample writer, and ``open_database``."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

from omniball.server.storage.errors import Conflict
from omniball.server.storage.repo_misc import MiscRepo
from omniball.server.storage.repo_params import ParamSetRepo
from omniball.server.storage.repo_paths import PathRepo
from omniball.server.storage.repo_runs import RunRepo
from omniball.server.storage.writer import SampleWriter

if TYPE_CHECKING:
    import numpy.typing as npt


class Database(ParamSetRepo, PathRepo, RunRepo, MiscRepo):
    """One SQLite file (WAL, synchronous=NORMAL, foreign keys, busy timeout) at the latest schema.

    Safe to share between threads (see ``omniball.server.storage.db`` for the connection model).
    Sample writes go through the single SampleWriter attached to this object.
    """

    def __init__(self, path: str | Path, *, clock: Callable[[], float] = time.time) -> None:
        self._writer: SampleWriter | None = None
        self._writer_lock = threading.RLock()  # re-entered by SampleWriter.__init__
        self._ncols_hint: dict[int, int] = {}
        super().__init__(path, clock=clock)

    def __enter__(self) -> Database:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _attach_writer(self, writer: SampleWriter) -> None:
        """Called by SampleWriter.__init__; Conflict if an open writer is already attached."""
        self._check_open()
        with self._writer_lock:
            if self._writer is not None and not self._writer.closed:
                raise Conflict("this database already has an open SampleWriter")
            self._writer = writer

    def _run_started(self, run_id: int, ncols: int) -> None:
        # The run's row width is known now: its first rows may come before the run's row is
        # committed (a caller's transaction() around starting the robot), when a read on
        # another connection would not find it yet.
        with self._writer_lock:
            self._ncols_hint[run_id] = ncols

    def _row_width(self, run_id: int) -> int:
        """Columns of a run's sample rows (0 if it was started without sample columns)."""
        with self._writer_lock:
            hint = self._ncols_hint.get(run_id)
        return hint if hint is not None else len(self._sample_columns(run_id))

    def sample_writer(self) -> SampleWriter:
        """The attached writer, started with default settings on first use."""
        with self._writer_lock:
            if self._writer is None or self._writer.closed:
                self._check_open()
                return SampleWriter(self)
            return self._writer

    def append_samples(self, run_id: int, block: npt.ArrayLike) -> None:
        """Queue one row (ncols,) or a block (n, ncols) in the writer (non-blocking)."""
        self.sample_writer().append(run_id, block)

    def flush_samples(self) -> None:
        """Block until every queued sample is committed (no-op without a writer)."""
        with self._writer_lock:
            writer = self._writer
        if writer is not None and not writer.closed:
            writer.flush()

    def close(self) -> None:
        """Commit queued samples, stop the writer, close every connection. Idempotent."""
        with self._writer_lock:
            writer, self._writer = self._writer, None
        try:
            if writer is not None:
                writer.close()
        finally:
            super().close()


def open_database(path: str | Path, *, clock: Callable[[], float] = time.time) -> Database:
    """Open (creating if needed) and migrate the file at ``path``.

    Raises StorageError if the file cannot be opened, WAL cannot be enabled, its schema version is
    newer than this code knows, or a migration fails. ``clock`` gives UNIX seconds for timestamps.
    """
    return Database(path, clock=clock)
