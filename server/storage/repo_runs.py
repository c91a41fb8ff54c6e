"""Runs (at most one running at a time) and read access to their sample chunks."""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from omniball.server.storage.db import DatabaseCore
from omniball.server.storage.errors import Conflict, InvalidRecord, NotFound
from omniball.server.storage.records import (
    EventKind,
    Run,
    RunKind,
    RunStatus,
    SampleChunkInfo,
    SampleGap,
    SampleTable,
)
from omniball.server.storage.samples import SAMPLE_DTYPE, assemble_chunks, encode_chunk
from omniball.server.storage.validate import (
    column_names,
    json_dict_text,
    load_json,
    optional_id,
    require_enum,
    require_id,
    require_limit,
)

_COLS = (
    "id, kind, status, started_at, ended_at, path_id, path_version, param_set_id, geometry_id,"
    " calibration_session_id, sample_columns_json, metrics_json, meta_json"
)
# completed_with_gaps is never asked for: a completed run with stored gaps becomes it.
_FINISH_STATUSES = frozenset(RunStatus) - {
    RunStatus.RUNNING,
    RunStatus.INTERRUPTED,
    RunStatus.COMPLETED_WITH_GAPS,
}

# One chunk row as the writer inserts it: (run_id, chunk_index, t0, n, data).
ChunkRow = tuple[int, int, float, int, bytes]


def _opt_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _run(row: Sequence[Any]) -> Run:
    return Run(
        id=int(row[0]),
        kind=RunKind(str(row[1])),
        status=RunStatus(str(row[2])),
        started_at=float(row[3]),
        ended_at=None if row[4] is None else float(row[4]),
        path_id=_opt_int(row[5]),
        path_version=_opt_int(row[6]),
        param_set_id=_opt_int(row[7]),
        geometry_id=_opt_int(row[8]),
        calibration_session_id=_opt_int(row[9]),
        sample_columns=tuple(load_json(str(row[10]))),
        metrics=load_json(str(row[11])),
        meta=load_json(str(row[12])),
    )


