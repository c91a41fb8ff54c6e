"""``omniball serve``: the console on the simulated robot (default) or real hardware."""

from __future__ import annotations

import argparse
import logging
from typing import Any

from server.errors import UsageError
from server.settings import SettingsError, load_settings


def register(sub: argparse._SubParsersAction[Any]) -> None:
    p = sub.add_parser("serve", help="start the console (API + 3D page)")
    p.add_argument("--config", help="TOML settings file (also OMNIBALL_CONFIG)")
    p.add_argument(
        "--robot", choices=["sim", "serial"], help="sim (default): simulated robot on a pty; serial: hardware"
    )
    p.add_argument(
        "--mcu", choices=["python", "avr"], help="with --robot sim: python emulator (default) or AVR firmware"
    )
    p.add_argument("--device", help="serial device or pyserial URL for --robot serial (e.g. /dev/ttyUSB0)")
    p.add_argument("--baud", type=int, help="serial baud rate (default 115200)")
    p.add_argument("--preset", help="simulated robot truth preset: atom (default) or ideal")
    p.add_argument("--truth", help="simulated robot truth JSON file")
    p.add_argument("--geometry", help="drive geometry preset (default diamond-4)")
    p.add_argument("--db", help="SQLite file (default omniball.db)")
    p.add_argument("--host", help="bind address (default 127.0.0.1; others need the access token)")
    p.add_argument("--http-port", type=int, help="API port (default 8000)")
    p.add_argument("--viser-port", type=int, help="3D page port (default 8080)")
    p.add_argument("--no-viser", action="store_true", help="API only, no 3D page")
    p.add_argument(
        "--allow-host",
        action="append",
        metavar="NAME",
        help="another name the console answers to (Host/Origin), e.g. its DNS name; repeatable",
    )
    p.add_argument(
        "--pose",
        choices=["auto", "camera", "none"],
        help="measured pose: auto (simulated camera in sim), camera (OpenCV ArUco), none",
    )
    p.add_argument("--camera-device", help="camera for --pose camera: an index (0) or a device path")
    p.add_argument("--camera-replay", help="recorded session, video or image folder instead of a camera")
    p.add_argument("--layout", help="ground-marker layout JSON for --pose camera")
    p.set_defaults(handler=run)


def _port_free(host: str, port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


class _NoTraceback(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        # Startup failures are printed as one line by the lifespan; keep tracebacks out.
        # "Application startup failed" repeats that one line.
        text = str(record.getMessage())
        return not (text.startswith("Traceback") or text.startswith("Application startup failed"))


def _quiet_tracebacks() -> None:
    logging.getLogger("uvicorn.error").addFilter(_NoTraceback())


def run(args: argparse.Namespace) -> int:
    flags = {
        k: getattr(args, k)
        for k in (
            "robot",
            "mcu",
            "device",
            "baud",
            "preset",
            "truth",
            "geometry",
            "db",
            "host",
            "http_port",
            "viser_port",
            "pose",
            "camera_device",
            "camera_replay",
            "layout",
        )
    }
    if args.no_viser:
        flags["viser"] = False
    if args.allow_host:
        flags["allowed_hosts"] = list(args.allow_host)
    try:
        settings = load_settings(flags, config=args.config)
    except SettingsError as exc:
        raise UsageError(str(exc)) from None
    from server.storage import StorageError
    from server.storage.lock import acquire

    try:
        # One console per database, decided before anything touches the db, a file or a port;
        # held until this process exits (the kernel drops it then, even on SIGKILL).
        db_lock = acquire(settings.db)
    except StorageError as exc:
        raise UsageError(str(exc)) from None
    import uvicorn

    from server.app import create_app

    app = create_app(settings)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.http_port, log_level="warning", ws="websockets-sansio"
    )
    server = uvicorn.Server(config)
    _quiet_tracebacks()
    try:
        server.run()
    except KeyboardInterrupt:
        pass  # Ctrl-C is the normal way to stop the console
    except SystemExit:
        pass  # uvicorn exits with 3 when the lifespan fails; that line is printed already: exit 2
    finally:
        db_lock.release()
    return 0 if server.started else 2
