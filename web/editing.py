"""Waypoint editing without a browser: ground picking, validation, the edit list with undo/redo, presets.

Everything here is pure Python (no viser), so the page logic is unit-tested directly. Units:
x, y in m (world frame, REP-103), headings in degrees at the operator edge and radians inside
:class:`~planner.waypoints.Waypoint`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from omniball.planner.waypoints import Waypoint
from omniball.web.history import MAX_UNDO, History

#: A click within this distance (m) of a waypoint selects it instead of adding a new one.
PICK_RADIUS_M = 0.15
#: Hit targets (a waypoint's click area, its gizmo) are at least this wide on screen (px).
HIT_TARGET_PX = 40.0
#: The editor refuses paths longer than this (the console is for hand-made paths).
MAX_EDIT_WAYPOINTS = 200


def normalize_heading_deg(heading_deg: float) -> float:
    """``heading_deg`` (finite) as the same direction in (-180°, 180°]; exact (``math.fmod``).
    Every heading an operator or an API client enters is stored and shown this way; the plan
    is the same, as the planner takes the shorter turn between waypoints."""
    h = math.fmod(heading_deg, 360.0)
    if h > 180.0:
        h -= 360.0
    elif h <= -180.0:
        h += 360.0
    return h + 0.0  # -0.0 → 0.0


class EditRefused(Exception):
    """An edit was refused; ``str(exc)`` names the field, the value and the rule."""


@dataclass(frozen=True, slots=True)
class GroundPoint:
    """Where a ray meets the ground plane z = 0 (m, world frame)."""

    x_m: float
    y_m: float


def ground_hit(origin: Sequence[float], direction: Sequence[float]) -> GroundPoint | None:
    """Intersect the ray ``origin + t·direction`` (t > 0) with z = 0.

    Returns None if the ray is parallel to the ground, points away from it, or is not finite.
    """
    if len(origin) != 3 or len(direction) != 3:
        return None
    ox, oy, oz = (float(v) for v in origin)
    dx, dy, dz = (float(v) for v in direction)
    if not all(math.isfinite(v) for v in (ox, oy, oz, dx, dy, dz)):
        return None
    if abs(dz) < 1e-9:
        return None
    t = -oz / dz
    if t <= 0.0:
        return None
    return GroundPoint(ox + t * dx, oy + t * dy)


def yaw_from_wxyz(wxyz: Iterable[float]) -> float:
    """Heading (rad) of a rotation quaternion (w, x, y, z) about +z."""
    w, x, y, z = (float(v) for v in wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def wxyz_from_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``yaw_rad`` about +z."""
    return (math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0))


def parse_number(text: str, field: str) -> float:
    """A number the operator typed (``"1.5"``, ``"-2e-1"``); EditRefused naming ``field`` when it
    is no number (``"abc"``, empty) or not finite (``"nan"``, ``"inf"``, ``"1e400"``)."""
    try:
        value = float(text.strip())
    except ValueError:
        raise EditRefused(f"{field} = {text!r}: must be a number") from None
    if not math.isfinite(value):
        raise EditRefused(f"{field} = {text!r}: must be a finite number")
    return value


def validate_waypoint(
    x_m: float, y_m: float, heading_deg: float, half_size_m: float, *, where: str = "waypoint"
) -> Waypoint:
    """A :class:`Waypoint` from operator input, or :class:`EditRefused` naming the bad field."""
    for name, value in (("x_m", x_m), ("y_m", y_m), ("heading_deg", heading_deg)):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise EditRefused(f"{where}.{name} = {value!r}: must be a number")
        if not math.isfinite(value):
            raise EditRefused(f"{where}.{name} = {value!r}: must be finite")
    for name, value in (("x_m", x_m), ("y_m", y_m)):
        if abs(value) > half_size_m:
            raise EditRefused(
                f"{where}.{name} = {value:.3f}: must be within ±{half_size_m:g} m (arena)"
            )
    if abs(heading_deg) > 36_000.0:
        raise EditRefused(f"{where}.heading_deg = {heading_deg:g}: must be within ±36000°")
    return Waypoint(float(x_m), float(y_m), math.radians(normalize_heading_deg(float(heading_deg))))


