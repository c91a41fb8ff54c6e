"""``omniball sim-firmware``: the firmware emulator driving a simulated robot, on a new pty.

Prints the device path (or ``--link``) and serves until Ctrl-C (exit 0, no traceback).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from omniball.drivers.sim import avr_link, pty_link
from omniball.drivers.sim.avr_link import AVR_BAUDS, AVR_MOTORS
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.truth import DEFAULT_TRUTH_PRESET, TRUTH_PRESETS, TruthParams, truth_preset
from omniball.server.errors import UsageError
from omniball.server.inputs import load_json_file


def add_arguments(p: argparse.ArgumentParser) -> None:
    truth = p.add_mutually_exclusive_group()
    truth.add_argument("--truth", help="true-robot JSON file (TruthParams edge form)")
    truth.add_argument(
        "--preset",
        choices=TRUTH_PRESETS,
        default=None,
        help=f"true-robot preset (default {DEFAULT_TRUTH_PRESET})",
    )
    p.add_argument("--baud", type=int, default=115200, help="paced baud rate, 8N1 (300..20000000)")
    p.add_argument("--link", default=None, metavar="PATH", help="stable symlink to the pty")
    p.add_argument(
        "--mcu",
        choices=["python", "avr"],
        default="python",
        help="python: the emulator (default); avr: the C firmware (firmware/) on a simulated ATmega2560",
    )
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if not 300 <= args.baud <= 20_000_000:
        raise UsageError(f"--baud = {args.baud!r}: must be within [300, 20000000]")
    if args.truth is not None:
        truth: TruthParams = TruthParams.from_json(load_json_file(args.truth, "--truth"))
    else:
        truth = truth_preset(args.preset or DEFAULT_TRUTH_PRESET)
    if args.link is not None and not Path(args.link).parent.is_dir():
        folder = str(Path(args.link).parent)
        raise UsageError(f"--link = {args.link!r}: its folder {folder!r} is not an existing folder")
    argv = ["--motors", str(truth.motor_count), "--baud", str(args.baud), "--seed", str(truth.seed)]
    if args.link is not None:
        argv += ["--link", args.link]
    if args.mcu == "avr":
        if args.baud not in AVR_BAUDS:
            raise UsageError(f"--baud = {args.baud!r}: the AVR firmware is built for {AVR_BAUDS}")
        if truth.motor_count != AVR_MOTORS:
            raise UsageError(f"--mcu avr drives {AVR_MOTORS} motors; the true robot has {truth.motor_count}")
        try:
            return avr_link.serve(SimulatedRobot(truth, AVR_MOTORS), baudrate=args.baud, link_path=args.link)
        except avr_link.AvrFirmwareError as e:
            raise UsageError(f"--mcu avr: {e}") from None
    # pty_link.main prints the device path, serves until Ctrl-C and returns 0.
    return pty_link.main(argv, plant_factory=lambda n: SimulatedRobot(truth, n))
