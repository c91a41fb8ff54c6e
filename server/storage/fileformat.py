"""Is this file an omniball database we may write? Checked when a database is opened, before
SQLite writes a byte to it, so a wrong ``--db`` is refused with the rule it breaks instead of
failing later (or, for another application's SQLite file, being converted to ours).

- :func:`check_file` (before connecting): a directory, a file that is not SQLite (its first 16
  bytes are not ``SQLite format 3``), a truncated file (shorter than its header says), a file
  we cannot open for writing (read-only).
- :func:`check_not_foreign` (connected, before WAL mode and migrations): a SQLite file with
  tables but no omniball schema version is another application's.
- :func:`check_schema` (after migrations): the tables and their columns are the ones this
  code's migrations create.
"""

from __future__ import annotations

import errno
import functools
import os
import sqlite3
import stat
from pathlib import Path

from omniball.server.storage.errors import StorageError
from omniball.server.storage.schema import LATEST_VERSION, migrate, user_version

_MAGIC = b"SQLite format 3\x00"
_HEADER_BYTES = 100


class BadDatabaseFile(StorageError):
    """The file cannot be used as the console's database. ``rule`` says why, without the path
    (callers name the setting: ``--db = 'x.db': <rule>``)."""

    def __init__(self, path: str | Path, rule: str) -> None:
        self.path = str(path)
        self.rule = rule
        super().__init__(f"database {self.path!r}: {rule}")


def check_file(path: Path) -> None:
    """Refuse a file SQLite would fail on, or would only fail on later. A missing or empty
    file is fine: it becomes a new database."""
    try:
        st = path.stat()
    except FileNotFoundError:
        if not path.parent.is_dir():
            folder = str(path.parent)
            raise BadDatabaseFile(path, f"cannot open: its folder {folder!r} does not exist") from None
        return
    except OSError as exc:
        raise BadDatabaseFile(path, f"cannot inspect: {exc.strerror}") from None
    if stat.S_ISDIR(st.st_mode):
        raise BadDatabaseFile(path, "is a directory, not an SQLite file")
    if not stat.S_ISREG(st.st_mode):
        raise BadDatabaseFile(path, "is not a regular file (a device, pipe or socket)")
    try:
        # O_RDWR, as SQLite opens it: refused on a read-only file, mount or immutable file.
        fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise BadDatabaseFile(
                path, f"is read-only ({exc.strerror}); the console writes its runs to it"
            ) from None
        raise BadDatabaseFile(path, f"cannot open: {exc.strerror}") from None
    try:
        header = os.pread(fd, _HEADER_BYTES, 0)
    finally:
        os.close(fd)
    if st.st_size == 0:
        return
    if len(header) < _HEADER_BYTES or header[:16] != _MAGIC:
        raise BadDatabaseFile(path, "not an SQLite database (it does not start with 'SQLite format 3')")
    _check_length(path, header, st.st_size)


def _check_length(path: Path, header: bytes, size: int) -> None:
    """A file shorter than the page count in its header is truncated. The count is valid
    only when its change counter matches (header offsets 24 and 92). A non-empty WAL file may
    hold the missing pages (a checkpoint that did not finish), so then SQLite decides."""
    page_size = int.from_bytes(header[16:18], "big")
    page_size = 65536 if page_size == 1 else page_size
    pages = int.from_bytes(header[28:32], "big")
    valid = header[24:28] == header[92:96] and pages > 0
    if not valid or page_size < 512:
        return
    wal = path.with_name(path.name + "-wal")
    if wal.exists() and wal.stat().st_size > 0:
        return
    if size < pages * page_size:
        raise BadDatabaseFile(
            path,
            f"truncated: its header says {pages} pages of {page_size} bytes "
            f"({pages * page_size} bytes), the file has {size} bytes",
        )


def check_not_foreign(conn: sqlite3.Connection, path: Path) -> None:
    """Refuse another application's SQLite file: schema version 0 (none of our migrations
    applied) yet it holds tables."""
    try:
        if user_version(conn) != 0:
            return
        names = [r[0] for r in conn.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name"
        )]  # fmt: skip
    except sqlite3.DatabaseError as exc:
        raise BadDatabaseFile(path, f"not a usable SQLite database ({exc})") from None
    if names:
        shown = ", ".join(names[:5]) + (", …" if len(names) > 5 else "")
        raise BadDatabaseFile(
            path,
            f"not an omniball database: it holds tables ({shown}) but no omniball schema version; "
            "use another file",
        )


@functools.cache
def _expected_columns() -> dict[str, tuple[str, ...]]:
    """Table -> column names, as this code's migrations create them (in memory, once)."""
    conn = sqlite3.connect(":memory:", isolation_level=None)
    try:
        migrate(conn)
        return _columns(conn)
    finally:
        conn.close()


def _columns(conn: sqlite3.Connection) -> dict[str, tuple[str, ...]]:
    tables = [r[0] for r in conn.execute(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%'"
    )]  # fmt: skip
    return {t: tuple(r[1] for r in conn.execute(f'PRAGMA table_info("{t}")')) for t in tables}


def check_schema(conn: sqlite3.Connection, path: Path) -> None:
    """After migrating: every table of schema version ``LATEST_VERSION`` is there with its
    columns (extra tables are allowed)."""
    try:
        found = _columns(conn)
    except sqlite3.DatabaseError as exc:
        raise BadDatabaseFile(path, f"cannot read its schema ({exc})") from None
    for table, columns in _expected_columns().items():
        have = found.get(table)
        if have is None:
            raise BadDatabaseFile(
                path, f"wrong schema: table {table!r} of schema version {LATEST_VERSION} is missing"
            )
        missing = [c for c in columns if c not in have]
        if missing:
            raise BadDatabaseFile(
                path,
                f"wrong schema: table {table!r} lacks columns {missing} of schema version {LATEST_VERSION}",
            )