@dataclass(frozen=True, slots=True)
class CameraView:
    """A browser's camera as viser reports it: ``position`` (m, world), ``wxyz`` (R_world_camera,
    OpenCV axes: x right, y down, z forward), vertical ``fov_rad`` and the image size (px)."""

    position: tuple[float, float, float]
    wxyz: tuple[float, float, float, float]
    fov_rad: float
    width_px: float
    height_px: float

    @classmethod
    def of(
        cls, position: Iterable[float], wxyz: Iterable[float], fov_rad: float, width_px: float,
        height_px: float,
    ) -> CameraView:
        """From viser's arrays (``client.camera.position``, ``.wxyz``, ``.fov``, image size)."""
        p, q = [float(v) for v in position], [float(v) for v in wxyz]
        size = (float(width_px), float(height_px))
        return cls((p[0], p[1], p[2]), (q[0], q[1], q[2], q[3]), float(fov_rad), *size)

    def project(self, x_m: float, y_m: float, z_m: float = 0.0) -> tuple[float, float] | None:
        """The pixel (u right, v down) of a world point; None behind the camera or if unknown."""
        w, qx, qy, qz = self.wxyz
        # Columns of R_world_camera; the point in camera axes is R^T (p - c).
        r = (
            (1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy + w * qz), 2 * (qx * qz - w * qy)),
            (2 * (qx * qy - w * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz + w * qx)),
            (2 * (qx * qz + w * qy), 2 * (qy * qz - w * qx), 1 - 2 * (qx * qx + qy * qy)),
        )
        d = (x_m - self.position[0], y_m - self.position[1], z_m - self.position[2])
        cx, cy, cz = (sum(col[k] * d[k] for k in range(3)) for col in r)
        if not (cz > 1e-6 and 0.0 < self.fov_rad < math.pi and self.height_px > 0 and self.width_px > 0):
            return None
        f = 0.5 * self.height_px / math.tan(0.5 * self.fov_rad)
        return 0.5 * self.width_px + f * cx / cz, 0.5 * self.height_px + f * cy / cz


def nearest_on_screen(
    waypoints: Sequence[Waypoint],
    camera: CameraView,
    screen_pos: tuple[float, float],
    radius_px: float = 0.5 * HIT_TARGET_PX,
) -> int | None:
    """The waypoint drawn nearest the click at ``screen_pos`` (0..1 of the image, OpenCV) if
    it is within ``radius_px`` on screen: a target :data:`HIT_TARGET_PX` wide at any zoom."""
    u, v = screen_pos[0] * camera.width_px, screen_pos[1] * camera.height_px
    best: int | None = None
    best_d = radius_px
    for i, w in enumerate(waypoints):
        p = camera.project(w.x_m, w.y_m)
        if p is not None and (d := math.hypot(p[0] - u, p[1] - v)) <= best_d:
            best, best_d = i, d
    return best


def nearest_waypoint(
    waypoints: Sequence[Waypoint], x_m: float, y_m: float, radius_m: float = PICK_RADIUS_M
) -> int | None:
    """Index of the waypoint closest to (x, y) if it is within ``radius_m``, else None."""
    best: int | None = None
    best_d = radius_m
    for i, w in enumerate(waypoints):
        d = math.hypot(w.x_m - x_m, w.y_m - y_m)
        if d <= best_d:
            best, best_d = i, d
    return best


