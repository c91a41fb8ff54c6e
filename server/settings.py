"""Console settings from flags, environment (``OMNIBALL_*``) and a TOML file, in that order of
precedence. Every value is validated here; errors name the setting, the value and the rule."""

from __future__ import annotations

import ipaddress
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

from omniball.drivers.errors import InvalidField
from omniball.drivers.roboclaw_map import MotorChannel, default_motor_map, parse_motor_map
from omniball.drivers.sim.truth import TRUTH_PRESETS
from omniball.planner.geometry import PRESETS
from omniball.server.errors import UserError
from omniball.web.floor_plan import FloorPlan, FloorPlanError, load_floor_plan

#: The largest TOML settings file read (bytes); settings files are a few hundred bytes.
MAX_CONFIG_BYTES = 1024 * 1024


class SettingsError(UserError, ValueError):
    """A setting is invalid; the message is one line naming the setting, its value and the rule."""


class RobotKind(StrEnum):
    SIM = "sim"
    SERIAL = "serial"
    ROBOCLAW = "roboclaw"


#: Baud rates of RoboClaw packet serial that the console drives (set the same in Motion Studio).
ROBOCLAW_BAUDS = (38400, 115200, 460800)


@dataclass(frozen=True, slots=True)
class Settings:
    """All console settings. Ports are TCP ports; ``loop_hz`` is the control-loop rate."""

    robot: RobotKind = RobotKind.SIM
    #: The controller behind the simulated robot's pty: "python" (the emulator) or "avr" (the
    #: reference C firmware on a simulated ATmega2560, firmware/; baud 115200 or 1000000).
    mcu: str = "python"
    #: The controller behind ``robot = "sim"``: "omniball" (the omniball protocol) or
    #: "roboclaw" (emulated RoboClaws at 0x80 and 0x81, packet serial).
    controller: str = "omniball"
    #: RoboClaw setpoints: "duty" (DutyM1M2) or "speed" (SpeedM1M2; needs counts_per_m per ball).
    roboclaw_mode: str = "duty"
    #: The RoboClaw motor map, TOML only: ball = "0x80:M1" or { channel, sign, counts_per_m }.
    motors: dict[str, object] | None = None
    #: The parsed motor map in the geometry's ball order (filled by validated()).
    motor_map: tuple[MotorChannel, ...] = ()
    device: str = "/dev/ttyUSB0"
    baud: int = 115200
    preset: str = "atom"
    truth: str | None = None
    geometry: str = "diamond-4"
    db: str = "omniball.db"
    host: str = "127.0.0.1"
    http_port: int = 8000
    viser_port: int = 8080
    #: The live Foxglove bridge (server/foxglove/live.py) on ``foxglove_port``; off by default.
    foxglove: bool = False
    foxglove_port: int = 8765
    loop_hz: float = 100.0
    token_file: str | None = None
    arena_half_size_m: float = 10.0
    #: An optional floor-plan PNG drawn under the page's grid: its scale (m per pixel) and the
    #: world position (m) of its lower-left corner (image right = +x, image up = +y).
    floor_plan: str | None = None
    floor_plan_m_per_px: float = 0.01
    floor_plan_origin_x_m: float = 0.0
    floor_plan_origin_y_m: float = 0.0
    #: The longest planned duration a run may have (s); longer plans are refused.
    max_run_duration_s: float = 300.0
    #: The most samples one plan may have (``/api/plan`` and every run); refused before sampling.
    max_plan_samples: int = 200_000
    #: Sample rows the writer may hold while the database is locked (bytes); beyond it the
    #: oldest are dropped and recorded as a gap of their run.
    sample_buffer_bytes: int = 64 * 1024 * 1024
    jog_max_speed_m_s: float = 0.5
    jog_max_speed_deg_s: float = 60.0
    seed: int = 0
    viser: bool = True
    #: "process": the control loop runs in a child process (no GIL jitter); "thread": in-process.
    control: str = "process"
    #: Measured pose: "auto" (the simulated camera with --robot sim, none with serial),
    #: "camera" (OpenCV ArUco: needs layout and camera_device or camera_replay), "none".
    pose: str = "auto"
    camera_device: str | None = None
    camera_replay: str | None = None
    layout: str | None = None
    #: Extra names the console answers to (Host and Origin), beside the bound address and
    #: loopback: e.g. the machine's DNS name. TOML list, or a comma list in env/flags.
    allowed_hosts: tuple[str, ...] = ()

    def validated(self) -> Settings:
        s = replace(self, robot=_enum("robot", self.robot, RobotKind))
        _port("http_port", s.http_port)
        _port("viser_port", s.viser_port)
        if s.http_port != 0 and s.http_port == s.viser_port:
            raise SettingsError(f"viser_port = {s.viser_port}: must differ from http_port")
        _port("foxglove_port", s.foxglove_port)
        if s.foxglove and s.foxglove_port != 0:
            for other in ("http_port", "viser_port"):
                if s.foxglove_port == getattr(s, other) and (other != "viser_port" or s.viser):
                    raise SettingsError(f"foxglove_port = {s.foxglove_port}: must differ from {other}")
        if s.baud not in (
            9600,
            19200,
            38400,
            57600,
            115200,
            230400,
            460800,
            500000,
            921600,
            1000000,
            2000000,
        ):
            raise SettingsError(f"baud = {s.baud}: not a standard rate (e.g. 115200 or 1000000)")
        if not 10.0 <= s.loop_hz <= 1000.0:
            raise SettingsError(f"loop_hz = {s.loop_hz}: must be within [10, 1000]")
        try:
            ipaddress.ip_address(s.host)
        except ValueError:
            if s.host != "localhost":
                raise SettingsError(f"host = {s.host!r}: must be an IP address or 'localhost'") from None
        for name in ("arena_half_size_m", "jog_max_speed_m_s", "jog_max_speed_deg_s"):
            v = getattr(s, name)
            if not (isinstance(v, int | float) and 0 < v < 1e4):
                raise SettingsError(f"{name} = {v!r}: must be > 0 and < 10000")
        if not (isinstance(s.max_run_duration_s, int | float) and 1.0 <= s.max_run_duration_s <= 86400.0):
            raise SettingsError(f"max_run_duration_s = {s.max_run_duration_s!r}: must be within [1, 86400] s")
        mps = s.max_plan_samples
        if isinstance(mps, bool) or not isinstance(mps, int) or not 1000 <= mps <= 20_000_000:
            raise SettingsError(f"max_plan_samples = {mps!r}: must be an integer within [1000, 20000000]")
        sbb = s.sample_buffer_bytes
        if isinstance(sbb, bool) or not isinstance(sbb, int) or not 4096 <= sbb <= 1 << 34:
            raise SettingsError(f"sample_buffer_bytes = {sbb!r}: must be an integer within [4096, 2^34]")
        if s.mcu not in ("python", "avr"):
            raise SettingsError(f"mcu = {s.mcu!r}: must be 'python' or 'avr'")
        if s.mcu == "avr" and s.robot is not RobotKind.SIM:
            raise SettingsError(f"mcu = 'avr': the simulated MCU needs robot = 'sim', not {s.robot.value!r}")
        if s.mcu == "avr" and s.baud not in (115200, 1000000):
            raise SettingsError(f"baud = {s.baud}: the AVR firmware is built for 115200 or 1000000")
        if s.control not in ("process", "thread"):
            raise SettingsError(f"control = {s.control!r}: must be 'process' or 'thread'")
        if s.pose not in ("auto", "camera", "none"):
            raise SettingsError(f"pose = {s.pose!r}: must be 'auto', 'camera' or 'none'")
        if s.pose == "camera":
            if not s.layout:
                raise SettingsError("layout = None: --pose camera needs --layout LAYOUT.json")
            if (s.camera_device is None) == (s.camera_replay is None):
                raise SettingsError(
                    "camera_device: --pose camera needs exactly one of --camera-device or --camera-replay"
                )
        if not s.db:
            raise SettingsError("db = '': must be a file path")
        if s.geometry not in PRESETS:
            raise SettingsError(f"geometry = {s.geometry!r}: must be one of {sorted(PRESETS)}")
        if s.preset not in TRUTH_PRESETS:
            raise SettingsError(f"preset = {s.preset!r}: must be one of {list(TRUTH_PRESETS)}")
        s = replace(s, allowed_hosts=tuple(_host_name(h) for h in s.allowed_hosts))
        s.floor_plan_image()
        return _roboclaw(s)

    def floor_plan_image(self) -> FloorPlan | None:
        """The checked floor plan (read from ``floor_plan``), or None if none is set."""
        if self.floor_plan is None:
            return None
        try:
            origin = (self.floor_plan_origin_x_m, self.floor_plan_origin_y_m)
            return load_floor_plan(self.floor_plan, self.floor_plan_m_per_px, *origin)
        except FloorPlanError as exc:
            raise SettingsError(str(exc)) from None

    @property
    def is_loopback(self) -> bool:
        if self.host == "localhost":
            return True
        return ipaddress.ip_address(self.host).is_loopback

    @property
    def token_path(self) -> Path:
        return Path(self.token_file) if self.token_file else Path(self.db).with_suffix(".token")


