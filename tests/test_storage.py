"""Storage layer on real SQLite files: schema/migrations, repositories, samples, writer, crashes."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from omniball.server.storage import (
    LATEST_VERSION,
    MIGRATIONS,
    Conflict,
    Database,
    InvalidRecord,
    Migration,
    NotFound,
    Provenance,
    RunKind,
    RunStatus,
    SampleWriter,
    StorageError,
    migrate,
    open_database,
)
from omniball.server.storage import schema as schema_module
from omniball.server.storage.writer import FLUSH_INTERVAL_S

TABLES = ("param_sets", "geometries", "paths", "path_versions", "runs", "samples",
          "calibration_sessions", "events")


@pytest.fixture
def db(tmp_path: Path) -> Iterator[Database]:
    database = open_database(tmp_path / "omniball.db")
    yield database
    database.close()


def _counts(path: Path) -> dict[str, int]:
    conn = sqlite3.connect(path)
    try:
        return {t: conn.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in TABLES}
    finally:
        conn.close()


# -- schema, pragmas, migrations ---------------------------------------------------------------


def test_pragmas_on_write_and_read_connections(db: Database) -> None:
    with db._read() as rconn:
        for conn in (db._wconn, rconn):
            assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
            assert conn.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL
            assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
            assert conn.execute("PRAGMA busy_timeout").fetchone()[0] >= 1000
            assert conn.execute("PRAGMA user_version").fetchone()[0] == LATEST_VERSION


def _seed(conn: sqlite3.Connection, version: int, chunk: np.ndarray) -> None:
    """Raw inserts matching the schema at ``version`` (as older code would have written)."""
    if version < 1:
        return
    # From v3 the database allows one running run; older code let two through.
    second = "interrupted" if version >= 3 else "running"
    x = conn.execute
    x("INSERT INTO calibration_sessions VALUES (1, 10.0, 'completed', '{\"n\":3}', NULL, '{}')")
    x("INSERT INTO param_sets VALUES (1, 'factory', '{\"k\":1.5}', 'factory', NULL, NULL, 11.0, 1)")
    x("INSERT INTO geometries VALUES (1, 'atom', '{\"wheels\":3}', 12.0)")
    x("INSERT INTO paths VALUES (1, 13.0, 0)")
    x("INSERT INTO path_versions VALUES (1, 1, 'square', '[[0,0],[1,0]]', 13.0)")
    x("INSERT INTO runs (id, kind, path_id, path_version, param_set_id, geometry_id, started_at,"
      " ended_at, status, sample_columns_json) VALUES"
      " (1, 'plan', 1, 1, 1, 1, 14.0, 15.0, 'completed', '[\"t_s\",\"x_m\"]'),"
      f" (2, 'jog', NULL, NULL, 1, NULL, 16.0, NULL, '{second}', '[]'),"
      " (3, 'jog', NULL, NULL, 1, NULL, 17.0, NULL, 'running', '[]')")
    x("INSERT INTO samples VALUES (1, 0, ?, ?, ?)", (chunk[0, 0], len(chunk), chunk.tobytes()))
    if version >= 2:
        x("UPDATE runs SET calibration_session_id = 1 WHERE id = 1")


@pytest.mark.parametrize("version", range(LATEST_VERSION))
def test_migrates_from_every_earlier_version(tmp_path: Path, version: int) -> None:
    path = tmp_path / f"v{version}.db"
    chunk = np.random.default_rng(version).standard_normal((7, 2))
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA foreign_keys = ON")
    assert migrate(conn, target=version) == list(range(1, version + 1))
    conn.execute("BEGIN")
    _seed(conn, version, chunk)
    conn.execute("COMMIT")
    conn.close()

    with open_database(path) as db:
        assert db._wconn.execute("PRAGMA user_version").fetchone()[0] == LATEST_VERSION
        db.add_event("link_up", {"port": "/dev/ttyUSB0"})  # v3 table exists
        if version == 0:
            assert db.list_param_sets() == []
            return
        assert db.get_param_set(1).params == {"k": 1.5}
        assert db.get_path(1).waypoints == [[0, 0], [1, 0]]
        run = db.get_run(1)
        assert (run.status, run.sample_columns) == (RunStatus.COMPLETED, ("t_s", "x_m"))
        assert run.calibration_session_id == (1 if version >= 2 else None)
        assert db.load_samples(1).data.tobytes() == chunk.tobytes()
        # v3 repairs the two 'running' runs older code let through, keeping the newest.
        assert db.get_run(2).status is RunStatus.INTERRUPTED
        assert db.mark_interrupted_runs() == [3]


def test_failed_migration_step_rolls_back_only_that_step(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    broken = Migration(3, "broken", ("CREATE TABLE events (id INTEGER)", "CREATE TABLE nope ("))
    monkeypatch.setattr(schema_module, "MIGRATIONS", (*MIGRATIONS[:2], broken))
    conn = sqlite3.connect(tmp_path / "m.db", isolation_level=None)
    with pytest.raises(StorageError, match="migration 3"):
        migrate(conn, target=3)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 2
    names = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert "runs" in names and "events" not in names
    conn.close()


def test_refuses_newer_schema(tmp_path: Path) -> None:
    path = tmp_path / "future.db"
    conn = sqlite3.connect(path)
    conn.execute(f"PRAGMA user_version = {LATEST_VERSION + 1}")
    conn.close()
    with pytest.raises(StorageError, match="newer"):
        open_database(path)
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == LATEST_VERSION + 1


# -- parameter sets ----------------------------------------------------------------------------


def test_param_sets_immutable_and_exactly_one_active(db: Database) -> None:
    first = db.create_param_set("factory", {"accel_m_s2": 1.0}, Provenance.FACTORY)
    second = db.create_param_set("tuned", {"accel_m_s2": 2.0}, "manual", parent_id=first.id)
    assert first.active and not second.active and db.active_param_set() == first
    third = db.create_param_set("hot", {"accel_m_s2": 3.0}, "imported", activate=True)
    assert [p.active for p in db.list_param_sets()] == [False, False, True]
    assert db.activate_param_set(second.id).active
    assert db.active_param_set() == db.get_param_set(second.id)
    assert db.get_param_set(first.id).params == {"accel_m_s2": 1.0}  # never overwritten
    with pytest.raises(sqlite3.IntegrityError, match="immutable"):
        db._wconn.execute("UPDATE param_sets SET params_json = '{}' WHERE id = 1")
    with pytest.raises(sqlite3.IntegrityError):  # the database itself forbids two active sets
        db._wconn.execute("UPDATE param_sets SET active = 1")
    with pytest.raises(NotFound) as info:
        db.activate_param_set(99)
    assert (info.value.kind, info.value.id) == ("param_set", 99)
    with pytest.raises(Conflict, match="active"):
        db.delete_param_set(second.id)
    with pytest.raises(Conflict, match="child"):
        db.delete_param_set(first.id)
    db.delete_param_set(third.id)
    assert [p.id for p in db.list_param_sets()] == [first.id, second.id]


def test_activate_is_atomic_under_concurrency(db: Database) -> None:
    ids = [db.create_param_set(f"p{i}", {"i": i}, "manual").id for i in range(5)]
    seen: set[int] = set()
    stop = threading.Event()

    def reader() -> None:
        conn = sqlite3.connect(db.path)
        while not stop.is_set():
            seen.add(conn.execute("SELECT COUNT(*) FROM param_sets WHERE active = 1").fetchone()[0])
        conn.close()

    def switcher(offset: int) -> None:
        for k in range(40):
            db.activate_param_set(ids[(k + offset) % len(ids)])

    threads = [threading.Thread(target=reader) for _ in range(2)]
    workers = [threading.Thread(target=switcher, args=(i,)) for i in range(3)]
    for t in threads + workers:
        t.start()
    for t in workers:
        t.join()
    stop.set()
    for t in threads:
        t.join()
    assert seen == {1}


# -- paths, geometries, calibration, events ----------------------------------------------------


def test_path_versioning_and_soft_delete(db: Database) -> None:
    v1 = db.create_path("square", [{"x_m": 0.0}, {"x_m": 1.0}])
    v2 = db.update_path(v1.path_id, "square (wide)", [{"x_m": 0.0}, {"x_m": 2.0}])
    assert (v1.version, v2.version) == (1, 2)
    assert db.get_path(v1.path_id) == v2
    assert db.get_path(v1.path_id, version=1) == v1
    other = db.create_path("line", [])
    assert [p.path_id for p in db.list_paths()] == [v1.path_id, other.path_id]
    db.delete_path(v1.path_id)
    assert [p.path_id for p in db.list_paths()] == [other.path_id]
    assert len(db.list_paths(include_deleted=True)) == 2
    assert db.get_path(v1.path_id).deleted
    assert [v.name for v in db.path_versions(v1.path_id)] == ["square", "square (wide)"]
    for action in (lambda: db.update_path(v1.path_id, "x", []), lambda: db.delete_path(v1.path_id),
                   lambda: db.start_run("plan", path_id=v1.path_id)):
        with pytest.raises(Conflict, match="deleted"):
            action()
    with pytest.raises(NotFound):
        db.get_path(v1.path_id, version=3)


def test_geometry_calibration_and_events(db: Database) -> None:
    geom = db.create_geometry("atom-3", {"wheel_radius_m": 0.03, "angles_deg": [0, 120, 240]})
    assert db.list_geometries() == [geom] and db.get_geometry(geom.id) == geom
    cal = db.create_calibration_session({"moves": 12})
    ps = db.create_param_set("cal", {"k": 2.0}, "calibration", calibration_id=cal.id)
    done = db.update_calibration_session(cal.id, status="completed", result_param_set_id=ps.id,
                                         report={"rms_m": 0.002})
    assert (done.status.value, done.result_param_set_id, done.config) == ("completed", ps.id,
                                                                          {"moves": 12})
    run = db.start_run(RunKind.CALIBRATION, geometry_id=geom.id, calibration_session_id=cal.id)
    with pytest.raises(Conflict):
        db.delete_geometry(geom.id)
    with pytest.raises(Conflict):
        db.delete_calibration_session(cal.id)
    for i, kind in enumerate(["estop", "estop_clear", "fault", "link_down"]):
        db.add_event(kind, {"i": i}, run_id=run.id, t=100.0 + i)
    assert [e.t for e in db.list_events(since=100.5, limit=2)] == [102.0, 103.0]
    assert [e.kind.value for e in db.list_events(kind="fault")] == ["fault"]
    assert [e.detail["i"] for e in db.list_events(run_id=run.id)] == [0, 1, 2, 3]
    with pytest.raises(NotFound):
        db.add_event("run", run_id=999)


# -- runs --------------------------------------------------------------------------------------


def test_run_lifecycle_and_single_running_run(tmp_path: Path) -> None:
    ticks = iter(float(t) for t in range(1000, 2000))
    with open_database(tmp_path / "runs.db", clock=lambda: next(ticks)) as db:
        path = db.create_path("p", [[0, 0]])
        ps = db.create_param_set("p", {}, "manual")
        run = db.start_run("plan", path_id=path.path_id, param_set_id=ps.id, meta={"op": "a"},
                           sample_columns=["t_s", "x_m"])
        assert (run.status, run.path_version, run.ended_at, run.meta) == (
            RunStatus.RUNNING, 1, None, {"op": "a"})
        with pytest.raises(Conflict, match="still running"):
            db.start_run("jog")
        done = db.finish_run(run.id, "estopped", {"max_err_m": 0.01})
        assert done.status is RunStatus.ESTOPPED and done.metrics == {"max_err_m": 0.01}
        assert done.ended_at is not None and done.ended_at > done.started_at
        with pytest.raises(Conflict, match="not running"):
            db.finish_run(run.id, "completed")
        jog = db.start_run("jog")
        assert db.running_run() == jog
        assert [r.id for r in db.list_runs()] == [jog.id, run.id]
        assert [r.id for r in db.list_runs(kind="plan")] == [run.id]
        assert [r.id for r in db.list_runs(limit=1)] == [jog.id]
        with pytest.raises(NotFound):
            db.get_run(999)
        db.finish_run(jog.id, "aborted")
        with pytest.raises(NotFound) as info:
            db.start_run("experiment", geometry_id=5)
        assert (info.value.kind, info.value.id) == ("geometry", 5)
        assert db.running_run() is None and len(db.list_runs()) == 2  # nothing left behind


def test_mark_interrupted_runs_keeps_samples(tmp_path: Path) -> None:
    path = tmp_path / "crash.db"
    with open_database(path) as db:
        run = db.start_run("jog", sample_columns=["t_s", "v"])
        db.append_samples(run.id, np.ones((30, 2)))
    with open_database(path) as db:
        assert db.mark_interrupted_runs() == [run.id]
        assert db.mark_interrupted_runs() == []
        got = db.get_run(run.id)
        # Its end is its last stored sample (t = 1 s after the start).
        assert (got.status, got.ended_at) == (RunStatus.INTERRUPTED, got.started_at + 1.0)
        assert db.sample_count(run.id) == 30
        db.start_run("jog")  # no longer blocked


# -- samples and the writer --------------------------------------------------------------------


def test_sample_round_trip_bit_exact(tmp_path: Path) -> None:
    db = open_database(tmp_path / "samples.db")
    writer = SampleWriter(db, flush_interval_s=5.0, chunk_rows=7)
    any_float = st.floats(width=64)  # NaN (missing), inf, -0.0, subnormals in data columns

    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.integers(1, 6).flatmap(lambda c: st.lists(
        hnp.arrays(np.float64, st.tuples(st.integers(0, 25), st.just(c)), elements=any_float),
        min_size=1, max_size=5)), st.booleans())
    def check(blocks: list[np.ndarray], as_rows: bool) -> None:
        for block in blocks:  # the time column must be finite
            block[:, 0] = np.where(np.isfinite(block[:, 0]), block[:, 0], 1.5)
        ncols = blocks[0].shape[1]
        run = db.start_run("experiment", sample_columns=[f"c{i}" for i in range(ncols)])
        for block in blocks:
            for row in (block if as_rows else [block]):
                if row.size:
                    writer.append(run.id, row.tolist() if as_rows else row)
        writer.flush()
        db.finish_run(run.id, "completed")
        table = db.load_samples(run.id)
        expected = np.concatenate(blocks)
        assert table.data.shape == expected.shape and not table.data.flags.writeable
        assert table.data.tobytes() == expected.tobytes()
        assert all(c.n <= 7 for c in db.sample_chunks(run.id))
        assert db.sample_count(run.id) == len(expected)

    check()
    db.close()


def test_chunking_and_chunk_index(db: Database) -> None:
    writer = SampleWriter(db, flush_interval_s=5.0)
    run = db.start_run("experiment", sample_columns=["t_s", "x_m"])
    data = np.column_stack([np.arange(2500) * 0.01, np.arange(2500.0)])
    writer.append(run.id, data)
    for row in data[:1700]:  # one row per append (the writer's fast path)
        writer.append(run.id, row)
    writer.flush()
    chunks = db.sample_chunks(run.id)
    assert [c.n for c in chunks] == [1000, 1000, 1000, 1000, 200]
    assert [c.t0 for c in chunks] == [0.0, 10.0, 20.0, 5.0, 15.0]
    assert db.load_samples(run.id).column("x_m")[2500:].tolist() == data[:1700, 1].tolist()
    db.finish_run(run.id, "completed")
    assert db.load_samples(db.start_run("jog", sample_columns=["t"]).id).data.shape == (0, 1)


def test_writer_commits_within_interval_without_flush(db: Database) -> None:
    run = db.start_run("jog", sample_columns=["t_s", "v_m_s"])
    appended_at = time.monotonic()
    db.append_samples(run.id, np.column_stack([np.arange(250.0), np.full(250, np.nan)]))
    with open_database(db.path) as other:
        if time.monotonic() - appended_at < 0.8 * FLUSH_INTERVAL_S:
            assert other.sample_count(run.id) == 0  # still buffered: the timer commits
        time.sleep(FLUSH_INTERVAL_S + 0.1 - (time.monotonic() - appended_at))
        assert other.sample_count(run.id) == 250
        assert np.isnan(other.load_samples(run.id).column("v_m_s")).all()  # NaN = missing
    with pytest.raises(Conflict):
        SampleWriter(db)  # one writer per database


def test_writer_commit_failure_reaches_the_caller(db: Database) -> None:
    run = db.start_run("jog", sample_columns=["t_s", "v"])
    writer = SampleWriter(db, flush_interval_s=5.0)
    db._wconn.execute("CREATE TEMP TRIGGER full BEFORE INSERT ON samples"
                      " BEGIN SELECT RAISE(ABORT, 'disk full'); END")
    writer.append(run.id, [0.0, 1.0])
    with pytest.raises(StorageError, match="disk full"):
        writer.flush()
    db._wconn.execute("DROP TRIGGER full")
    writer.append(run.id, [1.0, 2.0])  # the thread survived; the failed rows were dropped
    writer.flush()
    assert db.load_samples(run.id).data.tolist() == [[1.0, 2.0]]
    with pytest.raises(InvalidRecord, match="flush_interval_s"):
        SampleWriter(db, flush_interval_s=0)


def test_concurrent_readers_during_ingest(db: Database) -> None:
    run = db.start_run("experiment", sample_columns=["t", "a", "b"])
    writer = SampleWriter(db, flush_interval_s=0.05, chunk_rows=100)
    errors: list[BaseException] = []
    stop = threading.Event()

    def reader() -> None:
        try:
            while not stop.is_set():
                n = db.load_samples(run.id).data.shape[0]
                assert n % 10 == 0 and db.list_runs()[0].id == run.id
        except BaseException as exc:
            errors.append(exc)

    readers = [threading.Thread(target=reader) for _ in range(3)]
    for t in readers:
        t.start()
    data = np.random.default_rng(1).standard_normal((5000, 3))
    for i in range(0, 5000, 10):
        writer.append(run.id, data[i : i + 10])
        if i % 500 == 0:
            time.sleep(0.01)
    writer.flush()
    stop.set()
    for t in readers:
        t.join()
    assert errors == []
    assert db.load_samples(run.id).data.tobytes() == data.tobytes()


CHILD = """
import sys, time
import numpy as np
from omniball.server.storage import SampleWriter, open_database
db = open_database(sys.argv[1])
run = db.start_run("experiment", sample_columns=["t_s", "seq", "x"])
writer = SampleWriter(db)
print(run.id, flush=True)
seq = 0
while True:
    block = np.empty((10, 3))
    block[:, 0] = time.time()
    block[:, 1] = np.arange(seq, seq + 10)
    block[:, 2] = np.sin(block[:, 1])
    writer.append(run.id, block)
    seq += 10
    time.sleep(0.01)