class WaypointList:
    """The path being edited, with undo and redo. Not thread-safe: the page holds a lock.

    Every mutating method validates first and leaves the list unchanged if it refuses. Every
    recorded edit has a label saying what it did; :attr:`last_line` is the line the page shows
    for the newest edit, undo or redo.
    """

    def __init__(self, half_size_m: float, waypoints: Sequence[Waypoint] = ()) -> None:
        if not (math.isfinite(half_size_m) and half_size_m > 0.0):
            raise EditRefused(f"half_size_m = {half_size_m!r}: must be > 0 and finite")
        self._half = float(half_size_m)
        self._items: list[Waypoint] = list(waypoints)
        self._history: History[tuple[Waypoint, ...]] = History(MAX_UNDO)
        self.last_line: str | None = None

    @property
    def waypoints(self) -> tuple[Waypoint, ...]:
        return tuple(self._items)

    @property
    def half_size_m(self) -> float:
        return self._half

    def __len__(self) -> int:
        return len(self._items)

    @property
    def can_undo(self) -> bool:
        return self._history.can_undo

    @property
    def can_redo(self) -> bool:
        return self._history.can_redo

    @property
    def undo_label(self) -> str | None:
        return self._history.undo_label

    @property
    def redo_label(self) -> str | None:
        return self._history.redo_label

    def checkpoint(self, label: str = "edited the path") -> None:
        """Record the current list for :meth:`undo` (a drag records once, at its start)."""
        self._history.record(tuple(self._items), label)
        self.last_line = label

    def relabel(self, label: str) -> None:
        """Name the newest step (a drag knows what it did when it ends)."""
        self._history.relabel(label)
        self.last_line = label

    def drop_checkpoint(self) -> None:
        """Forget the newest step (a drag that changed nothing)."""
        self._history.drop_last()
        self.last_line = self._history.undo_label

    def start_drag(self, index: int) -> None:
        """Record one undo step for a drag of waypoint ``index`` (named when it ends)."""
        self._index(index)
        self.checkpoint(f"moving waypoint {index}")

    def end_drag(self, index: int) -> str | None:
        """Name the drag's step by what it changed (``moved waypoint 3: heading 90.0° → 86.7°``),
        or forget it if it changed nothing; the label or None."""
        before = self._history.last_before
        i = self._index(index)
        if before is None or i >= len(before) or len(before) != len(self._items):
            return None
        if before[i] == self._items[i]:
            self.drop_checkpoint()
            return None
        label = describe_move(i, before[i], self._items[i]) or f"moved waypoint {i} by < 1 cm and < 0.1°"
        self.relabel(label)
        return label

    def undo(self) -> str | None:
        """Restore the list before the last edit; its label, or None if there is nothing to undo."""
        step = self._history.undo(tuple(self._items))
        if step is None:
            return None
        self._items = list(step[0])
        self.last_line = f"undid: {step[1]}"
        return step[1]

    def redo(self) -> str | None:
        """Redo the newest undone edit; its label, or None if there is nothing to redo."""
        step = self._history.redo(tuple(self._items))
        if step is None:
            return None
        self._items = list(step[0])
        self.last_line = f"redid: {step[1]}"
        return step[1]

    def _index(self, index: int, *, allow_end: bool = False) -> int:
        n = len(self._items) + (1 if allow_end else 0)
        if not (isinstance(index, int) and 0 <= index < n):
            raise EditRefused(f"index = {index!r}: must be in [0, {n - 1}]" if n else "the path is empty")
        return index

    def _check_room(self) -> None:
        if len(self._items) >= MAX_EDIT_WAYPOINTS:
            raise EditRefused(f"waypoints = {len(self._items)}: at most {MAX_EDIT_WAYPOINTS}")

    def add(self, x_m: float, y_m: float, heading_deg: float | None = None) -> int:
        """Append a waypoint; the heading defaults to the previous one's (0° for the first)."""
        self._check_room()
        if heading_deg is None:
            heading_deg = math.degrees(self._items[-1].heading_rad) if self._items else 0.0
        i = len(self._items)
        wp = validate_waypoint(x_m, y_m, heading_deg, self._half, where=f"waypoints[{i}]")
        self.checkpoint(f"added waypoint {i} at ({wp.x_m:.2f}, {wp.y_m:.2f}) m")
        self._items.append(wp)
        return i

    def insert_after(self, index: int) -> int:
        """Insert a waypoint halfway between ``index`` and the next (or 0.5 m beyond the last)."""
        self._check_room()
        i = self._index(index)
        a = self._items[i]
        if i + 1 < len(self._items):
            b = self._items[i + 1]
            x, y = (a.x_m + b.x_m) / 2.0, (a.y_m + b.y_m) / 2.0
        else:
            x = a.x_m + 0.5 * math.cos(a.heading_rad)
            y = a.y_m + 0.5 * math.sin(a.heading_rad)
            x = min(max(x, -self._half), self._half)
            y = min(max(y, -self._half), self._half)
        wp = validate_waypoint(x, y, math.degrees(a.heading_rad), self._half, where=f"waypoints[{i + 1}]")
        self.checkpoint(f"inserted waypoint {i + 1} at ({wp.x_m:.2f}, {wp.y_m:.2f}) m")
        self._items.insert(i + 1, wp)
        return i + 1

    def delete(self, index: int) -> None:
        i = self._index(index)
        w = self._items[i]
        self.checkpoint(f"deleted waypoint {i} at ({w.x_m:.2f}, {w.y_m:.2f}) m")
        del self._items[i]

    def set(self, index: int, x_m: float, y_m: float, heading_deg: float, *, record: bool = True) -> None:
        """Replace waypoint ``index``; ``record=False`` skips the undo checkpoint (mid-drag)."""
        i = self._index(index)
        wp = validate_waypoint(x_m, y_m, heading_deg, self._half, where=f"waypoints[{i}]")
        if record:
            self.checkpoint(describe_move(i, self._items[i], wp) or f"set waypoint {i} (unchanged)")
        self._items[i] = wp

    def move(self, index: int, offset: int) -> int:
        """Swap waypoint ``index`` with its neighbour ``offset`` (±1) places away; new index."""
        i = self._index(index)
        j = i + offset
        if offset not in (-1, 1) or not 0 <= j < len(self._items):
            raise EditRefused(f"waypoints[{i}] cannot move {'up' if offset < 0 else 'down'}")
        self.checkpoint(f"moved waypoint {i} {'up' if offset < 0 else 'down'} (now {j})")
        self._items[i], self._items[j] = self._items[j], self._items[i]
        return j

    def replace_all(self, waypoints: Sequence[Waypoint], source: str = "a loaded path") -> None:
        """Load a whole path (preset, saved or file: ``source`` names it in the undo line);
        refused if any point is outside the arena."""
        if len(waypoints) > MAX_EDIT_WAYPOINTS:
            raise EditRefused(f"waypoints = {len(waypoints)}: at most {MAX_EDIT_WAYPOINTS}")
        checked = [
            validate_waypoint(w.x_m, w.y_m, math.degrees(w.heading_rad), self._half, where=f"waypoints[{k}]")
            for k, w in enumerate(waypoints)
        ]
        self.checkpoint(describe_replace(len(self._items), len(checked), source))
        self._items = checked

    def clear(self) -> None:
        if self._items:
            self.checkpoint(f"cleared {_count(len(self._items))}")
            self._items = []


