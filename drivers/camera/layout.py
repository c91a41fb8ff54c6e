"""The marker layout: which ArUco dictionary, where the ground markers lie in the world, how the
robot's marker is mounted and, optionally, where the camera is and its lens calibration.

JSON form (units in every name; ``yaw_deg`` CCW from world +x, REP-103)::

    {
      "dictionary": "DICT_4X4_50",
      "ground_markers": [{"id": 0, "x_m": 0.0, "y_m": 0.0, "size_m": 0.2, "yaw_deg": 0.0}, ...],
      "robot_marker": {"id": 10, "size_m": 0.15, "offset_x_m": 0.0, "offset_y_m": 0.0,
                       "yaw_deg": 0.0, "height_m": 0.25},
      "camera": {"x_m": 1.5, "y_m": 1.0, "z_m": 3.0},
      "intrinsics": {"fx_px": 900, "fy_px": 900, "cx_px": 640, "cy_px": 360,
                     "distortion": [k1, k2, p1, p2, k3]}
    }

A marker's own frame: x from the left to the right edge of the printed image, y from its bottom
to its top edge, seen from above. Its ``x_m``, ``y_m`` are the centre of the black square and
``size_m`` the side of the black square (not of the paper). ArUco's corner 0 is the printed
image's top-left, then clockwise: top-right, bottom-right, bottom-left, so the edge from corner
0 to corner 1 points along the marker's +x.

The robot marker sits at ``offset_*_m`` in the robot's body frame (x forward, y left), its +x
turned ``yaw_deg`` CCW from the body's +x, ``height_m`` above the ground. A marker above the
ground is seen displaced away from the point under the camera; ``camera`` (the lens centre in
world coordinates) corrects that and is required when ``height_m`` > 0. ``yaw_deg`` of the
robot marker defaults to 0 and ``camera``, ``intrinsics`` are optional. Unknown fields are
errors (a typo such as ``size`` for ``size_m`` would otherwise pass silently).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from omniball.drivers.json_file import load_json_file
from omniball.planner.errors import InvalidParameter
from omniball.planner.params import require_finite, require_positive_finite

FloatArray = npt.NDArray[np.float64]

# Name → number of markers. Names are cv2.aruco attribute names; looked up there at detection.
DICTIONARIES: dict[str, int] = {
    **{f"DICT_{n}X{n}_{m}": m for n in (4, 5, 6, 7) for m in (50, 100, 250, 1000)},
    "DICT_ARUCO_ORIGINAL": 1024,
    "DICT_APRILTAG_16h5": 30,
    "DICT_APRILTAG_25h9": 35,
    "DICT_APRILTAG_36h10": 2320,
    "DICT_APRILTAG_36h11": 587,
}
MIN_GROUND_MARKERS = 4
MAX_SIZE_M = 5.0
MAX_COORD_M = 1000.0
_DISTORTION_LENGTHS = (4, 5, 8, 12, 14)


@dataclass(frozen=True, slots=True)
class GroundMarker:
    """A marker fixed on the ground: id, centre (m), side of the black square (m), yaw (rad)."""

    id: int
    x_m: float
    y_m: float
    size_m: float
    yaw_rad: float = 0.0

    def corners_world(self) -> FloatArray:
        """World x, y (m) of ArUco corners 0..3 (top-left, top-right, bottom-right, bottom-left)."""
        return marker_corners(self.x_m, self.y_m, self.size_m, self.yaw_rad)


@dataclass(frozen=True, slots=True)
class RobotMarker:
    """The marker on the robot: id, side (m), offset in the body frame (m), yaw of its +x from
    the body +x (rad, CCW) and its height above the ground (m)."""

    id: int
    size_m: float
    offset_x_m: float = 0.0
    offset_y_m: float = 0.0
    yaw_rad: float = 0.0
    height_m: float = 0.0


@dataclass(frozen=True, slots=True)
class CameraPosition:
    """The camera's lens centre in the world frame (m); ``z_m`` is its height above the ground."""

    x_m: float
    y_m: float
    z_m: float


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """Pinhole matrix (px) and OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...])."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, ...] = ()

    def matrix(self) -> FloatArray:
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]], dtype=np.float64
        )


@dataclass(frozen=True, slots=True)
class MarkerLayout:
    """A validated layout; build it with :func:`layout_from_json` or :func:`load_layout`."""

    dictionary: str
    ground_markers: tuple[GroundMarker, ...]
    robot_marker: RobotMarker
    camera: CameraPosition | None = None
    intrinsics: Intrinsics | None = None

    def ground_by_id(self) -> dict[int, GroundMarker]:
        return {m.id: m for m in self.ground_markers}

    def to_json(self) -> dict[str, Any]:
        """The JSON edge form (degrees), accepted back by :func:`layout_from_json`."""
        r = self.robot_marker
        out: dict[str, Any] = {
            "dictionary": self.dictionary,
            "ground_markers": [
                {
                    "id": m.id,
                    "x_m": m.x_m,
                    "y_m": m.y_m,
                    "size_m": m.size_m,
                    "yaw_deg": math.degrees(m.yaw_rad),
                }
                for m in self.ground_markers
            ],
            "robot_marker": {
                "id": r.id,
                "size_m": r.size_m,
                "offset_x_m": r.offset_x_m,
                "offset_y_m": r.offset_y_m,
                "yaw_deg": math.degrees(r.yaw_rad),
                "height_m": r.height_m,
            },
        }
        if self.camera is not None:
            out["camera"] = {"x_m": self.camera.x_m, "y_m": self.camera.y_m, "z_m": self.camera.z_m}
        if self.intrinsics is not None:
            i = self.intrinsics
            out["intrinsics"] = {
                "fx_px": i.fx_px,
                "fy_px": i.fy_px,
                "cx_px": i.cx_px,
                "cy_px": i.cy_px,
                "distortion": list(i.distortion),
            }
        return out


def marker_corners(x_m: float, y_m: float, size_m: float, yaw_rad: float) -> FloatArray:
    """World x, y of a square marker's ArUco corners 0..3 given its centre, side and yaw."""
    h = 0.5 * size_m
    local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]], dtype=np.float64)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rot = np.array([[c, -s], [s, c]], dtype=np.float64)
    out: FloatArray = local @ rot.T + np.array([x_m, y_m], dtype=np.float64)
    return out


