"""Versioned schema: an ordered list of forward migrations keyed by ``PRAGMA user_version``.

Version k means migrations[0..k-1] have been applied; 0 is an empty file. Each step runs in its
own ``BEGIN IMMEDIATE`` transaction together with the ``user_version`` bump, so a crash leaves the
file at the previous version, never half-migrated. Never edit a released step: append a new one.
"""

from __future__ import annotations

import sqlite3
from dataclasses import dataclass

from omniball.server.storage.errors import StorageError


@dataclass(frozen=True, slots=True)
class Migration:
    """One forward step from ``version - 1`` to ``version``."""

    version: int
    description: str
    statements: tuple[str, ...]
    #: A table rebuild (SQLite cannot alter a CHECK): runs with foreign keys off, so dropping
    #: the old table cascades nothing; ``foreign_key_check`` still runs before the commit.
    rebuild: bool = False


_V1_CORE = Migration(
    1,
    "core tables: param sets, geometries, paths, calibration sessions, runs, sample chunks",
    (
        """CREATE TABLE calibration_sessions (
            id INTEGER PRIMARY KEY,
            created_at REAL NOT NULL,
            status TEXT NOT NULL
                CHECK (status IN ('running', 'completed', 'aborted', 'failed')),
            config_json TEXT NOT NULL,
            result_param_set_id INTEGER REFERENCES param_sets (id),
            report_json TEXT NOT NULL DEFAULT '{}'
        )""",
        """CREATE TABLE param_sets (
            id INTEGER PRIMARY KEY,
            name TEXT NOT NULL,
            params_json TEXT NOT NULL,
            provenance TEXT NOT NULL
                CHECK (provenance IN ('manual', 'imported', 'calibration', 'factory')),
            calibration_id INTEGER REFERENCES calibration_sessions (id),
            parent_id INTEGER REFERENCES param_sets (id),
            created_at REAL NOT NULL,
            active INTEGER NOT NULL DEFAULT 0 CHECK (active IN (0, 1))
        )""",
        # Versions are immutable: only the ``active`` flag may ever change.
        """CREATE TRIGGER param_sets_immutable
            BEFORE UPDATE OF id, name, params_json, provenance, calibration_id, parent_id,
                created_at ON param_sets
            BEGIN SELECT RAISE(ABORT, 'param sets are immutable'); END""",
        """CREATE TABLE geometries (
            id INTEGER PRIMARY KEY,
            name TEXT NOT NULL,
            geometry_json TEXT NOT NULL,
            created_at REAL NOT NULL
        )""",
        """CREATE TABLE paths (
            id INTEGER PRIMARY KEY,
            created_at REAL NOT NULL,
            deleted INTEGER NOT NULL DEFAULT 0 CHECK (deleted IN (0, 1))
        )""",
        """CREATE TABLE path_versions (
            path_id INTEGER NOT NULL REFERENCES paths (id),
            version INTEGER NOT NULL CHECK (version >= 1),
            name TEXT NOT NULL,
            waypoints_json TEXT NOT NULL,
            created_at REAL NOT NULL,
            PRIMARY KEY (path_id, version)
        )""",
        """CREATE TABLE runs (
            id INTEGER PRIMARY KEY,
            kind TEXT NOT NULL CHECK (kind IN ('plan', 'jog', 'calibration', 'experiment')),
            path_id INTEGER REFERENCES paths (id),
            path_version INTEGER,
            param_set_id INTEGER REFERENCES param_sets (id),
            geometry_id INTEGER REFERENCES geometries (id),
            started_at REAL NOT NULL,
            ended_at REAL,
            status TEXT NOT NULL CHECK (status IN
                ('running', 'completed', 'aborted', 'estopped', 'faulted', 'interrupted')),
            metrics_json TEXT NOT NULL DEFAULT '{}',
            meta_json TEXT NOT NULL DEFAULT '{}',
            sample_columns_json TEXT NOT NULL DEFAULT '[]',
            FOREIGN KEY (path_id, path_version) REFERENCES path_versions (path_id, version)
        )""",
        "CREATE INDEX runs_started ON runs (started_at)",
        """CREATE TABLE samples (
            run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
            chunk_index INTEGER NOT NULL CHECK (chunk_index >= 0),
            t0 REAL NOT NULL,
            n INTEGER NOT NULL CHECK (n > 0),
            data BLOB NOT NULL,
            PRIMARY KEY (run_id, chunk_index)
        )""",
    ),
)

_V2_RUN_CALIBRATION = Migration(
    2,
    "runs.calibration_session_id links a calibration run to its session",
    (
        """ALTER TABLE runs ADD COLUMN calibration_session_id INTEGER
            REFERENCES calibration_sessions (id)""",
        "CREATE INDEX runs_calibration ON runs (calibration_session_id)",
    ),
)