"""


def test_sigkill_loses_at_most_the_last_interval(tmp_path: Path) -> None:
    path = tmp_path / "killed.db"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE)
    lags: list[float] = []
    try:
        assert proc.stdout is not None
        run_id = int(proc.stdout.readline())
        ready_at = time.monotonic()
        with open_database(path) as watcher:  # a second connection, as the UI would have
            time.sleep(0.6)
            while time.monotonic() - ready_at < 1.5:
                data = watcher.load_samples(run_id).data
                lags.append(time.time() - data[-1, 0])
                time.sleep(0.05)
        killed_at = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
    assert max(lags) <= 0.6, lags  # committed rows never lag more than the interval (+ margin)
    with open_database(path) as db:
        assert db.mark_interrupted_runs() == [run_id]
        assert db.get_run(run_id).status is RunStatus.INTERRUPTED
        data = db.load_samples(run_id).data
        assert data.shape[0] == db.sample_count(run_id) > 0
        assert data[:, 1].tolist() == list(range(data.shape[0]))  # a gap-free prefix
        assert data[-1, 0] >= killed_at - 0.6  # everything older than 0.6 s survived


# -- validation --------------------------------------------------------------------------------

NAN = float("nan")
INVALID: list[tuple[str, Callable[[Database, int], Any]]] = [
    ("name", lambda db, r: db.create_param_set("", {}, "manual")),
    ("name", lambda db, r: db.create_geometry("x" * 201, {})),
    ("params", lambda db, r: db.create_param_set("p", [1.0], "manual")),  # type: ignore[arg-type]
    ("params.lin.accel_m_s2", lambda db, r: db.create_param_set(
        "p", {"lin": {"accel_m_s2": NAN}}, "manual")),
    ("params.1", lambda db, r: db.create_param_set("p", {1: 2}, "manual")),  # type: ignore[dict-item]
    ("params.f", lambda db, r: db.create_param_set("p", {"f": object()}, "manual")),
    ("provenance", lambda db, r: db.create_param_set("p", {}, "guessed")),
    ("calibration_id", lambda db, r: db.create_param_set("p", {}, "calibration")),
    ("parent_id", lambda db, r: db.create_param_set("p", {}, "manual", parent_id=True)),
    ("waypoints[1][0]", lambda db, r: db.create_path("p", [[0.0, 0.0], [float("inf"), 0.0]])),
    ("waypoints", lambda db, r: db.create_path("p", "abc")),
    ("kind", lambda db, r: db.start_run("walk")),
    ("sample_columns", lambda db, r: db.start_run("jog", sample_columns=["t", "t"])),
    ("path_id", lambda db, r: db.start_run("plan")),
    ("status", lambda db, r: db.finish_run(r, "running")),
    ("metrics.err", lambda db, r: db.finish_run(r, "completed", {"err": NAN})),
    ("kind", lambda db, r: db.add_event("boom")),
    ("t", lambda db, r: db.add_event("fault", t=NAN)),
    ("limit", lambda db, r: db.list_runs(limit=0)),
    ("rows", lambda db, r: db.append_samples(r, np.zeros((3, 3)))),
    ("rows", lambda db, r: db.append_samples(r, [NAN, 1.0])),  # time column
    ("rows", lambda db, r: db.append_samples(r, np.array([[0.0, 1.0], [float("inf"), 0.0]]))),
    ("rows", lambda db, r: db.append_samples(r, ["a", "b"])),
    ("run_id", lambda db, r: db.append_samples(-1, [1.0, 2.0])),
    ("status", lambda db, r: db.create_calibration_session({}, status="done")),
]


@pytest.mark.parametrize(("field", "call"), INVALID)
def test_invalid_input_names_field_and_writes_nothing(
    db: Database, field: str, call: Callable[[Database, int], Any]
) -> None:
    run = db.start_run("jog", sample_columns=["t_s", "v"])
    db.flush_samples()
    before = _counts(db.path)
    with pytest.raises(InvalidRecord) as info:
        call(db, run.id)
    assert info.value.field == field and isinstance(info.value, ValueError)
    db.flush_samples()
    assert _counts(db.path) == before
    assert db.get_run(run.id).status is RunStatus.RUNNING


def test_failure_mid_transaction_rolls_back(db: Database) -> None:
    db._wconn.execute("CREATE TEMP TRIGGER fail BEFORE INSERT ON path_versions"
                      " BEGIN SELECT RAISE(ABORT, 'injected'); END")
    with pytest.raises(Conflict, match="injected"):
        db.create_path("p", [])  # the paths row was inserted first, then rolled back
    assert _counts(db.path)["paths"] == 0


def test_closed_database_refuses_calls(tmp_path: Path) -> None:
    db = open_database(tmp_path / "c.db")
    db.close()
    db.close()
    with pytest.raises(StorageError, match="closed"):
        db.list_runs()
    with pytest.raises(InvalidRecord):
        open_database(":memory:")
    with pytest.raises(StorageError, match="cannot open"):
        open_database(tmp_path / "missing-dir" / "x.db")


def test_compact_samples_recuts_short_chunks_bit_exactly(db: Database) -> None:
    run = db.start_run("experiment", sample_columns=["t_s", "x"])
    data = np.column_stack([np.arange(2345) * 0.01, np.random.default_rng(3).standard_normal(2345)])
    data[5, 1] = np.nan  # a missing value survives the re-cut
    for i in range(0, 2345, 25):  # one short chunk per commit, as a streaming run stores them
        db.append_samples(run.id, data[i : i + 25])
        db.flush_samples()
    assert len(db.sample_chunks(run.id)) == 94
    with pytest.raises(Conflict):
        db.compact_samples(run.id)  # still running
    db.finish_run(run.id, "completed")
    assert db.compact_samples(run.id) == 3
    assert [c.n for c in db.sample_chunks(run.id)] == [1000, 1000, 345]
    assert [c.t0 for c in db.sample_chunks(run.id)] == [0.0, 10.0, 20.0]
    assert db.load_samples(run.id).data.tobytes() == data.tobytes()
    assert db.compact_samples(run.id) == 3  # nothing left to do
    empty = db.start_run("jog", sample_columns=["t_s"])
    db.finish_run(empty.id, "aborted")
    assert db.compact_samples(empty.id) == 0
