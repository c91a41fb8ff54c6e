"""Named paths, versioned on every edit and soft-deleted (history is kept for old runs)."""

from __future__ import annotations

import sqlite3
from collections.abc import Sequence
from typing import Any

from omniball.server.storage.db import DatabaseCore
from omniball.server.storage.errors import Conflict, InvalidRecord, NotFound
from omniball.server.storage.records import PathVersion
from omniball.server.storage.validate import json_list_text, load_json, require_id, require_name

_SELECT = (
    "SELECT v.path_id, v.version, v.name, v.waypoints_json, v.created_at, p.deleted"
    " FROM path_versions v JOIN paths p ON p.id = v.path_id"
)
_LATEST = _SELECT + " WHERE v.version = (SELECT MAX(version) FROM path_versions WHERE path_id = v.path_id)"


def _path_version(row: Sequence[Any]) -> PathVersion:
    return PathVersion(
        path_id=int(row[0]),
        version=int(row[1]),
        name=str(row[2]),
        waypoints=load_json(str(row[3])),
        created_at=float(row[4]),
        deleted=bool(row[5]),
    )


class PathRepo(DatabaseCore):
    """Repository mixin for ``paths`` and ``path_versions``."""

    def create_path(self, name: str, waypoints: Sequence[object]) -> PathVersion:
        """A new path at version 1. ``waypoints`` is any JSON array (the planner's edge form)."""
        name = require_name("name", name)
        text = json_list_text("waypoints", waypoints)
        now = self.now()
        with self._write() as conn:
            cur = conn.execute("INSERT INTO paths (created_at) VALUES (?)", (now,))
            path_id = int(cur.lastrowid or 0)
            conn.execute(
                "INSERT INTO path_versions (path_id, version, name, waypoints_json, created_at)"
                " VALUES (?, 1, ?, ?, ?)",
                (path_id, name, text, now),
            )
            row = conn.execute(_SELECT + " WHERE v.path_id = ?", (path_id,)).fetchone()
        return _path_version(row)

    def update_path(self, path_id: int, name: str, waypoints: Sequence[object]) -> PathVersion:
        """Store an edit as version latest+1; older versions stay readable. Conflict if deleted."""
        path_id = require_id("path_id", path_id)
        name = require_name("name", name)
        text = json_list_text("waypoints", waypoints)
        with self._write() as conn:
            self._require_live(conn, path_id)
            (latest,) = conn.execute(
                "SELECT MAX(version) FROM path_versions WHERE path_id = ?", (path_id,)
            ).fetchone()
            conn.execute(
                "INSERT INTO path_versions (path_id, version, name, waypoints_json, created_at)"
                " VALUES (?, ?, ?, ?, ?)",
                (path_id, int(latest) + 1, name, text, self.now()),
            )
            row = conn.execute(
                _SELECT + " WHERE v.path_id = ? AND v.version = ?", (path_id, int(latest) + 1)
            ).fetchone()
        return _path_version(row)

    def get_path(self, path_id: int, version: int | None = None) -> PathVersion:
        """The latest (or the given) version; deleted paths are returned with ``deleted=True``."""
        path_id = require_id("path_id", path_id)
        with self._read() as conn:
            if version is None:
                row = conn.execute(_LATEST + " AND v.path_id = ?", (path_id,)).fetchone()
            else:
                version = require_id("version", version)
                row = conn.execute(
                    _SELECT + " WHERE v.path_id = ? AND v.version = ?", (path_id, version)
                ).fetchone()
        if row is None:
            raise NotFound("path", path_id if version is None else f"{path_id} v{version}")
        return _path_version(row)

    def list_paths(self, *, include_deleted: bool = False) -> list[PathVersion]:
        """The latest version of every path (not deleted ones unless asked), by path id."""
        if not isinstance(include_deleted, bool):
            raise InvalidRecord("include_deleted", include_deleted, "must be a bool")
        where = "" if include_deleted else " AND p.deleted = 0"
        with self._read() as conn:
            rows = conn.execute(_LATEST + where + " ORDER BY v.path_id").fetchall()
        return [_path_version(r) for r in rows]

    def path_versions(self, path_id: int) -> list[PathVersion]:
        """Every version of one path, oldest first (also for deleted paths)."""
        path_id = require_id("path_id", path_id)
        with self._read() as conn:
            rows = conn.execute(_SELECT + " WHERE v.path_id = ? ORDER BY v.version", (path_id,)).fetchall()
        if not rows:
            raise NotFound("path", path_id)
        return [_path_version(r) for r in rows]

    def delete_path(self, path_id: int) -> None:
        """Soft delete: hidden from ``list_paths``, history and runs stay. Conflict if deleted."""
        path_id = require_id("path_id", path_id)
        with self._write() as conn:
            self._require_live(conn, path_id)
            conn.execute("UPDATE paths SET deleted = 1 WHERE id = ?", (path_id,))

    @staticmethod
    def _require_live(conn: sqlite3.Connection, path_id: int) -> None:
        row = conn.execute("SELECT deleted FROM paths WHERE id = ?", (path_id,)).fetchone()
        if row is None:
            raise NotFound("path", path_id)
        if row[0]:
            raise Conflict(f"path {path_id} is deleted")