_V3_EVENTS_INVARIANTS = Migration(
    3,
    "event log; database-enforced single running run and single active param set",
    (
        """CREATE TABLE events (
            id INTEGER PRIMARY KEY,
            t REAL NOT NULL,
            kind TEXT NOT NULL CHECK (kind IN ('estop', 'estop_clear', 'fault', 'link_up',
                'link_down', 'ownership', 'run')),
            run_id INTEGER REFERENCES runs (id) ON DELETE SET NULL,
            detail_json TEXT NOT NULL DEFAULT '{}'
        )""",
        "CREATE INDEX events_t ON events (t)",
        # Older files were kept consistent by code only; repair before adding the constraints.
        """UPDATE runs SET status = 'interrupted' WHERE status = 'running'
            AND id <> (SELECT MAX(id) FROM runs WHERE status = 'running')""",
        """UPDATE param_sets SET active = 0 WHERE active = 1
            AND id <> (SELECT MAX(id) FROM param_sets WHERE active = 1)""",
        "CREATE UNIQUE INDEX runs_one_running ON runs (status) WHERE status = 'running'",
        "CREATE UNIQUE INDEX param_sets_one_active ON param_sets (active) WHERE active = 1",
    ),
)

_V4_SAMPLE_GAPS = Migration(
    4,
    "sample gaps (rows the writer could not store) and run status completed_with_gaps",
    (
        """CREATE TABLE runs_v4 (
            id INTEGER PRIMARY KEY,
            kind TEXT NOT NULL CHECK (kind IN ('plan', 'jog', 'calibration', 'experiment')),
            path_id INTEGER REFERENCES paths (id),
            path_version INTEGER,
            param_set_id INTEGER REFERENCES param_sets (id),
            geometry_id INTEGER REFERENCES geometries (id),
            started_at REAL NOT NULL,
            ended_at REAL,
            status TEXT NOT NULL CHECK (status IN ('running', 'completed', 'completed_with_gaps',
                'aborted', 'estopped', 'faulted', 'interrupted')),
            metrics_json TEXT NOT NULL DEFAULT '{}',
            meta_json TEXT NOT NULL DEFAULT '{}',
            sample_columns_json TEXT NOT NULL DEFAULT '[]',
            calibration_session_id INTEGER REFERENCES calibration_sessions (id),
            FOREIGN KEY (path_id, path_version) REFERENCES path_versions (path_id, version)
        )""",
        """INSERT INTO runs_v4 SELECT id, kind, path_id, path_version, param_set_id, geometry_id,
            started_at, ended_at, status, metrics_json, meta_json, sample_columns_json,
            calibration_session_id FROM runs""",
        "DROP TABLE runs",
        "ALTER TABLE runs_v4 RENAME TO runs",
        "CREATE INDEX runs_started ON runs (started_at)",
        "CREATE INDEX runs_calibration ON runs (calibration_session_id)",
        "CREATE UNIQUE INDEX runs_one_running ON runs (status) WHERE status = 'running'",
        # One row per span of sample rows the writer dropped (t in the run's time axis, s).
        """CREATE TABLE sample_gaps (
            run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
            from_t_s REAL NOT NULL,
            to_t_s REAL NOT NULL CHECK (to_t_s >= from_t_s),
            rows INTEGER NOT NULL CHECK (rows > 0),
            recorded_at REAL NOT NULL
        )""",
        "CREATE INDEX sample_gaps_run ON sample_gaps (run_id)",
    ),
    rebuild=True,
)

MIGRATIONS: tuple[Migration, ...] = (
    _V1_CORE,
    _V2_RUN_CALIBRATION,
    _V3_EVENTS_INVARIANTS,
    _V4_SAMPLE_GAPS,
)
LATEST_VERSION = len(MIGRATIONS)


def user_version(conn: sqlite3.Connection) -> int:
    """The schema version stored in the file header."""
    row = conn.execute("PRAGMA user_version").fetchone()
    return int(row[0])


def migrate(conn: sqlite3.Connection, target: int = LATEST_VERSION) -> list[int]:
    """Apply the pending migrations up to ``target``, one transaction per step.

    ``conn`` must be in autocommit mode (``isolation_level=None``). Returns the versions applied.
    Raises StorageError if the file is newer than ``target`` allows or a step fails (that step is
    rolled back; earlier steps stay committed).
    """
    if not 0 <= target <= LATEST_VERSION:
        raise StorageError(f"migration target {target} outside 0..{LATEST_VERSION}")
    found = user_version(conn)
    if found > LATEST_VERSION:
        raise StorageError(
            f"database schema version {found} is newer than this code supports "
            f"({LATEST_VERSION}); upgrade omniball or open another file"
        )
    applied: list[int] = []
    fk = int(conn.execute("PRAGMA foreign_keys").fetchone()[0])
    for step in MIGRATIONS[:target]:
        if step.rebuild:
            conn.execute("PRAGMA foreign_keys = OFF")  # a no-op inside a transaction: before BEGIN
        try:
            if _apply(conn, step):
                applied.append(step.version)
        finally:
            if step.rebuild:
                conn.execute(f"PRAGMA foreign_keys = {fk:d}")
    return applied


def _apply(conn: sqlite3.Connection, step: Migration) -> bool:
    """Apply one step in its own transaction; False if the file already had it."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        # Re-read inside the write lock: another process may have migrated meanwhile.
        if user_version(conn) >= step.version:
            conn.execute("COMMIT")
            return False
        for sql in step.statements:
            conn.execute(sql)
        broken = conn.execute("PRAGMA foreign_key_check").fetchall()
        if broken:
            raise StorageError(f"migration {step.version} leaves dangling references {broken}")
        conn.execute(f"PRAGMA user_version = {step.version:d}")
        conn.execute("COMMIT")
    except BaseException as exc:
        conn.execute("ROLLBACK")
        if isinstance(exc, sqlite3.Error):
            raise StorageError(f"migration {step.version} failed: {exc}") from exc
        raise
    return True
