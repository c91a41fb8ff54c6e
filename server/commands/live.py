"""``--live`` for ``omniball experiment`` and ``omniball calibrate``: run on the robot the
console is configured for (``--robot``/``--device``/``--pose``, ``OMNIBALL_*``, ``--config``,
as ``omniball serve`` reads them), in real time through the control loop, instead of the
simulator's virtual clock.

The console must not be running on the same robot (one process owns the serial port).
"""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from omniball.planner.arena import Arena
from omniball.server.errors import UsageError
from omniball.server.settings import load_settings

if TYPE_CHECKING:  # the console is imported only by a --live run (live_session)
    from omniball.server.console.service import ConsoleService
    from omniball.server.lab.live_executor import LiveExecutor
    from omniball.server.storage import Database

#: How the event log and run records name the command line as control client
#: (``omniball.web.service.ClientInfo``'s name, kind and address).
CLI_CLIENT_NAME = "omniball CLI"
_ROBOT_FLAGS = (
    "config", "robot", "controller", "device", "baud", "pose", "camera_device", "camera_replay", "layout",
)  # fmt: skip


def add_live_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("live robot (with --live)")
    g.add_argument(
        "--live",
        action="store_true",
        help="run on the configured robot in real time (default: the simulator's virtual clock)",
    )
    g.add_argument("--config", help="TOML settings file, as for serve (also OMNIBALL_CONFIG)")
    g.add_argument(
        "--robot", choices=["sim", "serial", "roboclaw"], help="sim (default): simulator; serial; roboclaw"
    )
    g.add_argument(
        "--controller", choices=["omniball", "roboclaw"], help="with --robot sim: the emulated controller"
    )
    g.add_argument("--device", help="serial device or pyserial URL for --robot serial")
    g.add_argument("--baud", type=int, help="serial baud rate (default 115200)")
    g.add_argument("--pose", choices=["auto", "camera", "none"], help="measured pose source (default auto)")
    g.add_argument("--camera-device", help="camera for --pose camera: an index or a device path")
    g.add_argument("--camera-replay", help="recorded session, video or image folder for --pose camera")
    g.add_argument("--layout", help="ground-marker layout JSON for --pose camera")


def settings_arena() -> Arena:
    """The arena of the console's settings (``OMNIBALL_ARENA_HALF_SIZE_M``, ``OMNIBALL_CONFIG``,
    else ±10 m): virtual-clock commands check their runs against it as the robot would."""
    return Arena(load_settings({}).arena_half_size_m)  # a SettingsError is one line, exit 2


def check_live_flags(args: argparse.Namespace) -> None:
    """Robot flags only make sense with --live; the virtual clock has its own (--seed)."""
    if args.live:
        if args.seed is not None:
            raise UsageError("--seed: the live robot has no noise seed; drop --seed or --live")
        return
    for name in _ROBOT_FLAGS:
        if getattr(args, name) is not None:
            flag = "--" + name.replace("_", "-")
            raise UsageError(f"{flag} = {getattr(args, name)!r}: only with --live (the configured robot)")


@contextlib.contextmanager
def live_session(args: argparse.Namespace, db: Database) -> Iterator[tuple[ConsoleService, LiveExecutor]]:
    """The console's robot service on ``db`` (no HTTP, no page), holding control as ``cli``,
    and an executor on it; stopped (zero duty, disarmed) on exit, Ctrl-C included."""
    flags: dict[str, Any] = {k: getattr(args, k) for k in _ROBOT_FLAGS if k != "config"}
    flags.update(db=args.db, preset=args.preset, truth=args.truth, geometry=args.geometry, viser=False)
    settings = load_settings(flags, config=args.config)
    # The composition root and the console; imported here, so the commands that import this
    # module for its flags (simulate, a virtual experiment or calibration) load neither.
    from omniball.server.app import open_console
    from omniball.server.lab.executors import ExecutorError
    from omniball.server.lab.live_executor import LiveExecutor
    from omniball.server.startup_errors import startup_error
    from omniball.web.service import ClientInfo, ClientKind

    try:
        service = open_console(settings, db, api_base="http://127.0.0.1")
    except Exception as exc:
        error = startup_error(exc, settings)  # a bad device, truth or camera: one line
        if error is exc:
            raise
        raise error from None
    try:
        service.start()
        client = service.open_session(ClientInfo(CLI_CLIENT_NAME, ClientKind.CLI, "local"))
        service.take_control(client)
        try:
            executor = LiveExecutor(service, client)
        except ExecutorError as exc:
            raise UsageError(str(exc)) from None
        yield service, executor
    finally:
        service.close()
