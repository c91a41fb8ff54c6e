"""The list of subcommand registrars; each adds its parser and sets ``handler``."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from server.commands import plan_cmd, serve_cmd

Registrar = Callable[["argparse._SubParsersAction[Any]"], None]

COMMANDS: list[Registrar] = [plan_cmd.register, serve_cmd.register]
