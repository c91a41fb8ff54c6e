"""``omniball calibrate``: the paper's iterative empirical calibration (Table I) on the simulated
robot's virtual clock, or with ``--live`` on the configured robot in real time, from the
active parameter set; stores the session, its runs and a new parameter set,
prints the convergence and the diff, and activates the new set with ``--accept`` (or when the
operator says so at the prompt)."""

from __future__ import annotations

import argparse
import json
import sys

from omniball.drivers.sim.truth import DEFAULT_TRUTH_PRESET, TRUTH_PRESETS
from omniball.planner.geometry import PRESETS
from omniball.server.calibration.config import CalibrationConfig, CalibrationProgress, CalibrationResult
from omniball.server.calibration.procedure import accept_calibration, reject_calibration, run_calibration
from omniball.server.commands.args import open_db
from omniball.server.commands.experiment_cmd import executor_for
from omniball.server.commands.live import add_live_flags, check_live_flags
from omniball.server.commands.simulate_cmd import load_truth
from omniball.server.errors import UsageError
from omniball.server.lab.executors import Cancelled, ExecutorError
from omniball.server.lab.experiments import EXPERIMENTS
from omniball.server.storage import StorageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--experiments", default=",".join(EXPERIMENTS), help="comma-separated validation experiments"
    )
    p.add_argument("--repeat", type=int, default=5, help="runs per experiment and probe per iteration")
    p.add_argument("--probe-repeat", type=int, default=None, help="probe runs per DOF (default --repeat)")
    p.add_argument("--max-iterations", type=int, default=5)
    p.add_argument("--threshold-cm", type=float, default=2.0, help="position residual to stop at")
    p.add_argument("--threshold-deg", type=float, default=1.0, help="heading residual to stop at")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--db", default="omniball.db", help="SQLite file (default omniball.db; created if missing)"
    )
    p.add_argument("--accept", action="store_true", help="activate the new parameter set")
    truth = p.add_mutually_exclusive_group()
    truth.add_argument("--truth", help="true-robot JSON file (TruthParams edge form)")
    truth.add_argument(
        "--preset", choices=TRUTH_PRESETS, default=None, help=f"default {DEFAULT_TRUTH_PRESET}"
    )
    p.add_argument("--seed", type=int, default=None, help="base noise seed (default: the truth's)")
    p.add_argument("--geometry", default="diamond-4", choices=sorted(PRESETS), help="planner geometry")
    add_live_flags(p)
    p.set_defaults(handler=run)


def _config(args: argparse.Namespace) -> CalibrationConfig:
    names = tuple(e.strip() for e in args.experiments.split(",") if e.strip())
    for n in names:
        if n not in EXPERIMENTS:
            raise UsageError(f"--experiments = {args.experiments!r}: {n!r} is not one of {list(EXPERIMENTS)}")
    truth = None if args.live else load_truth(args)
    checks = (
        ("--repeat", args.repeat, 1, 100),
        ("--max-iterations", args.max_iterations, 1, 50),
        ("--threshold-cm", args.threshold_cm, 1e-6, 1000.0),
        ("--threshold-deg", args.threshold_deg, 1e-6, 180.0),
    )
    for flag, value, lo, hi in checks:
        if not lo <= value <= hi:
            raise UsageError(f"{flag} = {value!r}: must be within [{lo:g}, {hi:g}]")
    if args.probe_repeat is not None and not 1 <= args.probe_repeat <= 100:
        raise UsageError(f"--probe-repeat = {args.probe_repeat!r}: must be within [1, 100]")
    return CalibrationConfig(
        experiments=names, repeat=args.repeat, probe_repeat=args.probe_repeat,
        max_iterations=args.max_iterations, threshold_m=args.threshold_cm / 100.0,
        threshold_deg=args.threshold_deg, truth=truth, seed=truth.seed if truth else 0,
        geometry=args.geometry,
    )  # fmt: skip


def _progress(p: CalibrationProgress) -> None:
    res = "" if p.residual_m is None else f"  residual {p.residual_m * 100:.2f} cm {p.residual_deg:.2f}°"
    print(f"[{p.iteration}/{p.max_iterations}] {p.stage.value:<10} {p.message}{res}", file=sys.stderr)


def format_result(result: CalibrationResult) -> str:
    lines = [
        f"session {result.session_id}: {result.outcome.value} after {len(result.iterations)} iteration(s)"
    ]
    lines.append(f"{'iter':>4} {'residual cm':>11} {'deg':>6} | {'v m/s':>7} {'a+':>7} {'a-':>7} | "
                 f"{'w °/s':>7} {'a+':>7} {'a-':>7}")  # fmt: skip
    for it in result.iterations:
        lin, ang = it["params"]["linear"], it["params"]["angular"]
        lines.append(
            f"{it['iteration']:>4} {it['residual_m'] * 100:>11.2f} {it['residual_deg']:>6.2f} | "
            f"{lin['max_speed_m_s']:7.4f} {lin['accel_m_s2']:7.4f} {lin['decel_m_s2']:7.4f} | "
            f"{ang['max_speed_deg_s']:7.2f} {ang['accel_deg_s2']:7.2f} {ang['decel_deg_s2']:7.2f}"
        )
    lines.append(f"\nparameter set {result.old_param_set_id} → {result.new_param_set_id}:")
    lines.append(f"{'parameter':<32} {'old':>10} {'new':>10} {'± 1σ':>9} {'change':>8}")
    for c in result.diff:
        sigma = "" if c.sigma is None else f"{c.sigma:9.4f}"
        pct = "" if c.change_pct is None else f"{c.change_pct:+7.2f}%"
        lines.append(f"{c.name:<32} {c.old:10.4f} {c.new:10.4f} {sigma:>9} {pct:>8}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    check_live_flags(args)
    config = _config(args)
    db = open_db(args.db)
    try:
        with executor_for(args, db) as (executor, _robot):
            result = run_calibration(db, config, None if args.json else _progress, executor=executor)
        decision = "pending"
        if args.accept:
            accept_calibration(db, result)
            decision = "accepted"
        elif not args.json and sys.stdin.isatty():
            answer = input(f"activate parameter set {result.new_param_set_id}? [y/N] ").strip().lower()
            if answer in ("y", "yes"):
                accept_calibration(db, result)
                decision = "accepted"
            else:
                reject_calibration(db, result)
                decision = "rejected"
    except StorageError as exc:
        raise UsageError(f"--db = {args.db!r}: {exc}") from None
    except ExecutorError as exc:
        raise UsageError(f"calibration: {exc}") from None
    except (Cancelled, KeyboardInterrupt):
        print("interrupted: the robot was stopped; the session is stored as failed", file=sys.stderr)
        return 130
    finally:
        db.close()
    if args.json:
        json.dump({**result.to_json(), "decision": decision}, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(format_result(result))
    if decision == "accepted":
        print(f"\nparameter set {result.new_param_set_id} is now active")
    elif decision == "pending":
        print(
            f"\nparameter set {result.new_param_set_id} stored inactive; activate it with --accept next time "
            f"or POST /api/params/{result.new_param_set_id}/activate"
        )
    return 0