def _roboclaw(s: Settings) -> Settings:
    """The RoboClaw settings checked and the motor map parsed (errors name the field)."""
    if s.controller not in ("omniball", "roboclaw"):
        raise SettingsError(f"controller = {s.controller!r}: must be 'omniball' or 'roboclaw'")
    if s.roboclaw_mode not in ("duty", "speed"):
        raise SettingsError(f"roboclaw_mode = {s.roboclaw_mode!r}: must be 'duty' or 'speed'")
    if s.controller == "roboclaw" and s.robot is not RobotKind.SIM:
        raise SettingsError(
            "controller = 'roboclaw': for the simulated robot only; real RoboClaws are robot = 'roboclaw'"
        )
    if s.controller == "roboclaw" and s.mcu != "python":
        raise SettingsError(f"mcu = {s.mcu!r}: the emulated RoboClaws need mcu = 'python'")
    on_roboclaw = s.robot is RobotKind.ROBOCLAW or s.controller == "roboclaw"
    if not on_roboclaw:
        return s
    if s.baud not in ROBOCLAW_BAUDS:
        raise SettingsError(f"baud = {s.baud}: RoboClaw packet serial here is one of {ROBOCLAW_BAUDS}")
    balls = [b.name for b in PRESETS[s.geometry].balls]
    if s.motors is None:
        if s.robot is RobotKind.ROBOCLAW:
            raise SettingsError(
                "motors = None: robot = 'roboclaw' needs a [omniball.motors] table mapping each ball "
                f"of {balls} to a channel such as '0x80:M1'"
            )
        return replace(s, motor_map=default_motor_map(balls))
    try:
        speed = s.roboclaw_mode == "speed" and s.robot is RobotKind.ROBOCLAW
        return replace(s, motor_map=parse_motor_map(s.motors, balls, speed_mode=speed))
    except InvalidField as exc:
        raise SettingsError(f"{exc.field} = {exc.value!r}: {exc.rule}") from None


