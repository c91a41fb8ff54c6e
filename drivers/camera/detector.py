"""ArUco detection in one frame and the robot's world pose from it.

Per frame: detect every marker, refine its corners from its four edges (``refine.py``; in
undistorted pixels when the layout has intrinsics), fit the image → ground homography on the
ground markers seen (at least ``min_ground_markers``; when fewer are seen, because the robot or
a person covers some, the last fitted homography is kept — the camera is fixed — and the result
says so), map the robot marker's corners to the ground, correct their parallax for the marker's
height, then

* position: the marker centre is the mean of its 4 world corners, minus the mounting offset
  turned by the heading;
* heading: the marker's +x is the sum of its two x-edges (0→1, 3→2) and its two y-edges
  (3→0, 2→1) turned by −90°; θ = atan2 of that − the mounting yaw, wrapped to (−π, π].

The robot marker seen twice (two robots, a reflection) is ambiguous and gives no pose.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
import numpy.typing as npt
from omniball.drivers.camera.homography import GroundHomography, correct_parallax, fit_ground
from omniball.drivers.camera.layout import MIN_GROUND_MARKERS, MarkerLayout, RobotMarker
from omniball.drivers.camera.opencv import cv2_module, undistort_points
from omniball.drivers.camera.refine import refine_corners
from omniball.drivers.pose_source import PoseSample
from omniball.planner.errors import InvalidParameter
from omniball.planner.state import Pose2D, compose, wrap_angle

FloatArray = npt.NDArray[np.float64]
ImageU8 = npt.NDArray[np.uint8]


class PoseStatus(Enum):
    """Why a frame did or did not give a pose."""

    OK = "ok"
    NO_GROUND_PLANE = "no ground plane"  # too few ground markers, and none fitted before
    MARKER_NOT_SEEN = "robot marker not seen"
    MARKER_SEEN_TWICE = "robot marker seen twice"


@dataclass(frozen=True, slots=True)
class MarkerSighting:
    """One detected marker: its id, ArUco's corners 0..3 in image pixels (as detected, for
    drawing), and the corners used for the geometry (undistorted pixels; edge-refined when
    ``refined``, else ArUco's), each of shape (4, 2)."""

    id: int
    corners_px: FloatArray
    corners_undistorted_px: FloatArray
    refined: bool


@dataclass(frozen=True, slots=True)
class RobotSighting:
    """The robot marker on the ground: robot pose (m, rad), the marker centre (m) and its
    measured side (m; compare with the layout's ``size_m`` to check height and camera)."""

    pose: Pose2D
    marker_x_m: float
    marker_y_m: float
    measured_size_m: float


@dataclass(frozen=True, slots=True)
class FrameResult:
    """What one frame gave. ``t_s``: capture time on the source's clock; ``homography_fresh``:
    fitted on this frame (False: held from an earlier one, or None); ``detect_ms``: wall time of
    the analysis."""

    t_s: float
    frame_index: int
    markers: tuple[MarkerSighting, ...]
    homography: GroundHomography | None
    homography_fresh: bool
    status: PoseStatus
    robot: RobotSighting | None
    detect_ms: float

    def pose_sample(self) -> PoseSample | None:
        """The pose sample of this frame, or None when the robot was not located."""
        return None if self.robot is None else PoseSample(self.t_s, self.robot.pose)

    def ground_ids(self, layout: MarkerLayout) -> tuple[int, ...]:
        known = layout.ground_by_id()
        return tuple(sorted({m.id for m in self.markers if m.id in known}))


def robot_pose_from_corners(corners_xy: FloatArray, marker: RobotMarker) -> RobotSighting:
    """Robot pose from the (4, 2) world corners (m) of its marker, parallax already corrected."""
    c0, c1, c2, c3 = corners_xy
    ex = (c1 - c0) + (c2 - c3)
    ey = (c0 - c3) + (c1 - c2)
    d = ex + np.array([ey[1], -ey[0]])
    marker_yaw = math.atan2(float(d[1]), float(d[0]))
    heading = wrap_angle(marker_yaw - marker.yaw_rad)
    centre = corners_xy.mean(axis=0)
    # The robot is at the marker centre composed with the inverse of the marker's offset.
    at_centre = Pose2D(float(centre[0]), float(centre[1]), heading)
    robot = compose(at_centre, Pose2D(-marker.offset_x_m, -marker.offset_y_m, 0.0))
    x, y = robot.x_m, robot.y_m
    sides = np.linalg.norm(corners_xy - np.roll(corners_xy, -1, axis=0), axis=1)
    return RobotSighting(Pose2D(x, y, heading), float(centre[0]), float(centre[1]), float(sides.mean()))


def _detector_parameters(cv2: Any) -> Any:
    params = cv2.aruco.DetectorParameters()
    # Candidates are found on a 3×3-blurred copy (sensor noise otherwise makes thousands of
    # tiny contours: 50–190 ms a frame instead of 2–6 ms at 1280×720), with two thresholding
    # windows instead of three and no candidate under 4 % of the image size in perimeter.
    params.adaptiveThreshWinSizeMin = 7
    params.adaptiveThreshWinSizeMax = 23
    params.adaptiveThreshWinSizeStep = 16
    params.minMarkerPerimeterRate = 0.04
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
    return params


class FrameAnalyzer:
    """Detects the layout's markers in frames and locates the robot; see the module docstring.

    Keeps one piece of state, the last fitted homography, so feed it the frames of one camera in
    order. Not thread-safe: one analyzer per capture thread.
    """

    def __init__(self, layout: MarkerLayout, *, min_ground_markers: int = MIN_GROUND_MARKERS) -> None:
        if isinstance(min_ground_markers, bool) or not isinstance(min_ground_markers, int):
            raise InvalidParameter("min_ground_markers", min_ground_markers, "must be an integer")
        if not 1 <= min_ground_markers <= len(layout.ground_markers):
            raise InvalidParameter(
                "min_ground_markers",
                min_ground_markers,
                f"must be within [1, {len(layout.ground_markers)}] (the layout's ground markers)",
            )
        cv2 = cv2_module()
        self._cv2 = cv2
        self.layout = layout
        self.min_ground_markers = min_ground_markers
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, layout.dictionary))
        self._detector = cv2.aruco.ArucoDetector(dictionary, _detector_parameters(cv2))
        self._bits = int(dictionary.markerSize) + 2
        self._wanted = {m.id for m in layout.ground_markers} | {layout.robot_marker.id}
        intr = layout.intrinsics
        self._k = intr.matrix() if intr is not None else None
        self._dist = np.array(intr.distortion, dtype=np.float64) if intr is not None else None
        self._held: GroundHomography | None = None

    def detect(self, image: ImageU8) -> tuple[MarkerSighting, ...]:
        """Every marker of the layout found in a BGR or grey image, sorted by id."""
        cv2 = self._cv2
        grey = np.asarray(
            image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8
        )
        corners, ids, _ = self._detector.detectMarkers(cv2.GaussianBlur(grey, (3, 3), 0))
        if ids is None or len(corners) == 0:
            return ()
        undistort = self._undistort if self._dist is not None and self._dist.size > 0 else None
        keep = [n for n, i in enumerate(np.asarray(ids).ravel()) if int(i) in self._wanted]
        if not keep:
            return ()
        raw = np.stack([np.asarray(corners[n], dtype=np.float64).reshape(4, 2) for n in keep])
        fine, refined = refine_corners(cv2, grey, raw, self._bits, undistort)
        id_list = np.asarray(ids).ravel()
        out = [MarkerSighting(int(id_list[n]), raw[q], fine[q], bool(refined[q])) for q, n in enumerate(keep)]
        return tuple(sorted(out, key=lambda m: m.id))

    def _undistort(self, points_px: FloatArray) -> FloatArray:
        cv2 = self._cv2
        und = undistort_points(cv2, points_px, self._k, self._dist, 30, 1e-6)
        return np.asarray(und, dtype=np.float64).reshape(-1, 2)

    def analyze(self, image: ImageU8, t_s: float, frame_index: int = 0) -> FrameResult:
        """Detect, fit the ground plane and locate the robot in one frame captured at ``t_s``."""
        start = time.perf_counter()
        markers = self.detect(image)
        counts: dict[int, int] = {}
        for m in markers:
            counts[m.id] = counts.get(m.id, 0) + 1
        # A ground id seen twice cannot be told apart: leave it out of the fit.
        corners = {m.id: m.corners_undistorted_px for m in markers if counts[m.id] == 1}
        fitted = fit_ground(corners, self.layout, self.min_ground_markers)
        if fitted is not None:
            self._held = fitted
        homography = self._held
        robot_id = self.layout.robot_marker.id
        robot: RobotSighting | None = None
        if homography is None:
            status = PoseStatus.NO_GROUND_PLANE
        elif counts.get(robot_id, 0) == 0:
            status = PoseStatus.MARKER_NOT_SEEN
        elif counts[robot_id] > 1:
            status = PoseStatus.MARKER_SEEN_TWICE
        else:
            rm = self.layout.robot_marker
            ground = homography.to_world(corners[robot_id])
            if rm.height_m > 0.0 and self.layout.camera is not None:
                ground = correct_parallax(ground, self.layout.camera, rm.height_m)
            robot = robot_pose_from_corners(ground, rm)
            status = PoseStatus.OK
        return FrameResult(
            t_s=float(t_s),
            frame_index=int(frame_index),
            markers=markers,
            homography=homography,
            homography_fresh=fitted is not None,
            status=status,
            robot=robot,
            detect_ms=(time.perf_counter() - start) * 1000.0,
        )