class RunRepo(DatabaseCore):
    """Repository mixin for ``runs`` and reads of ``samples``."""

    def start_run(
        self,
        kind: RunKind | str,
        *,
        sample_columns: Sequence[str] = (),
        path_id: int | None = None,
        path_version: int | None = None,
        param_set_id: int | None = None,
        geometry_id: int | None = None,
        calibration_session_id: int | None = None,
        meta: Mapping[str, object] | None = None,
    ) -> Run:
        """Start a run in status ``running``. Conflict if any run is still running.

        ``sample_columns`` fixes the sample layout (first column = time axis by convention).
        A plan run needs ``path_id``; ``path_version`` defaults to the path's latest version, and
        a deleted path cannot be started (Conflict). Referenced ids must exist (NotFound).
        """
        run_kind = require_enum("kind", kind, RunKind)
        columns = column_names("sample_columns", sample_columns)
        pid = optional_id("path_id", path_id)
        pver = optional_id("path_version", path_version)
        psid = optional_id("param_set_id", param_set_id)
        gid = optional_id("geometry_id", geometry_id)
        csid = optional_id("calibration_session_id", calibration_session_id)
        meta_text = json_dict_text("meta", meta)
        if pver is not None and pid is None:
            raise InvalidRecord("path_version", pver, "requires path_id")
        if run_kind is RunKind.PLAN and pid is None:
            raise InvalidRecord("path_id", pid, "is required for a plan run")
        columns_text = json.dumps(list(columns))
        with self._write() as conn:
            running = conn.execute("SELECT id FROM runs WHERE status = 'running'").fetchone()
            if running is not None:
                raise Conflict(f"run {running[0]} is still running; finish it first")
            if pid is not None:
                pver = self._resolve_path_version(conn, pid, pver)
            if psid is not None:
                self._require_row(conn, "param_set", psid)
            if gid is not None:
                self._require_row(conn, "geometry", gid)
            if csid is not None:
                self._require_row(conn, "calibration_session", csid)
            cur = conn.execute(
                "INSERT INTO runs (kind, status, started_at, path_id, path_version, param_set_id,"
                " geometry_id, calibration_session_id, sample_columns_json, meta_json)"
                " VALUES (?, 'running', ?, ?, ?, ?, ?, ?, ?, ?)",
                (run_kind.value, self.now(), pid, pver, psid, gid, csid, columns_text, meta_text),
            )
            row = conn.execute(f"SELECT {_COLS} FROM runs WHERE id = ?", (cur.lastrowid,)).fetchone()
        run = _run(row)
        self._run_started(run.id, len(columns))
        return run

    def _run_started(self, run_id: int, ncols: int) -> None:
        """Hook: a run was inserted (not yet committed inside a caller's ``transaction()``)."""

    @staticmethod
    def _resolve_path_version(conn: sqlite3.Connection, path_id: int, version: int | None) -> int:
        row = conn.execute("SELECT deleted FROM paths WHERE id = ?", (path_id,)).fetchone()
        if row is None:
            raise NotFound("path", path_id)
        if row[0]:
            raise Conflict(f"path {path_id} is deleted")
        (latest,) = conn.execute(
            "SELECT MAX(version) FROM path_versions WHERE path_id = ?", (path_id,)
        ).fetchone()
        if version is None:
            return int(latest)
        if version > int(latest):
            raise NotFound("path", f"{path_id} v{version}")
        return version

    def finish_run(
        self,
        run_id: int,
        status: RunStatus | str,
        metrics: Mapping[str, object] | None = None,
    ) -> Run:
        """End a running run with a terminal status (not ``interrupted``, which is reserved for
        ``mark_interrupted_runs``) and its metrics. Conflict if the run is not running.
        Samples still queued in the writer are stored after this call as usual."""
        run_id = require_id("run_id", run_id)
        end = require_enum("status", status, RunStatus)
        if end not in _FINISH_STATUSES:
            allowed = ", ".join(sorted(s.value for s in _FINISH_STATUSES))
            raise InvalidRecord("status", status, f"must be one of: {allowed}")
        metrics_text = json_dict_text("metrics", metrics)
        with self._write() as conn:
            row = conn.execute("SELECT status FROM runs WHERE id = ?", (run_id,)).fetchone()
            if row is None:
                raise NotFound("run", run_id)
            if row[0] != RunStatus.RUNNING.value:
                raise Conflict(f"run {run_id} is {row[0]}, not running")
            conn.execute(
                "UPDATE runs SET status = ?, ended_at = ?, metrics_json = ? WHERE id = ?",
                (end.value, self.now(), metrics_text, run_id),
            )
            self._apply_gaps(conn, run_id)
            row = conn.execute(f"SELECT {_COLS} FROM runs WHERE id = ?", (run_id,)).fetchone()
        return _run(row)

    @staticmethod
    def _apply_gaps(conn: sqlite3.Connection, run_id: int) -> None:
        """An ended run with stored gaps: its metrics count them (``sample_gaps``,
        ``lost_samples``) and ``completed`` becomes ``completed_with_gaps``."""
        n, lost = conn.execute(
            "SELECT COUNT(*), COALESCE(SUM(rows), 0) FROM sample_gaps WHERE run_id = ?", (run_id,)
        ).fetchone()
        row = conn.execute("SELECT status, metrics_json FROM runs WHERE id = ?", (run_id,)).fetchone()
        if not n or row is None or row[0] == RunStatus.RUNNING.value:
            return
        metrics = {**load_json(str(row[1])), "sample_gaps": float(n), "lost_samples": float(lost)}
        conn.execute(
            "UPDATE runs SET metrics_json = ?, status = CASE status WHEN 'completed'"
            " THEN 'completed_with_gaps' ELSE status END WHERE id = ?",
            (json_dict_text("metrics", metrics), run_id),
        )

    def add_run_metrics(self, run_id: int, metrics: Mapping[str, object]) -> Run:
        """Merge ``metrics`` into an ended run's metrics (analysis after the run, e.g. the
        experiment's errors in its own frame). Conflict while the run is still running."""
        run_id = require_id("run_id", run_id)
        json_dict_text("metrics", metrics)
        with self._write() as conn:
            row = conn.execute("SELECT status, metrics_json FROM runs WHERE id = ?", (run_id,)).fetchone()
            if row is None:
                raise NotFound("run", run_id)
            if row[0] == RunStatus.RUNNING.value:
                raise Conflict(f"run {run_id} is still running")
            merged = {**(json.loads(row[1]) if row[1] else {}), **metrics}
            conn.execute(
                "UPDATE runs SET metrics_json = ? WHERE id = ?", (json_dict_text("metrics", merged), run_id)
            )
            row = conn.execute(f"SELECT {_COLS} FROM runs WHERE id = ?", (run_id,)).fetchone()
        return _run(row)

    def get_run(self, run_id: int) -> Run:
        """The run with this id; NotFound otherwise."""
        run_id = require_id("run_id", run_id)
        with self._read() as conn:
            row = conn.execute(f"SELECT {_COLS} FROM runs WHERE id = ?", (run_id,)).fetchone()
        if row is None:
            raise NotFound("run", run_id)
        return _run(row)

    def list_runs(self, limit: int = 100, kind: RunKind | str | None = None) -> list[Run]:
        """The ``limit`` most recent runs (optionally of one kind), newest first."""
        limit = require_limit("limit", limit)
        with self._read() as conn:
            if kind is None:
                rows = conn.execute(
                    f"SELECT {_COLS} FROM runs ORDER BY started_at DESC, id DESC LIMIT ?", (limit,)
                ).fetchall()
            else:
                k = require_enum("kind", kind, RunKind)
                rows = conn.execute(
                    f"SELECT {_COLS} FROM runs WHERE kind = ? ORDER BY started_at DESC, id DESC LIMIT ?",
                    (k.value, limit),
                ).fetchall()
        return [_run(r) for r in rows]

    def running_run(self) -> Run | None:
        """The run currently in status ``running``, if any."""
        with self._read() as conn:
            row = conn.execute(f"SELECT {_COLS} FROM runs WHERE status = 'running'").fetchone()
        return None if row is None else _run(row)

    def mark_interrupted_runs(self) -> list[int]:
        """Call at startup: every run still ``running`` (its process died) becomes
        ``interrupted``; its samples are kept and its ``ended_at`` is the time of its last
        stored sample (its start without any). Returns the run ids."""
        with self._write() as conn:
            ids = [
                int(r[0]) for r in conn.execute("SELECT id FROM runs WHERE status = 'running' ORDER BY id")
            ]
            for rid in ids:
                last = self._last_sample_t(conn, rid)
                conn.execute(
                    "UPDATE runs SET status = 'interrupted', ended_at = started_at + ? WHERE id = ?",
                    (0.0 if last is None else max(0.0, last), rid),
                )
                self._apply_gaps(conn, rid)
        return ids

    @staticmethod
    def _last_sample_t(conn: sqlite3.Connection, run_id: int) -> float | None:
        """The time column (s) of the run's last stored sample row, None without samples."""
        row = conn.execute(
            "SELECT n, data FROM samples WHERE run_id = ? ORDER BY chunk_index DESC LIMIT 1", (run_id,)
        ).fetchone()
        if row is None:
            return None
        ncols = len(bytes(row[1])) // (int(row[0]) * SAMPLE_DTYPE.itemsize)
        last = np.frombuffer(bytes(row[1]), dtype=SAMPLE_DTYPE)[-ncols:]
        return float(last[0])

    def sample_gaps(self, run_id: int) -> list[SampleGap]:
        """The spans of the run's samples that were never stored, in time order."""
        run_id = require_id("run_id", run_id)
        with self._read() as conn:
            self._require_row(conn, "run", run_id)
            rows = conn.execute(
                "SELECT from_t_s, to_t_s, rows FROM sample_gaps WHERE run_id = ? ORDER BY from_t_s",
                (run_id,),
            ).fetchall()
        return [SampleGap(run_id, float(r[0]), float(r[1]), int(r[2])) for r in rows]

    # -- samples (reads; writes go through SampleWriter) ---------------------------------------

    def sample_count(self, run_id: int) -> int:
        """Number of committed sample rows of the run (queued rows are not counted)."""
        run_id = require_id("run_id", run_id)
        with self._read() as conn:
            self._require_row(conn, "run", run_id)
            (count,) = conn.execute(
                "SELECT COALESCE(SUM(n), 0) FROM samples WHERE run_id = ?", (run_id,)
            ).fetchone()
        return int(count)

    def sample_chunks(self, run_id: int) -> list[SampleChunkInfo]:
        """Index of the committed chunks of the run, in order (for seeking by ``t0``)."""
        run_id = require_id("run_id", run_id)
        with self._read() as conn:
            self._require_row(conn, "run", run_id)
            rows = conn.execute(
                "SELECT chunk_index, t0, n FROM samples WHERE run_id = ? ORDER BY chunk_index",
                (run_id,),
            ).fetchall()
        return [SampleChunkInfo(int(r[0]), float(r[1]), int(r[2])) for r in rows]

    def load_samples(self, run_id: int) -> SampleTable:
        """All committed samples of the run as one read-only (N, ncols) float64 array.

        Rows still queued in a SampleWriter are not included; call ``flush_samples()`` first when
        the caller needs them.
        """
        run_id = require_id("run_id", run_id)
        with self._read() as conn:
            # One read transaction: columns, totals and chunks come from the same snapshot
            # (inside a caller's write transaction that is already the case).
            snapshot = not conn.in_transaction
            if snapshot:
                conn.execute("BEGIN")
            row = conn.execute(
                "SELECT sample_columns_json, (SELECT COALESCE(SUM(n), 0) FROM samples"
                " WHERE run_id = ?) FROM runs WHERE id = ?",
                (run_id, run_id),
            ).fetchone()
            if row is None:
                raise NotFound("run", run_id)
            columns = tuple(str(c) for c in load_json(str(row[0])))
            chunks = conn.execute(
                "SELECT n, data FROM samples WHERE run_id = ? ORDER BY chunk_index", (run_id,)
            )
            data = assemble_chunks(chunks, int(row[1]), len(columns))
            if snapshot:
                conn.execute("COMMIT")
        return SampleTable(columns=columns, data=data)

    def compact_samples(self, run_id: int, chunk_rows: int = 1000) -> int:
        """Re-cut an ended run's stored samples into chunks of ``chunk_rows`` rows, in one
        transaction: the writer commits a short chunk per commit interval while a run streams,
        and a finished run loads fastest from full chunks. Rows and order are unchanged.
        Returns the number of chunks; Conflict while the run is running."""
        run_id = require_id("run_id", run_id)
        chunk_rows = require_limit("chunk_rows", chunk_rows)
        with self._write() as conn:
            row = conn.execute(
                "SELECT status, sample_columns_json FROM runs WHERE id = ?", (run_id,)
            ).fetchone()
            if row is None:
                raise NotFound("run", run_id)
            if row[0] == RunStatus.RUNNING.value:
                raise Conflict(f"run {run_id} is still running")
            sizes = [int(r[0]) for r in conn.execute(
                "SELECT n FROM samples WHERE run_id = ? ORDER BY chunk_index", (run_id,)
            )]  # fmt: skip
            if sum(1 for n in sizes[:-1] if n != chunk_rows) == 0:
                return len(sizes)  # already full chunks (but the last)
            total = sum(sizes)
            chunks = conn.execute(
                "SELECT n, data FROM samples WHERE run_id = ? ORDER BY chunk_index", (run_id,)
            )
            data = assemble_chunks(chunks, total, len(load_json(str(row[1]))))
            conn.execute("DELETE FROM samples WHERE run_id = ?", (run_id,))
            rows = [
                (run_id, k, *encode_chunk(data[i : i + chunk_rows]))
                for k, i in enumerate(range(0, total, chunk_rows))
            ]
            conn.executemany(
                "INSERT INTO samples (run_id, chunk_index, t0, n, data) VALUES (?, ?, ?, ?, ?)", rows
            )
        return len(rows)

    def _sample_columns(self, run_id: int) -> tuple[str, ...]:
        """The fixed sample column names of a run; NotFound if the run does not exist."""
        with self._read() as conn:
            row = conn.execute("SELECT sample_columns_json FROM runs WHERE id = ?", (run_id,)).fetchone()
        if row is None:
            raise NotFound("run", run_id)
        return tuple(str(c) for c in load_json(str(row[0])))

    def _insert_sample_chunks(self, rows: Sequence[ChunkRow], gaps: Sequence[SampleGap] = ()) -> None:
        """Writer thread only: insert chunk rows and the gaps of dropped rows (each with a
        ``run`` event) in one transaction. A gap of a run that no longer exists is skipped."""
        with self._write() as conn:
            conn.executemany(
                "INSERT INTO samples (run_id, chunk_index, t0, n, data) VALUES (?, ?, ?, ?, ?)",
                rows,
            )
            for gap in gaps:
                if conn.execute("SELECT 1 FROM runs WHERE id = ?", (gap.run_id,)).fetchone() is None:
                    continue
                conn.execute(
                    "INSERT INTO sample_gaps (run_id, from_t_s, to_t_s, rows, recorded_at)"
                    " VALUES (?, ?, ?, ?, ?)",
                    (gap.run_id, gap.from_t_s, gap.to_t_s, gap.rows, self.now()),
                )
                detail = {
                    "status": "sample_gap",
                    "from_t_s": gap.from_t_s,
                    "to_t_s": gap.to_t_s,
                    "rows": gap.rows,
                }
                conn.execute(
                    "INSERT INTO events (t, kind, run_id, detail_json) VALUES (?, ?, ?, ?)",
                    (self.now(), EventKind.RUN.value, gap.run_id, json_dict_text("detail", detail)),
                )
                self._apply_gaps(conn, gap.run_id)

    def _next_chunk_index(self, run_id: int) -> int:
        """The chunk index after the last stored one (0 for a run without samples)."""
        with self._read() as conn:
            (value,) = conn.execute(
                "SELECT COALESCE(MAX(chunk_index) + 1, 0) FROM samples WHERE run_id = ?",
                (run_id,),
            ).fetchone()
        return int(value)