def describe_move(index: int, before: Waypoint, after: Waypoint) -> str | None:
    """``moved waypoint 3: heading 90.0° → 86.7°`` or ``… (1.50, 1.00) → (2.10, 1.00) m`` (both
    parts when both changed); None if neither changed at the shown precision (1 cm, 0.1°)."""
    parts = []
    if (round(before.x_m, 2), round(before.y_m, 2)) != (round(after.x_m, 2), round(after.y_m, 2)):
        parts.append(f"({before.x_m:.2f}, {before.y_m:.2f}) → ({after.x_m:.2f}, {after.y_m:.2f}) m")
    hb = normalize_heading_deg(math.degrees(before.heading_rad))
    ha = normalize_heading_deg(math.degrees(after.heading_rad))
    if f"{hb:.1f}" != f"{ha:.1f}":
        parts.append(f"heading {hb:.1f}° → {ha:.1f}°")
    return f"moved waypoint {index}: " + ", ".join(parts) if parts else None


def describe_replace(old_count: int, new_count: int, source: str) -> str:
    """``replaced 3 waypoints with preset “3 m line” (2 waypoints)``."""
    return f"replaced {_count(old_count)} with {source} ({_count(new_count)})"


def _count(n: int) -> str:
    return f"{n} waypoint" if n == 1 else f"{n} waypoints"


def _wp(x_m: float, y_m: float, heading_deg: float) -> Waypoint:
    return Waypoint(x_m, y_m, math.radians(heading_deg))


#: The paper's experiments (section VII), starting at the origin facing +x.
PRESETS: dict[str, tuple[Waypoint, ...]] = {
    "90° rotation in place": (_wp(0.0, 0.0, 0.0), _wp(0.0, 0.0, 90.0)),
    "3 m line": (_wp(0.0, 0.0, 0.0), _wp(3.0, 0.0, 0.0)),
    "3×3 m L path": (_wp(0.0, 0.0, 0.0), _wp(3.0, 0.0, 0.0), _wp(3.0, 0.0, 90.0), _wp(3.0, 3.0, 90.0)),
}
