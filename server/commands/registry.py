"""The subcommands: each one's name, one-line help and module, without importing the module.

A command's module (its arguments, its handler and whatever it needs: numpy, the storage,
FastAPI, viser, OpenCV) is imported only when that command is parsed or asked for its
``--help``, so ``omniball --help`` and ``omniball plan`` start without the server
(``bench/cli_bench.py``, ``tests/test_cli_imports.py``).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

#: The package holding one ``<module>.py`` per command, each with ``add_arguments(parser)``
#: that adds its flags and sets ``handler``.
PACKAGE = "omniball.server.commands"


@dataclass(frozen=True)
class Command:
    """One subcommand: ``omniball <name>``, listed with ``help``, defined in ``PACKAGE.<module>``."""

    name: str
    module: str
    help: str

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        """Import the command's module and let it add its arguments (and ``handler``)."""
        # __import__, not importlib.import_module: only the former shows in -X importtime.
        __import__(f"{PACKAGE}.{self.module}", fromlist=["add_arguments"]).add_arguments(parser)


COMMANDS: tuple[Command, ...] = (
    Command("plan", "plan_cmd", "plan a path and print its motion profile"),
    Command("serve", "serve_cmd", "start the console (API + 3D page)"),
    Command("runs", "runs_cmd", "list, show and export stored runs"),
    Command("simulate", "simulate_cmd", "run a planned path open loop on the simulated robot"),
    Command(
        "sim-firmware", "sim_firmware_cmd", "serve an emulated controller with a simulated robot on a pty"
    ),
    Command(
        "sim-roboclaw",
        "sim_roboclaw_cmd",
        "serve emulated RoboClaws (0x80, 0x81, ...) with a simulated robot on a pty",
    ),
    Command("camera", "camera_cmd", "check or record the overhead camera, print its ArUco markers"),
    Command("experiment", "experiment_cmd", "run a paper experiment (or a path) N times, every run stored"),
    Command(
        "calibrate", "calibrate_cmd", "iterative calibration of the limits (paper Table I), virtual or --live"
    ),
)