def draw_overlay(image: ImageU8, result: FrameResult, layout: MarkerLayout) -> ImageU8:
    """A copy of the BGR ``image`` with the detections drawn: ground markers green, the robot
    marker orange with an arrow along its +x, and a status line (for the console page)."""
    cv2 = cv2_module()
    out = np.array(image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
    known = layout.ground_by_id()
    for m in result.markers:
        colour = (0, 200, 0) if m.id in known else (0, 140, 255)
        pts = np.round(m.corners_px).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, colour, 2, cv2.LINE_AA)
        x0, y0 = (int(v) for v in np.round(m.corners_px[0]))
        cv2.putText(out, str(m.id), (x0, y0 - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
        if m.id == layout.robot_marker.id:
            centre = m.corners_px.mean(axis=0)
            tip = 0.5 * (m.corners_px[1] + m.corners_px[2])
            tip = centre + 1.6 * (tip - centre)
            p0 = (round(float(centre[0])), round(float(centre[1])))
            p1 = (round(float(tip[0])), round(float(tip[1])))
            cv2.arrowedLine(out, p0, p1, colour, 2, cv2.LINE_AA, tipLength=0.3)
    if result.robot is not None:
        p = result.robot.pose
        text = f"x {p.x_m:.3f} m  y {p.y_m:.3f} m  heading {math.degrees(p.heading_rad):.1f} deg"
    else:
        text = result.status.value
    n = len(result.ground_ids(layout))
    text += f"  |  ground {n}/{len(layout.ground_markers)}"
    cv2.putText(out, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return out
