"""``omniball plan WAYPOINTS.json``: plan a path and print its profile table."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from omniball.planner.geometry import PRESETS, preset
from omniball.planner.params import ATOM_GEN2, MotionParams
from omniball.planner.plan import WaypointMode, plan_path
from omniball.planner.waypoints import waypoints_from_json
from omniball.server.errors import UsageError
from omniball.server.inputs import load_json_file
from omniball.server.plan_json import format_table, plan_csv, plan_summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("waypoints", help='waypoints JSON file: {"waypoints": [{x_m, y_m, heading_deg}, ...]}')
    p.add_argument("--params", help="limits JSON file (default: the paper's ATOM gen-2 values)")
    p.add_argument("--geometry", default="diamond-4", choices=sorted(PRESETS))
    p.add_argument("--dt-ms", type=float, default=10.0, help="sample period in ms (0.1..1000)")
    p.add_argument("--mode", default="stop", choices=[m.value for m in WaypointMode])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--csv", metavar="OUT.csv", help="write the sampled plan as CSV")
    p.set_defaults(handler=run)


def load_params(path: str | None) -> MotionParams:
    return ATOM_GEN2 if path is None else MotionParams.from_json(load_json_file(path, "--params"))


def run(args: argparse.Namespace) -> int:
    if not (0.1 <= args.dt_ms <= 1000.0):
        raise UsageError(f"--dt-ms = {args.dt_ms!r}: must be within [0.1, 1000]")
    waypoints = waypoints_from_json(load_json_file(args.waypoints, "waypoints"))
    params = load_params(args.params)
    plan = plan_path(waypoints, params, preset(args.geometry), args.dt_ms / 1000.0, WaypointMode(args.mode))
    if args.csv:
        try:
            Path(args.csv).write_text(plan_csv(plan), encoding="utf-8")
        except OSError as exc:
            raise UsageError(f"--csv = {args.csv!r}: cannot write: {exc.strerror}") from None
    if args.json:
        json.dump(plan_summary(plan), sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_table(plan))
    return 0
