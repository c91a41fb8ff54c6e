"""The list of subcommand registrars; each adds its parser and sets ``handler``."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from omniball.server.commands import (
    calibrate_cmd,
    camera_cmd,
    experiment_cmd,
    plan_cmd,
    runs_cmd,
    serve_cmd,
    sim_firmware_cmd,
    sim_roboclaw_cmd,
    simulate_cmd,
)

Registrar = Callable[["argparse._SubParsersAction[Any]"], None]

COMMANDS: list[Registrar] = [plan_cmd.register, serve_cmd.register, runs_cmd.register]
COMMANDS += [simulate_cmd.register, sim_firmware_cmd.register, sim_roboclaw_cmd.register]
COMMANDS += [camera_cmd.register]
COMMANDS += [experiment_cmd.register, calibrate_cmd.register]
