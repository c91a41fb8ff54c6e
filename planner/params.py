"""Kinematic limits per degree of freedom (paper section VI) and their JSON form.

Inside the planner every value is SI: m, m/s, m/s² for the linear DOF and rad, rad/s, rad/s²
for the angular DOF. Degrees appear only in the JSON edge form (``*_deg_s``, ``*_deg_s2``).
Acceleration (speeding up) and deceleration (slowing down) are distinct limits, as in the paper.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from omniball.planner.errors import InvalidParameter


def _as_float(field: str, value: object, rule: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidParameter(field, value, "must be a number")
    try:
        return float(value)
    except OverflowError:
        # A JSON integer with hundreds of digits: too large for a float, hence not finite.
        bits = value.bit_length() if isinstance(value, int) else 0
        raise InvalidParameter(field, f"<integer of {bits} bits>", rule) from None


def require_positive_finite(field: str, value: object) -> float:
    """Return ``value`` as float if it is a real number > 0 and finite, else raise InvalidParameter."""
    v = _as_float(field, value, "must be > 0 and finite")
    if not math.isfinite(v) or v <= 0.0:
        raise InvalidParameter(field, value, "must be > 0 and finite")
    return v


def require_finite(field: str, value: object) -> float:
    """Return ``value`` as float if it is a finite real number, else raise InvalidParameter."""
    v = _as_float(field, value, "must be finite")
    if not math.isfinite(v):
        raise InvalidParameter(field, value, "must be finite")
    return v


@dataclass(frozen=True, slots=True)
class DofLimits:
    """Limits of one DOF in SI units: speed (unit/s), accel and decel (unit/s²), all > 0."""

    max_speed: float
    accel: float
    decel: float

    def __post_init__(self) -> None:
        for name in ("max_speed", "accel", "decel"):
            require_positive_finite(name, getattr(self, name))


@dataclass(frozen=True, slots=True)
class MotionParams:
    """Linear limits (m/s, m/s²) and angular limits (rad/s, rad/s²) of the robot."""

    linear: DofLimits
    angular: DofLimits

    def to_json(self) -> dict[str, dict[str, float]]:
        """The edge form: linear in m/s and m/s², angular in deg/s and deg/s²."""
        return {
            "linear": {
                "max_speed_m_s": self.linear.max_speed,
                "accel_m_s2": self.linear.accel,
                "decel_m_s2": self.linear.decel,
            },
            "angular": {
                "max_speed_deg_s": math.degrees(self.angular.max_speed),
                "accel_deg_s2": math.degrees(self.angular.accel),
                "decel_deg_s2": math.degrees(self.angular.decel),
            },
        }

    @staticmethod
    def from_json(data: object) -> MotionParams:
        """Parse the edge form; every missing or bad field raises InvalidParameter naming it."""
        if not isinstance(data, Mapping):
            raise InvalidParameter("params", data, "must be an object with 'linear' and 'angular'")
        lin = _section(data, "linear")
        ang = _section(data, "angular")
        return MotionParams(
            linear=DofLimits(
                max_speed=require_positive_finite(
                    "linear.max_speed_m_s", _field(lin, "linear", "max_speed_m_s")
                ),
                accel=require_positive_finite("linear.accel_m_s2", _field(lin, "linear", "accel_m_s2")),
                decel=require_positive_finite("linear.decel_m_s2", _field(lin, "linear", "decel_m_s2")),
            ),
            angular=DofLimits(
                max_speed=math.radians(
                    require_positive_finite(
                        "angular.max_speed_deg_s", _field(ang, "angular", "max_speed_deg_s")
                    )
                ),
                accel=math.radians(
                    require_positive_finite("angular.accel_deg_s2", _field(ang, "angular", "accel_deg_s2"))
                ),
                decel=math.radians(
                    require_positive_finite("angular.decel_deg_s2", _field(ang, "angular", "decel_deg_s2"))
                ),
            ),
        )


def _section(data: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    if name not in data:
        raise InvalidParameter(name, None, "is required")
    section = data[name]
    if not isinstance(section, Mapping):
        raise InvalidParameter(name, section, "must be an object")
    return section


def _field(section: Mapping[str, Any], prefix: str, name: str) -> object:
    if name not in section:
        raise InvalidParameter(f"{prefix}.{name}", None, "is required")
    return section[name]


#: The paper's measured ATOM gen-2 values (section VI).
ATOM_GEN2 = MotionParams(
    linear=DofLimits(max_speed=1.143, accel=0.65, decel=0.95),
    angular=DofLimits(max_speed=math.radians(122.7), accel=math.radians(43.82), decel=math.radians(92.25)),
)