def _object(where: str, data: object, required: Sequence[str], optional: Sequence[str]) -> Mapping[str, Any]:
    if not isinstance(data, Mapping):
        raise InvalidParameter(where, data, "must be an object")
    allowed = [*required, *optional]
    for k in data:
        if k not in allowed:
            raise InvalidParameter(f"{where}.{k}", data[k], f"unknown field; expected one of {allowed}")
    for k in required:
        if k not in data:
            raise InvalidParameter(f"{where}.{k}", None, "is required")
    return data


def _marker_id(where: str, value: object, dictionary: str) -> int:
    count = DICTIONARIES[dictionary]
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidParameter(where, value, "must be an integer")
    if not 0 <= value < count:
        raise InvalidParameter(where, value, f"must be within [0, {count - 1}] for {dictionary}")
    return value


def _coord(where: str, value: object) -> float:
    v = require_finite(where, value)
    if abs(v) > MAX_COORD_M:
        raise InvalidParameter(where, value, f"must be within ±{MAX_COORD_M:g} m")
    return v


def _size(where: str, value: object) -> float:
    v = require_positive_finite(where, value)
    if v > MAX_SIZE_M:
        raise InvalidParameter(where, value, f"must be <= {MAX_SIZE_M:g} m")
    return v


def _yaw(where: str, obj: Mapping[str, Any]) -> float:
    return math.radians(require_finite(where, obj["yaw_deg"])) if "yaw_deg" in obj else 0.0


def _ground(where: str, data: object, dictionary: str) -> GroundMarker:
    obj = _object(where, data, ("id", "x_m", "y_m", "size_m"), ("yaw_deg",))
    return GroundMarker(
        id=_marker_id(f"{where}.id", obj["id"], dictionary),
        x_m=_coord(f"{where}.x_m", obj["x_m"]),
        y_m=_coord(f"{where}.y_m", obj["y_m"]),
        size_m=_size(f"{where}.size_m", obj["size_m"]),
        yaw_rad=_yaw(f"{where}.yaw_deg", obj),
    )


def _robot(where: str, data: object, dictionary: str) -> RobotMarker:
    obj = _object(where, data, ("id", "size_m"), ("offset_x_m", "offset_y_m", "yaw_deg", "height_m"))
    height = require_finite(f"{where}.height_m", obj.get("height_m", 0.0))
    if not 0.0 <= height <= MAX_SIZE_M:
        raise InvalidParameter(f"{where}.height_m", obj["height_m"], f"must be within [0, {MAX_SIZE_M:g}] m")
    return RobotMarker(
        id=_marker_id(f"{where}.id", obj["id"], dictionary),
        size_m=_size(f"{where}.size_m", obj["size_m"]),
        offset_x_m=_coord(f"{where}.offset_x_m", obj.get("offset_x_m", 0.0)),
        offset_y_m=_coord(f"{where}.offset_y_m", obj.get("offset_y_m", 0.0)),
        yaw_rad=_yaw(f"{where}.yaw_deg", obj),
        height_m=height,
    )


