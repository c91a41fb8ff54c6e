"""Path import and export on the page: the CLI's waypoint JSON and ``x_m,y_m,heading_deg`` CSV.

Parsing is :mod:`omniball.planner.path_file` (the same rules as ``omniball plan``); here the
arena check is added (a path the page could not edit is refused, naming the row and field)
and errors become :class:`~web.editing.EditRefused` for the operator.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence

from omniball.planner.errors import InvalidParameter
from omniball.planner.path_file import read_path_file, waypoints_to_csv, waypoints_to_json
from omniball.planner.waypoints import Waypoint
from omniball.web.editing import MAX_EDIT_WAYPOINTS, EditRefused, validate_waypoint

#: Accept attribute of the page's file picker.
ACCEPT = ".json,.csv,application/json,text/csv"


def import_path(name: str, data: bytes, half_size_m: float) -> tuple[Waypoint, ...]:
    """The waypoints of an uploaded path file, inside the arena; EditRefused naming the file,
    the row (CSV) and the field otherwise."""
    try:
        parsed = read_path_file(name, data)
    except InvalidParameter as exc:
        raise EditRefused(str(exc)) from None
    if len(parsed.waypoints) > MAX_EDIT_WAYPOINTS:
        n = len(parsed.waypoints)
        raise EditRefused(f"{name} waypoints = {n}: the editor takes at most {MAX_EDIT_WAYPOINTS}")
    return tuple(
        validate_waypoint(w.x_m, w.y_m, math.degrees(w.heading_rad), half_size_m, where=parsed.where(k))
        for k, w in enumerate(parsed.waypoints)
    )


def export_name(path_name: str | None, suffix: str) -> str:
    """A safe download name: the saved path's name (letters, digits, ``-_.``) or ``path``."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", path_name or "").strip("._") or "path"
    return f"{stem[:60]}.{suffix}"


def export_path(waypoints: Sequence[Waypoint], path_name: str | None, kind: str) -> tuple[str, bytes]:
    """(file name, content) of the path as ``json`` (what ``omniball plan`` reads) or ``csv``."""
    if len(waypoints) < 2:
        raise EditRefused(f"waypoints = {len(waypoints)}: a path file needs at least 2 waypoints")
    if kind == "json":
        return export_name(path_name, "json"), waypoints_to_json(waypoints).encode()
    if kind == "csv":
        return export_name(path_name, "csv"), waypoints_to_csv(waypoints).encode()
    raise EditRefused(f"kind = {kind!r}: must be json or csv")
