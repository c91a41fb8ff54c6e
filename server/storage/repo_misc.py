"""Drive geometries, calibration sessions and the operator event log."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from omniball.server.storage.db import DatabaseCore
from omniball.server.storage.errors import Conflict, NotFound
from omniball.server.storage.records import CalibrationSession, CalibrationStatus, Event, EventKind, Geometry
from omniball.server.storage.validate import (
    json_dict_text,
    load_json,
    optional_id,
    require_enum,
    require_finite,
    require_id,
    require_limit,
    require_name,
)

_GEOM = "SELECT id, name, geometry_json, created_at FROM geometries"
_CAL = (
    "SELECT id, created_at, status, config_json, result_param_set_id, report_json FROM calibration_sessions"
)
_EVENT = "SELECT id, t, kind, run_id, detail_json FROM events"


def _geometry(row: Sequence[Any]) -> Geometry:
    return Geometry(int(row[0]), str(row[1]), load_json(str(row[2])), float(row[3]))


def _calibration(row: Sequence[Any]) -> CalibrationSession:
    return CalibrationSession(
        id=int(row[0]),
        created_at=float(row[1]),
        status=CalibrationStatus(str(row[2])),
        config=load_json(str(row[3])),
        result_param_set_id=None if row[4] is None else int(row[4]),
        report=load_json(str(row[5])),
    )


def _event(row: Sequence[Any]) -> Event:
    run_id = None if row[3] is None else int(row[3])
    return Event(int(row[0]), float(row[1]), EventKind(str(row[2])), run_id, load_json(str(row[4])))


class MiscRepo(DatabaseCore):
    """Repository mixin for ``geometries``, ``calibration_sessions`` and ``events``."""

    # -- geometries ----------------------------------------------------------------------------

    def create_geometry(self, name: str, geometry: Mapping[str, object]) -> Geometry:
        """Store a drive geometry (JSON object) under a new id."""
        name = require_name("name", name)
        text = json_dict_text("geometry", geometry)
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO geometries (name, geometry_json, created_at) VALUES (?, ?, ?)",
                (name, text, self.now()),
            )
            row = conn.execute(_GEOM + " WHERE id = ?", (cur.lastrowid,)).fetchone()
        return _geometry(row)

    def get_geometry(self, id: int) -> Geometry:
        """The geometry with this id; NotFound otherwise."""
        id = require_id("id", id)
        with self._read() as conn:
            row = conn.execute(_GEOM + " WHERE id = ?", (id,)).fetchone()
        if row is None:
            raise NotFound("geometry", id)
        return _geometry(row)

    def list_geometries(self) -> list[Geometry]:
        """Every geometry, oldest first."""
        with self._read() as conn:
            rows = conn.execute(_GEOM + " ORDER BY id").fetchall()
        return [_geometry(r) for r in rows]

    def delete_geometry(self, id: int) -> None:
        """Delete a geometry no run refers to; Conflict otherwise."""
        id = require_id("id", id)
        with self._write() as conn:
            self._require_row(conn, "geometry", id)
            if conn.execute("SELECT 1 FROM runs WHERE geometry_id = ?", (id,)).fetchone():
                raise Conflict(f"geometry {id} is referenced by runs")
            conn.execute("DELETE FROM geometries WHERE id = ?", (id,))

    # -- calibration sessions ------------------------------------------------------------------

    def create_calibration_session(
        self, config: Mapping[str, object], status: CalibrationStatus | str = "running"
    ) -> CalibrationSession:
        """Store a new session with its configuration (JSON object)."""
        text = json_dict_text("config", config)
        st = require_enum("status", status, CalibrationStatus)
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO calibration_sessions (created_at, status, config_json) VALUES (?, ?, ?)",
                (self.now(), st.value, text),
            )
            row = conn.execute(_CAL + " WHERE id = ?", (cur.lastrowid,)).fetchone()
        return _calibration(row)

    def update_calibration_session(
        self,
        id: int,
        *,
        status: CalibrationStatus | str | None = None,
        result_param_set_id: int | None = None,
        report: Mapping[str, object] | None = None,
    ) -> CalibrationSession:
        """Change the given fields (None leaves a field as it is) in one transaction."""
        id = require_id("id", id)
        st = None if status is None else require_enum("status", status, CalibrationStatus)
        result = optional_id("result_param_set_id", result_param_set_id)
        report_text = None if report is None else json_dict_text("report", report)
        with self._write() as conn:
            self._require_row(conn, "calibration_session", id)
            if result is not None:
                self._require_row(conn, "param_set", result)
            conn.execute(
                "UPDATE calibration_sessions SET status = COALESCE(?, status),"
                " result_param_set_id = COALESCE(?, result_param_set_id),"
                " report_json = COALESCE(?, report_json) WHERE id = ?",
                (None if st is None else st.value, result, report_text, id),
            )
            row = conn.execute(_CAL + " WHERE id = ?", (id,)).fetchone()
        return _calibration(row)

    def get_calibration_session(self, id: int) -> CalibrationSession:
        """The session with this id; NotFound otherwise."""
        id = require_id("id", id)
        with self._read() as conn:
            row = conn.execute(_CAL + " WHERE id = ?", (id,)).fetchone()
        if row is None:
            raise NotFound("calibration_session", id)
        return _calibration(row)

    def list_calibration_sessions(self, limit: int = 100) -> list[CalibrationSession]:
        """The ``limit`` most recent sessions, newest first."""
        limit = require_limit("limit", limit)
        with self._read() as conn:
            rows = conn.execute(_CAL + " ORDER BY created_at DESC, id DESC LIMIT ?", (limit,)).fetchall()
        return [_calibration(r) for r in rows]

    def delete_calibration_session(self, id: int) -> None:
        """Delete a session no run or param set refers to; Conflict otherwise."""
        id = require_id("id", id)
        with self._write() as conn:
            self._require_row(conn, "calibration_session", id)
            for sql, what in (
                ("SELECT 1 FROM runs WHERE calibration_session_id = ?", "runs"),
                ("SELECT 1 FROM param_sets WHERE calibration_id = ?", "param sets"),
            ):
                if conn.execute(sql, (id,)).fetchone() is not None:
                    raise Conflict(f"calibration_session {id} is referenced by {what}")
            conn.execute("DELETE FROM calibration_sessions WHERE id = ?", (id,))

    # -- events --------------------------------------------------------------------------------

    def add_event(
        self,
        kind: EventKind | str,
        detail: Mapping[str, object] | None = None,
        *,
        run_id: int | None = None,
        t: float | None = None,
    ) -> Event:
        """Append to the event log; ``t`` (UNIX s) defaults to now."""
        k = require_enum("kind", kind, EventKind)
        text = json_dict_text("detail", detail)
        rid = optional_id("run_id", run_id)
        when = self.now() if t is None else require_finite("t", t)
        with self._write() as conn:
            if rid is not None:
                self._require_row(conn, "run", rid)
            cur = conn.execute(
                "INSERT INTO events (t, kind, run_id, detail_json) VALUES (?, ?, ?, ?)",
                (when, k.value, rid, text),
            )
            row = conn.execute(_EVENT + " WHERE id = ?", (cur.lastrowid,)).fetchone()
        return _event(row)

    def list_events(
        self,
        since: float | None = None,
        limit: int = 100,
        *,
        kind: EventKind | str | None = None,
        run_id: int | None = None,
    ) -> list[Event]:
        """The ``limit`` most recent events with ``t > since`` (optionally of one kind or run),
        returned oldest first."""
        limit = require_limit("limit", limit)
        where: list[str] = []
        args: list[object] = []
        if since is not None:
            where.append("t > ?")
            args.append(require_finite("since", since))
        if kind is not None:
            where.append("kind = ?")
            args.append(require_enum("kind", kind, EventKind).value)
        if run_id is not None:
            where.append("run_id = ?")
            args.append(require_id("run_id", run_id))
        sql = _EVENT + (" WHERE " + " AND ".join(where) if where else "")
        with self._read() as conn:
            rows = conn.execute(sql + " ORDER BY t DESC, id DESC LIMIT ?", (*args, limit))
            events = [_event(r) for r in rows]
        events.reverse()
        return events
