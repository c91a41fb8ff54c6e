"""Storage benchmark: sample ingest through the SampleWriter and load of a whole run.

Prints (one line each, medians over ``--rounds``):
  * ingest samples/s through the writer, in blocks of ``--block`` rows and one row per append,
    from the first append until ``flush()`` returns (everything committed);
  * ``load_samples`` time of the run (target <= 30 ms for 360k samples x 20 columns);
  * the row-per-sample reference in the same process: a table of REAL columns with an index on
    (run_id, t), ``executemany`` 1000 rows per commit, read back by ``fetchall`` -> ``np.array``;
  * disk bytes per sample of both layouts.
Run: ``.venv/bin/python bench/storage_bench.py --samples 360000``.
"""

from __future__ import annotations

import argparse
import sqlite3
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt
from omniball.server.storage import Database, SampleWriter, open_database


def _columns(ncols: int) -> list[str]:
    return ["t_s", *(f"c{i}" for i in range(1, ncols))]


def _data(samples: int, ncols: int) -> npt.NDArray[np.float64]:
    rng = np.random.default_rng(7)
    data = rng.standard_normal((samples, ncols))
    data[:, 0] = np.arange(samples) * 0.005
    return data


def _ingest(db: Database, data: npt.NDArray[np.float64], block: int) -> tuple[int, float]:
    run = db.start_run("experiment", sample_columns=_columns(data.shape[1]))
    writer = db.sample_writer()
    start = time.perf_counter()
    if block == 1:
        rows = data.tolist()  # a producer hands over Python rows, one per tick
        start = time.perf_counter()
        for row in rows:
            writer.append(run.id, row)
    else:
        for i in range(0, data.shape[0], block):
            writer.append(run.id, data[i : i + block])
    writer.flush()
    elapsed = time.perf_counter() - start
    db.finish_run(run.id, "completed")
    return run.id, elapsed


def _median_time(fn: Callable[[], object], rounds: int) -> float:
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _row_reference(
    path: Path, data: npt.NDArray[np.float64], rounds: int
) -> tuple[float, float, int]:
    """(ingest s, load s, bytes) of a row-per-sample table on its own file, same pragmas."""
    ncols = data.shape[1]
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA journal_mode = WAL")
    conn.execute("PRAGMA synchronous = NORMAL")
    cols = ", ".join(f"c{i} REAL NOT NULL" for i in range(1, ncols))
    conn.execute(f"CREATE TABLE rows (run_id INTEGER NOT NULL, t REAL NOT NULL, {cols})")
    conn.execute("CREATE INDEX rows_run_t ON rows (run_id, t)")
    marks = ", ".join("?" * (ncols + 1))
    rows = [(1, *r) for r in data.tolist()]
    start = time.perf_counter()
    for i in range(0, len(rows), 1000):
        conn.execute("BEGIN")
        conn.executemany(f"INSERT INTO rows VALUES ({marks})", rows[i : i + 1000])
        conn.execute("COMMIT")
    ingest_s = time.perf_counter() - start
    select = "SELECT " + ", ".join(["t"] + [f"c{i}" for i in range(1, ncols)])
    select += " FROM rows WHERE run_id = 1 ORDER BY t"

    def load() -> npt.NDArray[np.float64]:
        out = np.array(conn.execute(select).fetchall(), dtype=np.float64)
        if out.shape != data.shape:
            raise RuntimeError("reference read back the wrong shape")
        return out

    load_s = _median_time(load, rounds)
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.execute("VACUUM")
    conn.close()
    return ingest_s, load_s, path.stat().st_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=360_000)
    parser.add_argument("--columns", type=int, default=20)
    parser.add_argument("--block", type=int, default=100, help="rows per append (block mode)")
    parser.add_argument("--row-samples", type=int, default=100_000, help="rows in row mode")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    data = _data(args.samples, args.columns)

    with tempfile.TemporaryDirectory(prefix="omniball-bench-") as tmp:
        db = open_database(Path(tmp) / "bench.db")
        SampleWriter(db)
        ingest = [_ingest(db, data, args.block) for _ in range(args.rounds)]
        block_rate = statistics.median(args.samples / s for _, s in ingest)
        row_data = data[: args.row_samples]
        row_runs = [_ingest(db, row_data, 1) for _ in range(max(1, args.rounds // 2))]
        row_rate = statistics.median(row_data.shape[0] / s for _, s in row_runs)
        run_id = ingest[0][0]
        table = db.load_samples(run_id)
        if not np.array_equal(table.data, data):
            raise RuntimeError("load_samples did not return the ingested data bit-exactly")
        blob_load_s = _median_time(lambda: db.load_samples(run_id), args.rounds)
        chunks = len(db.sample_chunks(run_id))
        db.close()
        conn = sqlite3.connect(Path(tmp) / "bench.db")
        (blob_bytes,) = conn.execute(
            "SELECT SUM(LENGTH(data)) FROM samples WHERE run_id = ?", (run_id,)
        ).fetchone()
        conn.close()
        ref_ingest_s, ref_load_s, ref_bytes = _row_reference(
            Path(tmp) / "rows.db", data, max(1, args.rounds // 2)
        )

    n, c = args.samples, args.columns
    print(f"samples={n} columns={c} rounds={args.rounds}")
    print(f"writer ingest, blocks of {args.block}: {block_rate / 1e3:8.0f} k samples/s (>= 100k)")
    print(f"writer ingest, 1 row per append:  {row_rate / 1e3:8.0f} k samples/s")
    print(f"load_samples ({n} x {c}, {chunks} chunks): {blob_load_s * 1e3:8.1f} ms (<= 30 ms)")
    print(f"row table ingest (executemany 1000/commit): {n / ref_ingest_s / 1e3:8.0f} k samples/s")
    print(f"row table load (fetchall -> np.array): {ref_load_s * 1e3:8.1f} ms")
    print(f"load ratio rows/blob: {ref_load_s / blob_load_s:8.1f}x")
    print(f"bytes/sample: blob payload {blob_bytes / n:.0f}, row table file {ref_bytes / n:.0f}")


if __name__ == "__main__":
    main()
