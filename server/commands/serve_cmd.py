"""``omniball serve``: the console on the simulated robot (default) or real hardware."""

from __future__ import annotations

import argparse
import errno
import logging
import socket
from dataclasses import replace

from omniball.server.errors import StartupError, setting_error
from omniball.server.settings import Settings, load_settings
from omniball.server.startup_errors import port_in_use
from omniball.server.storage import StorageError
from omniball.server.storage.lock import acquire


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="TOML settings file (also OMNIBALL_CONFIG)")
    p.add_argument(
        "--robot",
        choices=["sim", "serial", "roboclaw"],
        help="sim (default): simulated robot; serial: omniball-protocol hardware; roboclaw: RoboClaws",
    )
    p.add_argument(
        "--controller",
        choices=["omniball", "roboclaw"],
        help="with --robot sim: the omniball emulator (default) or emulated RoboClaws (0x80, 0x81)",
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
        "--foxglove-port",
        type=int,
        metavar="PORT",
        help="also serve the live Foxglove bridge on PORT (e.g. 8765; default off; same host and access)",
    )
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


def _bind(field: str, host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``(host, port)`` (port 0: any free one), as uvicorn binds it;
    a port another program holds is a StartupError naming ``field``."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise port_in_use(field, host, port) from None
        raise StartupError(f"{field} = {port}: cannot bind {host}:{port}: {exc.strerror or exc}") from None
    return sock


class _NoTraceback(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        # A start-up failure is raised again after uvicorn returns and printed as one line by
        # the CLI; uvicorn's traceback and "Application startup failed" would repeat it.
        text = str(record.getMessage())
        return not (text.startswith("Traceback") or text.startswith("Application startup failed"))


def _quiet_tracebacks() -> None:
    logging.getLogger("uvicorn.error").addFilter(_NoTraceback())


def run(args: argparse.Namespace) -> int:
    flags = {
        k: getattr(args, k)
        for k in (
            "robot",
            "controller",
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
    if args.foxglove_port is not None:
        flags["foxglove"] = True
        flags["foxglove_port"] = args.foxglove_port
    if args.allow_host:
        flags["allowed_hosts"] = list(args.allow_host)
    settings = load_settings(flags, config=args.config)  # a SettingsError is one line, exit 2
    try:
        # One console per database, decided before anything touches the db, a file or a port;
        # held until this process exits (the kernel drops it then, even on SIGKILL).
        db_lock = acquire(settings.db)
    except StorageError as exc:
        raise StartupError(setting_error("db", settings.db, exc)) from None
    try:
        return _serve(settings)
    finally:
        db_lock.release()


def _serve(settings: Settings) -> int:
    # The API port is bound here, before anything starts, so a busy port is one line and port
    # 0 becomes the port the console announces; the page's port is checked now and again
    # once viser has bound it (viser would move up to the next free port).
    http = _bind("http_port", settings.host, settings.http_port)
    settings = replace(settings, http_port=int(http.getsockname()[1]))
    if settings.viser and settings.viser_port:
        _bind("viser_port", settings.host, settings.viser_port).close()
    import uvicorn
    from omniball.server.app import create_app

    with http:
        app = create_app(settings)
        config = uvicorn.Config(app, log_level="warning", ws="websockets-sansio")
        server = uvicorn.Server(config)
        _quiet_tracebacks()
        try:
            server.run(sockets=[http])
        except KeyboardInterrupt:
            pass  # Ctrl-C is the normal way to stop the console
        except SystemExit:
            pass  # uvicorn exits when the lifespan fails: its error is raised below
    error = getattr(app.state, "startup_error", None)
    if error is not None:
        raise error
    return 0 if server.started else 2
