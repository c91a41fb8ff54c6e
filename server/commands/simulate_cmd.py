"""``omniball simulate WAYPOINTS.json``: plan a path, run it open loop on the simulated robot
(virtual clock, real protocol bytes, firmware emulator, overhead camera) and report the errors."""

from __future__ import annotations

import argparse
import json
import sys

from omniball.drivers.sim.lockstep import LockstepLink
from omniball.drivers.sim.truth import DEFAULT_TRUTH_PRESET, TRUTH_PRESETS, TruthParams, truth_preset
from omniball.planner.arena import robot_radius_m
from omniball.planner.geometry import PRESETS, DriveGeometry, preset
from omniball.planner.plan import WaypointMode, plan_path
from omniball.planner.waypoints import waypoints_from_json
from omniball.server.commands.live import settings_arena
from omniball.server.commands.plan_cmd import load_params
from omniball.server.errors import UsageError
from omniball.server.inputs import load_json_file
from omniball.server.lab.virtual_clock import execute_open_loop

MAX_SEED = 2**31 - 1


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("waypoints", help='waypoints JSON file: {"waypoints": [{x_m, y_m, heading_deg}, ...]}')
    p.add_argument("--params", help="planner limits JSON file (default: the paper's ATOM gen-2 values)")
    truth = p.add_mutually_exclusive_group()
    truth.add_argument("--truth", help="true-robot JSON file (TruthParams edge form)")
    truth.add_argument(
        "--preset",
        choices=TRUTH_PRESETS,
        default=None,
        help=f"true-robot preset (default {DEFAULT_TRUTH_PRESET})",
    )
    p.add_argument("--seed", type=int, default=None, help="noise seed (default: the truth's)")
    p.add_argument("--geometry", default="diamond-4", choices=sorted(PRESETS), help="planner geometry")
    p.add_argument("--dt-ms", type=float, default=10.0, help="sample and setpoint period in ms")
    p.add_argument("--mode", default="stop", choices=[m.value for m in WaypointMode])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run)


def load_truth(args: argparse.Namespace) -> TruthParams:
    if args.truth is not None:
        truth = TruthParams.from_json(load_json_file(args.truth, "--truth"))
    else:
        truth = truth_preset(args.preset or DEFAULT_TRUTH_PRESET)
    if args.seed is not None:
        if not 0 <= args.seed <= MAX_SEED:
            raise UsageError(f"--seed = {args.seed!r}: must be within [0, {MAX_SEED}]")
        truth = truth.with_seed(args.seed)
    return truth


def geometry_for(name: str, truth: TruthParams) -> DriveGeometry:
    """The ``--geometry`` preset, refused unless it drives as many motors as ``truth``."""
    geometry = preset(name)
    if geometry.motor_count != truth.motor_count:
        raise UsageError(
            f"--geometry = {name!r}: has {geometry.motor_count} motors, "
            f"the simulated robot {truth.motor_count}"
        )
    return geometry


def run(args: argparse.Namespace) -> int:
    # 1 ms .. 150 ms: finer is pointless for a 1 kHz plant, coarser would trip the 200 ms
    # setpoint watchdog of the controller.
    if not (1.0 <= args.dt_ms <= 150.0):
        raise UsageError(f"--dt-ms = {args.dt_ms!r}: must be within [1, 150]")
    waypoints = waypoints_from_json(load_json_file(args.waypoints, "waypoints"))
    params = load_params(args.params)
    truth = load_truth(args)
    geometry = geometry_for(args.geometry, truth)
    arena = settings_arena()
    arena.check_waypoints(waypoints, robot_radius_m(geometry))  # before planning anything
    plan = plan_path(waypoints, params, geometry, args.dt_ms / 1000.0, WaypointMode(args.mode))
    arena.check_plan(plan)
    result = execute_open_loop(plan, LockstepLink(truth))
    if args.json:
        json.dump(result.summary(), sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(f"truth {truth.name} (seed {truth.seed}), {len(waypoints)} waypoints, {args.mode} mode")
    print(f"duration          {result.duration_s:8.3f} s")
    print(f"final position    {result.final_position_error_m * 100:8.2f} cm   (eq. 5, camera)")
    print(f"final heading     {result.final_heading_error_deg:8.2f} deg  (eq. 6, camera)")
    print(f"position RMS      {result.rms_position_error_m * 100:8.2f} cm   along the way")
    print(f"position max      {result.max_position_error_m * 100:8.2f} cm   along the way")
    return 0
