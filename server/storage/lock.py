"""One console per database: an OS file lock (``flock``) on ``<db>.lock`` next to the SQLite file.

``omniball serve`` (and every :class:`omniball.server.console.service.ConsoleService`) takes it
before anything else touches the database, the robot or a port; a second process on the same file is refused
with :class:`DatabaseInUse` and changes nothing. The kernel drops the lock when its process
exits, however it exits (SIGKILL included), so a crashed console never blocks the next one.

Within one process the lock is re-entrant (a count per file): ``serve`` holds it for the whole
process, and the app and the service it builds take it again for their own lifetimes.
"""

from __future__ import annotations

import fcntl
import os
import threading
from pathlib import Path

from omniball.server.storage.errors import StorageError


class DatabaseInUse(StorageError):
    """Another process holds the database's lock (another console runs on the same file)."""


_held: dict[Path, list[int]] = {}  # lock file -> [fd, count]
_held_lock = threading.Lock()


def lock_path(db: str | Path) -> Path:
    """The lock file of database ``db``: ``<db>.lock`` in the same folder."""
    p = Path(db)
    return p.with_name(p.name + ".lock")


class DatabaseLock:
    """The held lock of one database file; ``release()`` once (idempotent)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._released = False

    def release(self) -> None:
        with _held_lock:
            if self._released:
                return
            self._released = True
            entry = _held.get(self.path)
            if entry is None:
                return
            entry[1] -= 1
            if entry[1] == 0:
                del _held[self.path]
                os.close(entry[0])  # closing the descriptor drops the flock


def acquire(db: str | Path) -> DatabaseLock:
    """Take the lock of database ``db`` without waiting.

    Raises DatabaseInUse if another process holds it (the message names its pid), and
    StorageError if the lock file cannot be opened (e.g. the folder does not exist)."""
    path = lock_path(db).resolve()
    with _held_lock:
        entry = _held.get(path)
        if entry is not None:
            entry[1] += 1
            return DatabaseLock(path)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise StorageError(f"cannot open the lock file {str(path)!r}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = _read_holder(fd)
            os.close(fd)
            raise DatabaseInUse(
                f"database {str(db)!r} is in use by another console{holder}; "
                "one console per database: stop that one or use another --db"
            ) from None
        # Only the holder writes, so the file names who holds it for the next one refused.
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        _held[path] = [fd, 1]
        return DatabaseLock(path)


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        return ""
    return f" (pid {text})" if text.isdigit() else ""