_HOST_CHARS = frozenset("abcdefghijklmnopqrstuvwxyz0123456789-.:")


def _host_name(raw: object) -> str:
    """An ``allowed_hosts`` entry: a DNS name or an IP address, no scheme, port or path."""
    name = str(raw).strip().lower().rstrip(".")
    if name.startswith("[") and name.endswith("]"):
        name = name[1:-1]
    if not name or len(name) > 253 or not set(name) <= _HOST_CHARS or (":" in name and not _is_ip(name)):
        raise SettingsError(
            f"allowed_hosts: {raw!r}: must be a host name or IP address (no scheme, port or path)"
        )
    return name


def _is_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _port(name: str, v: int) -> None:
    if not (isinstance(v, int) and 0 <= v <= 65535):
        raise SettingsError(f"{name} = {v!r}: must be a TCP port in [0, 65535]")


def _enum(name: str, v: object, enum: type[RobotKind]) -> RobotKind:
    try:
        return enum(str(v))
    except ValueError:
        raise SettingsError(f"{name} = {v!r}: must be one of {[e.value for e in enum]}") from None


_FIELDS = {f.name: f for f in fields(Settings)}


def _coerce(name: str, raw: object) -> object:
    if name == "motor_map":
        raise SettingsError("motor_map: not a setting (the motor map is the [omniball.motors] table)")
    if name == "motors":
        if not isinstance(raw, dict):
            raise SettingsError(f"motors = {raw!r}: must be a TOML table (ball = \"0x80:M1\")")
        return raw
    default = getattr(Settings(), name)
    kind = type(default) if default is not None else str
    if isinstance(default, bool):
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return raw.lower() in ("1", "true", "yes", "on")
        raise SettingsError(f"{name} = {raw!r}: must be true or false")
    if isinstance(default, StrEnum):
        return str(raw)
    if isinstance(default, tuple):
        items = raw.split(",") if isinstance(raw, str) else raw
        if not isinstance(items, list | tuple) or not all(isinstance(i, str) for i in items):
            raise SettingsError(f"{name} = {raw!r}: must be a list of strings (a comma list in env/flags)")
        return tuple(i.strip() for i in items if i.strip())
    try:
        if kind is int:
            if isinstance(raw, (float, bool)):
                raise ValueError
            return int(str(raw), 10)
        if kind is float:
            value = float(str(raw)) if not isinstance(raw, int | float) else float(raw)
            return value
    except ValueError:
        raise SettingsError(
            f"{name} = {raw!r}: must be {'an integer' if kind is int else 'a number'}"
        ) from None
    return str(raw)


