"""The robot model a parameter set describes: limits, drive geometry with calibrated per-ball
gains and deadbands, closed-loop tracking gains and the pose source's extra latency.

A parameter set's JSON holds ``linear``/``angular`` limits (``MotionParams``) and two optional
sections, ``drive`` (calibrated balls, latency) and ``tracking`` (``TrackingGains``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import Ball, DriveGeometry, preset
from omniball.planner.params import DofLimits, MotionParams, require_finite
from omniball.planner.tracking import TrackingGains

DEFAULT_GAINS = TrackingGains()
CLOSED_LOOP_HEADROOM = 0.85
"""Closed-loop plans use this fraction of every limit; the feedback gets the rest."""


@dataclass(frozen=True, slots=True)
class RobotModel:
    """What the planner assumes: limits, drive geometry, tracking gains, latency (s)."""

    limits: MotionParams
    geometry: DriveGeometry
    tracking: TrackingGains = DEFAULT_GAINS
    latency_s: float = 0.0


def model_from_json(data: Mapping[str, Any], base: DriveGeometry | None = None) -> RobotModel:
    """A parameter set's JSON → model. ``drive.balls`` override the gain and deadband of the
    named balls of ``base`` (default: the preset ``drive.geometry``, else ``diamond-4``); a set
    whose ``drive.geometry`` is another preset than ``base`` is refused."""
    limits = MotionParams.from_json(data)
    drive = data.get("drive", {})
    if not isinstance(drive, Mapping):
        raise InvalidParameter("drive", drive, "must be an object")
    geometry = base or preset(str(drive.get("geometry", "diamond-4")))
    if "geometry" in drive and drive["geometry"] != geometry.name:
        raise InvalidParameter(
            "drive.geometry", drive["geometry"], f"was calibrated for, not {geometry.name!r}"
        )
    raw = drive.get("balls", [])
    if not isinstance(raw, list):
        raise InvalidParameter("drive.balls", raw, "must be a list")
    overrides = {}
    for i, b in enumerate(raw):
        if not isinstance(b, Mapping) or not isinstance(b.get("name"), str):
            raise InvalidParameter(f"drive.balls[{i}]", b, "must be an object with a name")
        overrides[b["name"]] = b
    names = {b.name for b in geometry.balls}
    for name in overrides:
        if name not in names:
            raise InvalidParameter("drive.balls", name, f"is not a ball of {geometry.name}: {sorted(names)}")
    balls = []
    for b in geometry.balls:
        o = overrides.get(b.name, {})
        gain = o.get("gain_duty_per_m_s", b.gain_duty_per_m_s)
        dead = o.get("deadband_duty", b.deadband_duty)
        balls.append(Ball(b.name, b.px_m, b.py_m, b.dir_x, b.dir_y, gain, b.sign, dead))
    tracking = TrackingGains.from_json(data["tracking"]) if "tracking" in data else TrackingGains()
    latency = require_finite("drive.latency_s", drive.get("latency_s", 0.0))
    return RobotModel(limits, DriveGeometry(geometry.name, tuple(balls)), tracking, latency)


def model_to_json(model: RobotModel) -> dict[str, Any]:
    """The model as a parameter set's JSON (``MotionParams.from_json`` reads its limits)."""
    out: dict[str, Any] = dict(model.limits.to_json())
    out["drive"] = {
        "geometry": model.geometry.name,
        "latency_s": model.latency_s,
        "balls": [
            {"name": b.name, "gain_duty_per_m_s": b.gain_duty_per_m_s, "deadband_duty": b.deadband_duty}
            for b in model.geometry.balls
        ],
    }
    out["tracking"] = model.tracking.to_json()
    return out


def derated(params: MotionParams, fraction: float) -> MotionParams:
    def d(lim: DofLimits) -> DofLimits:
        return DofLimits(lim.max_speed * fraction, lim.accel * fraction, lim.decel * fraction)

    return MotionParams(d(params.linear), d(params.angular))
