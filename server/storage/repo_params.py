"""Parameter sets: immutable versions, exactly one active once any exists."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from omniball.server.storage.db import DatabaseCore
from omniball.server.storage.errors import Conflict, InvalidRecord, NotFound
from omniball.server.storage.records import ParamSet, Provenance
from omniball.server.storage.validate import (
    json_dict_text,
    load_json,
    optional_id,
    require_enum,
    require_id,
    require_name,
)

_COLS = "id, name, params_json, provenance, calibration_id, parent_id, created_at, active"


def _param_set(row: Sequence[Any]) -> ParamSet:
    return ParamSet(
        id=int(row[0]),
        name=str(row[1]),
        params=load_json(str(row[2])),
        provenance=Provenance(str(row[3])),
        calibration_id=None if row[4] is None else int(row[4]),
        parent_id=None if row[5] is None else int(row[5]),
        created_at=float(row[6]),
        active=bool(row[7]),
    )


class ParamSetRepo(DatabaseCore):
    """Repository mixin for ``param_sets``."""

    def create_param_set(
        self,
        name: str,
        params: Mapping[str, object],
        provenance: Provenance | str,
        *,
        calibration_id: int | None = None,
        parent_id: int | None = None,
        activate: bool = False,
    ) -> ParamSet:
        """Store a new version (never overwrites). The first set ever stored becomes active.

        ``calibration_id`` is required when ``provenance`` is ``calibration``. With
        ``activate=True`` the new set replaces the active one in the same transaction.
        """
        name = require_name("name", name)
        text = json_dict_text("params", params)
        prov = require_enum("provenance", provenance, Provenance)
        cal = optional_id("calibration_id", calibration_id)
        parent = optional_id("parent_id", parent_id)
        if not isinstance(activate, bool):
            raise InvalidRecord("activate", activate, "must be a bool")
        if prov is Provenance.CALIBRATION and cal is None:
            raise InvalidRecord("calibration_id", cal, "is required when provenance is calibration")
        with self._write() as conn:
            if cal is not None:
                self._require_row(conn, "calibration_session", cal)
            if parent is not None:
                self._require_row(conn, "param_set", parent)
            has_active = conn.execute("SELECT 1 FROM param_sets WHERE active = 1").fetchone()
            make_active = activate or has_active is None
            if make_active:
                conn.execute("UPDATE param_sets SET active = 0 WHERE active = 1")
            cur = conn.execute(
                "INSERT INTO param_sets (name, params_json, provenance, calibration_id, parent_id,"
                " created_at, active) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (name, text, prov.value, cal, parent, self.now(), int(make_active)),
            )
            row = conn.execute(f"SELECT {_COLS} FROM param_sets WHERE id = ?", (cur.lastrowid,)).fetchone()
        return _param_set(row)

    def get_param_set(self, id: int) -> ParamSet:
        """The set with this id; NotFound otherwise."""
        id = require_id("id", id)
        with self._read() as conn:
            row = conn.execute(f"SELECT {_COLS} FROM param_sets WHERE id = ?", (id,)).fetchone()
        if row is None:
            raise NotFound("param_set", id)
        return _param_set(row)

    def list_param_sets(self) -> list[ParamSet]:
        """Every stored set, oldest first."""
        with self._read() as conn:
            rows = conn.execute(f"SELECT {_COLS} FROM param_sets ORDER BY id").fetchall()
        return [_param_set(r) for r in rows]

    def active_param_set(self) -> ParamSet | None:
        """The active set; None only while no set has been stored."""
        with self._read() as conn:
            row = conn.execute(f"SELECT {_COLS} FROM param_sets WHERE active = 1").fetchone()
        return None if row is None else _param_set(row)

    def activate_param_set(self, id: int) -> ParamSet:
        """Make ``id`` the active set; the switch is one transaction (never zero or two active)."""
        id = require_id("id", id)
        with self._write() as conn:
            self._require_row(conn, "param_set", id)
            conn.execute("UPDATE param_sets SET active = 0 WHERE active = 1 AND id <> ?", (id,))
            conn.execute("UPDATE param_sets SET active = 1 WHERE id = ?", (id,))
            row = conn.execute(f"SELECT {_COLS} FROM param_sets WHERE id = ?", (id,)).fetchone()
        return _param_set(row)

    def delete_param_set(self, id: int) -> None:
        """Delete an unused version. Conflict if it is active or referenced by anything."""
        id = require_id("id", id)
        with self._write() as conn:
            row = conn.execute("SELECT active FROM param_sets WHERE id = ?", (id,)).fetchone()
            if row is None:
                raise NotFound("param_set", id)
            if row[0]:
                raise Conflict(f"param_set {id} is active; activate another set first")
            for sql, what in (
                ("SELECT 1 FROM runs WHERE param_set_id = ?", "runs"),
                ("SELECT 1 FROM param_sets WHERE parent_id = ?", "child param sets"),
                (
                    "SELECT 1 FROM calibration_sessions WHERE result_param_set_id = ?",
                    "calibration sessions",
                ),
            ):
                if conn.execute(sql, (id,)).fetchone() is not None:
                    raise Conflict(f"param_set {id} is referenced by {what}")
            conn.execute("DELETE FROM param_sets WHERE id = ?", (id,))
