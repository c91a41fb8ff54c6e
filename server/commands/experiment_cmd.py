"""``omniball experiment rotate90|line3m|lpath|PATH``: one of the paper's experiments (§VI), or
any path, repeated N times on the simulated robot (lockstep virtual clock), every run stored;
prints the paper-style table of final errors (mean ± sd)."""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

from drivers.sim.truth import DEFAULT_TRUTH_PRESET, TRUTH_PRESETS
from planner.geometry import PRESETS, preset
from planner.waypoints import Waypoint, waypoints_from_json
from server.commands.simulate_cmd import load_truth
from server.errors import UsageError
from server.experiments import EXPERIMENTS, ensure_param_set, format_table, model_from_json, run_experiment
from server.inputs import load_json_file
from server.storage import Database, NotFound, StorageError, open_database

MAX_REPEAT = 1000


def register(sub: argparse._SubParsersAction[Any]) -> None:
    p = sub.add_parser("experiment", help="run a paper experiment (or a path) N times on the simulated robot")
    p.add_argument(
        "experiment",
        help=f"{' | '.join(EXPERIMENTS)} | all (the three) | a waypoints JSON file | path:ID (a stored path)",
    )
    p.add_argument("--repeat", type=int, default=5, help="runs (default 5, as in the paper)")
    p.add_argument("--closed-loop", action="store_true", help="close the loop on the camera pose")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--db", default="omniball.db", help="SQLite file (default omniball.db; created if missing)"
    )
    truth = p.add_mutually_exclusive_group()
    truth.add_argument("--truth", help="true-robot JSON file (TruthParams edge form)")
    truth.add_argument(
        "--preset", choices=TRUTH_PRESETS, default=None, help=f"default {DEFAULT_TRUTH_PRESET}"
    )
    p.add_argument("--seed", type=int, default=None, help="noise seed of the first run (then +1 per run)")
    p.add_argument("--geometry", default="diamond-4", choices=sorted(PRESETS), help="planner geometry")
    p.set_defaults(handler=run)


def open_db(path: str) -> Database:
    try:
        return open_database(path)
    except StorageError as exc:
        raise UsageError(f"--db = {path!r}: {exc}") from None


def resolve_waypoints(db: Database, spec: str) -> tuple[str, tuple[Waypoint, ...]]:
    """An experiment name, ``path:ID`` of a stored path, or a waypoints JSON file."""
    if spec in EXPERIMENTS:
        return spec, EXPERIMENTS[spec]
    m = re.fullmatch(r"path:(\d+)", spec)
    if m:
        try:
            stored = db.get_path(int(m.group(1)))
        except (NotFound, StorageError) as exc:
            raise UsageError(f"experiment = {spec!r}: {exc}") from None
        return f"path {stored.path_id} v{stored.version} ({stored.name})", waypoints_from_json(
            stored.waypoints
        )
    if not Path(spec).exists():
        raise UsageError(
            f"experiment = {spec!r}: not one of {list(EXPERIMENTS)}, a stored path:ID or an existing file"
        )
    return Path(spec).stem, waypoints_from_json(load_json_file(spec, "experiment"))


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.repeat <= MAX_REPEAT:
        raise UsageError(f"--repeat = {args.repeat!r}: must be within [1, {MAX_REPEAT}]")
    truth = load_truth(args)
    geometry = preset(args.geometry)
    if geometry.motor_count != truth.motor_count:
        raise UsageError(
            f"--geometry = {args.geometry!r}: has {geometry.motor_count} motors, "
            f"the simulated robot {truth.motor_count}"
        )
    db = open_db(args.db)
    try:
        targets = (
            list(EXPERIMENTS.items())
            if args.experiment == "all"
            else [resolve_waypoints(db, args.experiment)]
        )
        active = ensure_param_set(db)
        model = model_from_json(active.params, geometry)
        summaries = [
            run_experiment(
                db,
                name,
                waypoints,
                model,
                truth,
                repeat=args.repeat,
                closed_loop=args.closed_loop,
                seed=truth.seed,
                param_set_id=active.id,
            )
            for name, waypoints in targets
        ]
    except StorageError as exc:
        raise UsageError(f"--db = {args.db!r}: {exc}") from None
    finally:
        db.close()
    if args.json:
        head = {"truth": truth.name, "param_set_id": active.id, "param_set": active.name}
        body = (
            {"experiments": [s.to_json() for s in summaries]}
            if len(summaries) > 1
            else summaries[0].to_json()
        )
        json.dump({**head, **body}, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(f"parameter set {active.id} ({active.name}, {active.provenance.value})")
    print(format_table(summaries, truth.name))
    for s in summaries:
        if s.time_optimal_s > 0 and s.planned_s > s.time_optimal_s + 1e-6:
            gap = 100.0 * (s.planned_s / s.time_optimal_s - 1.0)
            print(
                f"{s.name}: planned {s.planned_s:.3f} s; the same legs at the same limits take at least "
                f"{s.time_optimal_s:.3f} s (heading turned while driving, rest at corners): +{gap:.1f} %"
            )
    ids = [r.run_id for s in summaries for r in s.runs]
    print(f"stored runs {ids[0]}..{ids[-1]} (kind experiment) in {args.db}")
    return 0
