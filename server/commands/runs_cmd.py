"""``omniball runs list | show ID | export ID --format csv|mcap [-o FILE]`` on the console's database."""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

from omniball.server.commands.args import open_db, record_id
from omniball.server.errors import UsageError, setting_error
from omniball.server.export import run_csv, run_mcap
from omniball.server.settings import Settings, SettingsError, load_settings
from omniball.server.storage import Database, NotFound, Run, StorageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--db", default="omniball.db", help="SQLite file (default omniball.db)")
    rs = p.add_subparsers(dest="runs_command", required=True, parser_class=type(p))
    ls = rs.add_parser("list", help="list runs, newest first")
    ls.add_argument("--limit", type=int, default=50)
    ls.add_argument("--json", action="store_true")
    sh = rs.add_parser("show", help="metadata and metrics of one run")
    sh.add_argument("id", type=record_id)
    ex = rs.add_parser("export", help="export a run's samples")
    ex.add_argument("id", type=record_id)
    ex.add_argument("--format", choices=["csv", "mcap"], default="csv")
    ex.add_argument(
        "--mcap", action="store_const", const="mcap", dest="format", help="same as --format mcap (Foxglove)"
    )
    ex.add_argument(
        "-o", "--output", help="output file (default omniball-run-ID.FORMAT; '-' = stdout for csv)"
    )
    p.set_defaults(handler=run)


def _when(t: float | None) -> str:
    return "-" if t is None else dt.datetime.fromtimestamp(t).strftime("%Y-%m-%d %H:%M:%S")


def run(args: argparse.Namespace) -> int:
    if not Path(args.db).exists():
        raise UsageError(f"--db = {args.db!r}: file not found")
    db = open_db(args.db)
    try:
        return _run(args, db)
    except StorageError as exc:
        raise UsageError(setting_error("--db", args.db, exc)) from None
    finally:
        db.close()


def _run(args: argparse.Namespace, db: Database) -> int:
    if args.runs_command == "list":
        return _list(args, db)
    try:
        r = db.get_run(args.id)
    except NotFound:
        raise UsageError(f"run id = {args.id}: no such run") from None
    if args.runs_command == "show":
        return _show(db, r)
    return _export(args, db, r)


def _list(args: argparse.Namespace, db: Database) -> int:
    if not 1 <= args.limit <= 100000:
        raise UsageError(f"--limit = {args.limit}: must be within [1, 100000]")
    runs = db.list_runs(limit=args.limit)
    if args.json:
        rows = [
            {
                "id": r.id,
                "kind": r.kind.value,
                "status": r.status.value,
                "started_at": r.started_at,
                "ended_at": r.ended_at,
                "metrics": r.metrics,
            }
            for r in runs
        ]
        print(json.dumps(rows, indent=2))
        return 0
    print(
        f"{'id':>5}  {'kind':<11} {'status':<11} {'started':<19}  {'dur s':>7}  "
        f"{'final err m':>11}  {'final err °':>11}"
    )
    nan = float("nan")
    for r in runs:
        m = r.metrics
        print(
            f"{r.id:>5}  {r.kind.value:<11} {r.status.value:<11} {_when(r.started_at):<19}  "
            f"{m.get('duration_s', nan):7.2f}  {m.get('final_position_error_m', nan):11.4f}  "
            f"{m.get('final_heading_error_deg', nan):11.3f}"
        )
    return 0


def _show(db: Database, r: Run) -> int:
    out = {
        "id": r.id,
        "kind": r.kind.value,
        "status": r.status.value,
        "started_at": _when(r.started_at),
        "ended_at": _when(r.ended_at),
        "path_id": r.path_id,
        "path_version": r.path_version,
        "param_set_id": r.param_set_id,
        "geometry_id": r.geometry_id,
        "samples": db.sample_count(r.id),
        "metrics": r.metrics,
        "meta": {k: v for k, v in r.meta.items() if k != "waypoints"},
        "waypoints": r.meta.get("waypoints"),
    }
    print(json.dumps(out, indent=2))
    return 0


def _arena_half_size_m() -> float:
    """The arena drawn in the export's scene: the console's setting (OMNIBALL_CONFIG, env)."""
    try:
        return load_settings({}).arena_half_size_m
    except SettingsError:
        return Settings().arena_half_size_m


def _export(args: argparse.Namespace, db: Database, r: Run) -> int:
    table = db.load_samples(r.id)
    dest = args.output or f"omniball-run-{r.id}.{args.format}"
    if args.format == "csv":
        text = run_csv(table)
        if dest == "-":
            sys.stdout.write(text)
            return 0
        data = text.encode()
    else:
        if dest == "-":
            raise UsageError("-o - : MCAP is binary; give a file name")
        data = run_mcap(db, r, table, arena_half_size_m=_arena_half_size_m())
    try:
        Path(dest).write_bytes(data)
    except OSError as exc:
        raise UsageError(f"-o = {dest!r}: cannot write: {exc.strerror}") from None
    print(f"wrote {dest} ({len(table.data)} samples, {len(data)} bytes)")
    return 0
