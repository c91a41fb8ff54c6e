"""``omniball experiment rotate90|line3m|lpath|PATH``: one of the paper's experiments (§VI), or
any path, repeated N times on the simulated robot's virtual clock (default) or, with
``--live``, on the configured robot in real time; every run stored; prints the paper-style
table of final errors (mean ± sd)."""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

from omniball.drivers.sim.truth import DEFAULT_TRUTH_PRESET, TRUTH_PRESETS
from omniball.planner.geometry import PRESETS, preset
from omniball.planner.waypoints import Waypoint, waypoints_from_json
from omniball.server.commands.args import open_db, record_id
from omniball.server.commands.live import add_live_flags, check_live_flags, live_session, settings_arena
from omniball.server.commands.simulate_cmd import geometry_for, load_truth
from omniball.server.errors import UsageError
from omniball.server.inputs import load_json_file
from omniball.server.lab.executors import Cancelled, Executor, ExecutorError, LockstepExecutor
from omniball.server.lab.experiments import (
    EXPERIMENTS,
    ExperimentRun,
    ExperimentSpec,
    ensure_param_set,
    format_table,
    run_experiments,
)
from omniball.server.lab.parallel import default_jobs
from omniball.server.lab.robot_model import model_from_json
from omniball.server.storage import Database, NotFound, StorageError

MAX_REPEAT = 1000
MAX_JOBS = 256


def add_arguments(p: argparse.ArgumentParser) -> None:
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
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="virtual runs simulated at once, one process each (default: one per core; 1: one after "
        "the other); the stored runs are the same",
    )
    add_live_flags(p)
    p.set_defaults(handler=run)


@contextlib.contextmanager
def executor_for(args: argparse.Namespace, db: Database, jobs: int = 1) -> Iterator[tuple[Executor, str]]:
    """The virtual clock on the truth of --preset/--truth (``jobs`` runs at once), or with
    --live the configured robot; and its name for the table."""
    if args.live:
        with live_session(args, db) as (_service, live):
            yield live, live.label
        return
    truth = load_truth(args)
    geometry_for(args.geometry, truth)
    yield LockstepExecutor(truth, settings_arena(), jobs=jobs), f"truth {truth.name} (virtual clock)"


def jobs_of(args: argparse.Namespace) -> int:
    """--jobs: an integer within [1, MAX_JOBS], by default the number of cores; not with --live
    (one robot runs one run at a time)."""
    if args.jobs is None:
        return min(default_jobs(), MAX_JOBS)
    if args.live:
        raise UsageError(
            f"--jobs = {args.jobs!r}: only on the virtual clock (a live robot runs one at a time)"
        )
    if not 1 <= args.jobs <= MAX_JOBS:
        raise UsageError(f"--jobs = {args.jobs!r}: must be within [1, {MAX_JOBS}]")
    return int(args.jobs)


def resolve_waypoints(db: Database, spec: str) -> tuple[str, tuple[Waypoint, ...], bool]:
    """An experiment name, ``path:ID`` of a stored path, or a waypoints JSON file; and whether
    its waypoints are relative (the paper's experiments: from where the robot stands) rather
    than world coordinates (paths)."""
    if spec in EXPERIMENTS:
        return spec, EXPERIMENTS[spec], True
    m = re.fullmatch(r"path:(\d+)", spec)
    if m:
        try:
            stored = db.get_path(record_id(m.group(1)))
        except argparse.ArgumentTypeError as exc:
            raise UsageError(f"experiment = {spec!r}: path id {exc}") from None
        except (NotFound, StorageError) as exc:
            raise UsageError(f"experiment = {spec!r}: {exc}") from None
        name = f"path {stored.path_id} v{stored.version} ({stored.name})"
        return name, waypoints_from_json(stored.waypoints), False
    if not Path(spec).exists():
        raise UsageError(
            f"experiment = {spec!r}: not one of {list(EXPERIMENTS)}, a stored path:ID or an existing file"
        )
    return Path(spec).stem, waypoints_from_json(load_json_file(spec, "experiment")), False


def _progress(repeat: int) -> Callable[[str, ExperimentRun], None]:
    """One line per finished run on stderr (a live run takes seconds each)."""
    done: dict[str, int] = {}

    def show(name: str, r: ExperimentRun) -> None:
        done[name] = done.get(name, 0) + 1
        print(
            f"[{name} {done[name]}/{repeat}] run {r.run_id}: position {r.position_error_m * 100:.2f} cm, "
            f"heading {r.heading_error_deg:+.2f}°",
            file=sys.stderr,
        )

    return show


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.repeat <= MAX_REPEAT:
        raise UsageError(f"--repeat = {args.repeat!r}: must be within [1, {MAX_REPEAT}]")
    check_live_flags(args)
    jobs = jobs_of(args)
    db = open_db(args.db)
    try:
        specs = (
            [ExperimentSpec(name, wps) for name, wps in EXPERIMENTS.items()]
            if args.experiment == "all"
            else [ExperimentSpec(*resolve_waypoints(db, args.experiment))]
        )
        active = ensure_param_set(db)
        model = model_from_json(active.params, preset(args.geometry))
        with executor_for(args, db, jobs) as (executor, robot):
            seed = args.seed if args.seed is not None else 0
            if isinstance(executor, LockstepExecutor):
                seed = executor.truth.seed
            summaries = run_experiments(
                db, specs, model, executor, repeat=args.repeat, closed_loop=args.closed_loop, seed=seed,
                param_set_id=active.id, on_run=None if args.json else _progress(args.repeat),
            )  # fmt: skip
    except StorageError as exc:
        raise UsageError(f"--db = {args.db!r}: {exc}") from None
    except ExecutorError as exc:
        raise UsageError(f"experiment {args.experiment!r}: {exc}") from None
    except (Cancelled, KeyboardInterrupt):
        print("interrupted: the robot was stopped; runs so far are stored", file=sys.stderr)
        return 130
    finally:
        db.close()
    if args.json:
        head = {"robot": robot, "param_set_id": active.id, "param_set": active.name}
        body = (
            {"experiments": [s.to_json() for s in summaries]}
            if len(summaries) > 1
            else summaries[0].to_json()
        )
        json.dump({**head, **body}, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(f"parameter set {active.id} ({active.name}, {active.provenance.value})")
    print(format_table(summaries, robot))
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
