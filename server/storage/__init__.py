"""Storage layer of the server: stdlib sqlite3 on one file, plain JSON dicts and numpy arrays.

This package imports no planner/drivers/web code; callers convert their objects to JSON-able
dicts. Entry point: ``open_database(path)``; call ``mark_interrupted_runs()`` at startup.
"""

from __future__ import annotations

from omniball.server.storage.database import Database, open_database
from omniball.server.storage.errors import Conflict, InvalidRecord, NotFound, StorageError
from omniball.server.storage.records import (
    CalibrationSession,
    CalibrationStatus,
    Event,
    EventKind,
    Geometry,
    ParamSet,
    PathVersion,
    Provenance,
    Run,
    RunKind,
    RunStatus,
    SampleChunkInfo,
    SampleGap,
    SampleTable,
)
from omniball.server.storage.schema import LATEST_VERSION, MIGRATIONS, Migration, migrate
from omniball.server.storage.writer import SampleWriter, is_busy

__all__ = [
    "LATEST_VERSION",
    "MIGRATIONS",
    "CalibrationSession",
    "CalibrationStatus",
    "Conflict",
    "Database",
    "Event",
    "EventKind",
    "Geometry",
    "InvalidRecord",
    "Migration",
    "NotFound",
    "ParamSet",
    "PathVersion",
    "Provenance",
    "Run",
    "RunKind",
    "RunStatus",
    "SampleChunkInfo",
    "SampleGap",
    "SampleTable",
    "SampleWriter",
    "StorageError",
    "is_busy",
    "migrate",
    "open_database",
]
