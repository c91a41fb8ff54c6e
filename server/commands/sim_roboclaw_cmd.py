"""``omniball sim-roboclaw``: emulated RoboClaws (packet serial) driving a simulated robot, on a pty.

Prints the device path (or ``--link``) and serves until Ctrl-C (exit 0, no traceback).
Open it with basicmicro, Motion Studio's settings aside: ``Basicmicro(path, baud)``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from omniball.drivers.sim.faults import FaultConfig, InvalidFaultConfig
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.pty_link import PtyFirmware
from omniball.drivers.sim.roboclaw_emulator import roboclaw_bus
from omniball.drivers.sim.truth import DEFAULT_TRUTH_PRESET, TRUTH_PRESETS, TruthParams, truth_preset
from omniball.server.errors import UsageError
from omniball.server.inputs import load_json_file
from omniball.server.settings import ROBOCLAW_BAUDS


def add_arguments(p: argparse.ArgumentParser) -> None:
    truth = p.add_mutually_exclusive_group()
    truth.add_argument("--truth", help="true-robot JSON file (TruthParams edge form)")
    truth.add_argument(
        "--preset", choices=TRUTH_PRESETS, default=None, help=f"default {DEFAULT_TRUTH_PRESET}"
    )
    p.add_argument("--baud", type=int, default=115200, help=f"paced baud rate, 8N1: one of {ROBOCLAW_BAUDS}")
    p.add_argument("--link", default=None, metavar="PATH", help="stable symlink to the pty")
    p.add_argument("--garble", type=float, default=0.0, help="TX bit-flip rate per byte")
    p.add_argument("--drop", type=float, default=0.0, help="TX drop rate per byte")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.baud not in ROBOCLAW_BAUDS:
        raise UsageError(f"--baud = {args.baud!r}: must be one of {ROBOCLAW_BAUDS}")
    if args.link is not None and not Path(args.link).parent.is_dir():
        raise UsageError(
            f"--link = {args.link!r}: its folder {str(Path(args.link).parent)!r} is not an existing folder"
        )
    if args.truth is not None:
        truth: TruthParams = TruthParams.from_json(load_json_file(args.truth, "--truth"))
    else:
        truth = truth_preset(args.preset or DEFAULT_TRUTH_PRESET)
    try:
        faults = FaultConfig(garble_rate=args.garble, drop_rate=args.drop)
    except InvalidFaultConfig as exc:
        raise UsageError(f"--{exc.field.split('_')[0]} = {exc.value!r}: {exc.rule}") from None
    robot = SimulatedRobot(truth, truth.motor_count)
    emulator = roboclaw_bus(robot, truth, seed=truth.seed)
    emulator.inject_garble(faults.garble_rate)
    emulator.inject_drop(faults.drop_rate)
    link = PtyFirmware(emulator, baudrate=args.baud, link_path=args.link)
    return link.serve_until_interrupted()
