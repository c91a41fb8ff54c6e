"""Which start-up failures of the console are the user's (a bad setting, file, device or
port) and their one line naming the setting; used by the app's lifespan (``omniball serve``)
and by the control process, whose failure crosses the pipe as text."""

from __future__ import annotations

from omniball.drivers.camera.errors import CameraError
from omniball.drivers.errors import DriverError
from omniball.server.errors import StartupError, one_line, setting_error, user_error_line
from omniball.server.http.viser_guard import ViserGuardError
from omniball.server.settings import RobotKind, Settings
from omniball.server.storage import StorageError


def startup_error(exc: BaseException, settings: Settings) -> BaseException:
    """``exc`` as a :class:`StartupError` naming the setting at fault, or ``exc`` itself when
    it is not the user's (a bug: the CLI prints it as an internal error)."""
    if isinstance(exc, StartupError):
        return exc
    line = user_error_line(exc)
    if line is not None:
        return StartupError(line)
    if isinstance(exc, StorageError):
        return StartupError(setting_error("db", settings.db, exc))
    if isinstance(exc, CameraError):
        source = settings.camera_replay if settings.camera_replay is not None else settings.camera_device
        name = "camera_replay" if settings.camera_replay is not None else "camera_device"
        return StartupError(setting_error(name, source, exc))
    if isinstance(exc, DriverError) and settings.robot in (RobotKind.SERIAL, RobotKind.ROBOCLAW):
        return StartupError(setting_error("device", settings.device, exc))
    if isinstance(exc, ViserGuardError):
        return StartupError(one_line(f"viser: {exc}"))
    return exc


def port_in_use(field: str, host: str, port: int) -> StartupError:
    """The error of a port that another program holds (``http_port`` or ``viser_port``)."""
    return StartupError(
        f"{field} = {port}: address already in use on {host} (another program listens there); "
        "stop it, choose another port, or 0 for any free one"
    )
