"""Waypoints (x, y, heading) and their JSON edge form ``{"x_m", "y_m", "heading_deg"}``."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from omniball.planner.errors import InvalidParameter
from omniball.planner.params import require_finite

#: Refuse coordinates beyond this (m): a console path is metres, not light years.
MAX_ABS_COORD_M = 1.0e4
MAX_WAYPOINTS = 100_000


@dataclass(frozen=True, slots=True)
class Waypoint:
    """A world-frame waypoint: x, y (m) and heading (rad, CCW from +x)."""

    x_m: float
    y_m: float
    heading_rad: float

    def to_json(self) -> dict[str, float]:
        return {"x_m": self.x_m, "y_m": self.y_m, "heading_deg": math.degrees(self.heading_rad)}


def waypoint_from_json(data: object, index: int) -> Waypoint:
    """Parse ``{"x_m", "y_m", "heading_deg"}``; errors name ``waypoints[index].field``."""
    where = f"waypoints[{index}]"
    if not isinstance(data, Mapping):
        raise InvalidParameter(where, data, "must be an object with x_m, y_m, heading_deg")
    vals = []
    for key in ("x_m", "y_m", "heading_deg"):
        if key not in data:
            raise InvalidParameter(f"{where}.{key}", None, "is required")
        v = require_finite(f"{where}.{key}", data[key])
        limit = MAX_ABS_COORD_M if key != "heading_deg" else 1.0e6
        if abs(v) > limit:
            raise InvalidParameter(f"{where}.{key}", v, f"must be within ±{limit:g}")
        vals.append(v)
    return Waypoint(vals[0], vals[1], math.radians(vals[2]))


def waypoints_from_json(data: object) -> tuple[Waypoint, ...]:
    """Parse ``{"waypoints": [...]}`` or a bare list; needs at least 2 waypoints."""
    items = data.get("waypoints") if isinstance(data, Mapping) else data
    if isinstance(data, Mapping) and "waypoints" not in data:
        raise InvalidParameter("waypoints", None, "is required")
    if not isinstance(items, Sequence) or isinstance(items, str | bytes):
        raise InvalidParameter("waypoints", items, "must be a list")
    if len(items) < 2:
        raise InvalidParameter("waypoints", len(items), "needs at least 2 waypoints")
    if len(items) > MAX_WAYPOINTS:
        raise InvalidParameter("waypoints", len(items), f"must have at most {MAX_WAYPOINTS}")
    return tuple(waypoint_from_json(w, i) for i, w in enumerate(items))
