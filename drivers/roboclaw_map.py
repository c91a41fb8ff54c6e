"""Which RoboClaw channel drives which ball: the motor map of the settings file.

A ball maps to ``"0x80:M1"`` (address 0x80-0x87, channel M1 or M2), or to a table
``{ channel = "0x80:M1", sign = -1, counts_per_m = 12000 }``. ``sign`` (1 or -1) flips a
motor wired the other way round; ``counts_per_m`` (encoder counts per metre of ball surface)
is needed in speed mode, where the console's duty becomes encoder counts/s. No import of
``basicmicro`` here, so the settings can be checked without it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from omniball.drivers.errors import InvalidField

ADDRESSES = range(0x80, 0x88)
_CHANNEL = re.compile(r"^\s*0x([0-9a-fA-F]{2})\s*:\s*M([12])\s*$")


@dataclass(frozen=True, slots=True)
class MotorChannel:
    """One ball's motor: RoboClaw ``address``, ``channel`` 1 or 2, ``sign`` ±1 and
    ``counts_per_m`` (None when not given)."""

    ball: str
    address: int
    channel: int
    sign: int = 1
    counts_per_m: float | None = None

    @property
    def label(self) -> str:
        return f"{self.address:#04x}:M{self.channel}"


def parse_channel(field: str, text: object) -> tuple[int, int]:
    """``"0x80:M1"`` → (0x80, 1); anything else raises InvalidField naming ``field``."""
    m = _CHANNEL.match(text) if isinstance(text, str) else None
    if m is None:
        raise InvalidField(field, text, "must look like '0x80:M1' (address 0x80-0x87, channel M1 or M2)")
    address = int(m.group(1), 16)
    if address not in ADDRESSES:
        raise InvalidField(field, text, f"unknown address {address:#04x}: RoboClaw addresses are 0x80-0x87")
    return address, int(m.group(2))


def _entry(ball: str, raw: object) -> MotorChannel:
    field = f"motors.{ball}"
    if isinstance(raw, str):
        return MotorChannel(ball, *parse_channel(field, raw))
    if not isinstance(raw, Mapping):
        raise InvalidField(field, raw, "must be '0x80:M1' or a table with channel, sign, counts_per_m")
    unknown = sorted(set(raw) - {"channel", "sign", "counts_per_m"})
    if unknown:
        key = unknown[0]
        raise InvalidField(f"{field}.{key}", raw[key], "unknown key (channel, sign, counts_per_m)")
    address, channel = parse_channel(f"{field}.channel", raw.get("channel"))
    sign = raw.get("sign", 1)
    if isinstance(sign, bool) or sign not in (1, -1):
        raise InvalidField(f"{field}.sign", sign, "must be 1 or -1")
    cpm = raw.get("counts_per_m")
    if cpm is not None and (
        isinstance(cpm, bool) or not isinstance(cpm, int | float) or not (math.isfinite(cpm) and cpm > 0)
    ):
        raise InvalidField(f"{field}.counts_per_m", cpm, "must be a number > 0")
    return MotorChannel(ball, address, channel, int(sign), None if cpm is None else float(cpm))


def parse_motor_map(
    raw: Mapping[str, object], balls: Sequence[str], *, speed_mode: bool
) -> tuple[MotorChannel, ...]:
    """The map for ``balls`` (the geometry's ball names, in order). Raises InvalidField naming
    the field: an unknown ball, a ball left out, a channel mapped twice, a bad address, or a
    missing counts_per_m in speed mode."""
    for name in raw:
        if name not in balls:
            rule = f"unknown ball (the geometry's balls: {list(balls)})"
            raise InvalidField(f"motors.{name}", raw[name], rule)
    out: list[MotorChannel] = []
    used: dict[tuple[int, int], str] = {}
    for ball in balls:
        if ball not in raw:
            rule = "missing: every ball needs a channel such as '0x80:M1'"
            raise InvalidField(f"motors.{ball}", None, rule)
        entry = _entry(ball, raw[ball])
        key = (entry.address, entry.channel)
        if key in used:
            rule = f"{entry.label} is already mapped to ball {used[key]!r}"
            raise InvalidField(f"motors.{ball}", entry.label, rule)
        used[key] = ball
        if speed_mode and entry.counts_per_m is None:
            raise InvalidField(f"motors.{ball}.counts_per_m", None, "missing: speed mode needs counts_per_m")
        out.append(entry)
    return tuple(out)


def default_motor_map(balls: Sequence[str], counts_per_m: float | None = None) -> tuple[MotorChannel, ...]:
    """Ball i on address 0x80 + i // 2, channel M1 for even i and M2 for odd (the simulated bus)."""
    if len(balls) > 2 * len(ADDRESSES):
        raise InvalidField("motors", list(balls), "at most 16 motors on one bus")
    return tuple(MotorChannel(b, 0x80 + i // 2, 1 + i % 2, 1, counts_per_m) for i, b in enumerate(balls))


def addresses_of(motors: Sequence[MotorChannel]) -> tuple[int, ...]:
    """The distinct addresses of ``motors``, in first-use order."""
    return tuple(dict.fromkeys(m.address for m in motors))