def _camera(where: str, data: object) -> CameraPosition:
    obj = _object(where, data, ("x_m", "y_m", "z_m"), ())
    z = _coord(f"{where}.z_m", obj["z_m"])
    if z <= 0.0:
        raise InvalidParameter(f"{where}.z_m", obj["z_m"], "must be > 0 (the camera is above the ground)")
    return CameraPosition(_coord(f"{where}.x_m", obj["x_m"]), _coord(f"{where}.y_m", obj["y_m"]), z)


def _intrinsics(where: str, data: object) -> Intrinsics:
    obj = _object(where, data, ("fx_px", "fy_px", "cx_px", "cy_px"), ("distortion",))
    dist_raw = obj.get("distortion", [])
    if not isinstance(dist_raw, list) or (dist_raw and len(dist_raw) not in _DISTORTION_LENGTHS):
        raise InvalidParameter(
            f"{where}.distortion",
            dist_raw,
            f"must be a list of {', '.join(map(str, _DISTORTION_LENGTHS))} numbers",
        )
    dist = tuple(require_finite(f"{where}.distortion[{i}]", v) for i, v in enumerate(dist_raw))
    return Intrinsics(
        fx_px=require_positive_finite(f"{where}.fx_px", obj["fx_px"]),
        fy_px=require_positive_finite(f"{where}.fy_px", obj["fy_px"]),
        cx_px=require_finite(f"{where}.cx_px", obj["cx_px"]),
        cy_px=require_finite(f"{where}.cy_px", obj["cy_px"]),
        distortion=dist,
    )


def layout_from_json(data: object, where: str = "layout") -> MarkerLayout:
    """Validate a parsed layout; errors are InvalidParameter naming ``layout.<field>``."""
    obj = _object(where, data, ("dictionary", "ground_markers", "robot_marker"), ("camera", "intrinsics"))
    dictionary = obj["dictionary"]
    if not isinstance(dictionary, str) or dictionary not in DICTIONARIES:
        raise InvalidParameter(f"{where}.dictionary", dictionary, f"must be one of {sorted(DICTIONARIES)}")
    raw = obj["ground_markers"]
    if not isinstance(raw, list):
        raise InvalidParameter(f"{where}.ground_markers", raw, "must be a list")
    if len(raw) < MIN_GROUND_MARKERS:
        raise InvalidParameter(
            f"{where}.ground_markers", f"{len(raw)} markers", f"needs at least {MIN_GROUND_MARKERS} markers"
        )
    ground = tuple(_ground(f"{where}.ground_markers[{i}]", m, dictionary) for i, m in enumerate(raw))
    seen: dict[int, int] = {}
    for i, m in enumerate(ground):
        if m.id in seen:
            raise InvalidParameter(
                f"{where}.ground_markers[{i}].id", m.id, f"duplicates ground_markers[{seen[m.id]}].id"
            )
        seen[m.id] = i
    for i, a in enumerate(ground):
        for j in range(i):
            b = ground[j]
            if math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < 0.5 * (a.size_m + b.size_m):
                raise InvalidParameter(
                    f"{where}.ground_markers[{i}]", (a.x_m, a.y_m), f"overlaps ground_markers[{j}]"
                )
    robot = _robot(f"{where}.robot_marker", obj["robot_marker"], dictionary)
    if robot.id in seen:
        raise InvalidParameter(
            f"{where}.robot_marker.id", robot.id, "must differ from every ground marker id"
        )
    camera = _camera(f"{where}.camera", obj["camera"]) if "camera" in obj else None
    if robot.height_m > 0.0:
        if camera is None:
            raise InvalidParameter(
                f"{where}.camera",
                None,
                "is required when robot_marker.height_m > 0 (it corrects the parallax)",
            )
        if robot.height_m >= camera.z_m:
            raise InvalidParameter(
                f"{where}.robot_marker.height_m", robot.height_m, f"must be below camera.z_m ({camera.z_m:g})"
            )
    intrinsics = _intrinsics(f"{where}.intrinsics", obj["intrinsics"]) if "intrinsics" in obj else None
    return MarkerLayout(dictionary, ground, robot, camera, intrinsics)


def load_layout(path: str | Path, what: str = "--layout") -> MarkerLayout:
    """Read and validate a layout JSON file. A missing file or bad JSON is an InvalidParameter
    naming ``what`` and the path; a bad field names ``layout.<field>``."""
    # The same strict, size- and depth-capped reader as every other JSON input file.
    return layout_from_json(load_json_file(path, what))