def _read_config(config: str) -> dict[str, Any]:
    """The settings table of TOML file ``config`` (its ``[omniball]`` table, else the top level)."""
    try:
        with Path(config).open("rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise SettingsError(f"config = {config!r}: file not found") from None
    except OSError as exc:
        raise SettingsError(f"config = {config!r}: cannot read: {exc.strerror or exc}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise SettingsError(f"config = {config!r}: larger than 1 MiB, the cap of a settings file")
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise SettingsError(
            f"config = {config!r}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"config = {config!r}: invalid TOML: {exc}") from None
    except RecursionError:
        raise SettingsError(f"config = {config!r}: invalid TOML: nested too deeply") from None
    table = data.get("omniball", data)
    if not isinstance(table, dict):
        raise SettingsError(f"config = {config!r}: [omniball] must be a table of settings")
    return table


def load_settings(
    flags: Mapping[str, object], *, env: Mapping[str, str] | None = None, config: str | None = None
) -> Settings:
    """Merge TOML file < environment ``OMNIBALL_<NAME>`` < flags (non-None only)."""
    env = os.environ if env is None else env
    merged: dict[str, Any] = {}
    config = config or env.get("OMNIBALL_CONFIG")
    if config:
        table = _read_config(config)
        for k, v in table.items():
            key = str(k).replace("-", "_")
            if key not in _FIELDS:
                raise SettingsError(f"config {config!r}: unknown setting {k!r}")
            merged[key] = _coerce(key, v)
    for name in _FIELDS:
        raw = env.get(f"OMNIBALL_{name.upper()}")
        if raw is not None:
            merged[name] = _coerce(name, raw)
    for name, v in flags.items():
        if v is not None and name in _FIELDS:
            merged[name] = _coerce(name, v)
    try:
        return Settings(**merged).validated()
    except TypeError as exc:
        raise SettingsError(str(exc)) from None
