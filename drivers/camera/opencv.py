"""The one place that imports ``cv2``, lazily, so the project imports and tests without it.

``cv2`` is returned as ``Any``: its bundled stubs change between 4.8 and 5.x, and mypy must pass
with or without the extra installed. Callers convert every array that leaves OpenCV with
``np.asarray(..., dtype=...)`` so the rest of the package is typed.
"""

from __future__ import annotations

import importlib
from typing import Any

from omniball.drivers.camera.errors import OpenCVMissing

_cv2: Any = None


def cv2_module() -> Any:
    """The ``cv2`` module; raises :class:`OpenCVMissing` if it or its ArUco detector is absent."""
    global _cv2
    if _cv2 is not None:
        return _cv2
    try:
        mod: Any = importlib.import_module("cv2")
    except ImportError as exc:
        raise OpenCVMissing(f"import cv2 failed: {exc}") from None
    aruco = getattr(mod, "aruco", None)
    if aruco is None or not hasattr(aruco, "ArucoDetector"):
        version = getattr(mod, "__version__", "?")
        raise OpenCVMissing(f"cv2 {version} has no cv2.aruco.ArucoDetector (needs >= 4.7)")
    _cv2 = mod
    return mod


def opencv_available() -> bool:
    """True if :func:`cv2_module` would succeed."""
    try:
        cv2_module()
    except OpenCVMissing:
        return False
    return True


def open_capture(cv2: Any, target: int | str) -> Any:
    """``cv2.VideoCapture(target)`` with OpenCV's own warnings silenced while it tries the
    backends (a missing camera otherwise prints two ``[ WARN ]`` lines before our one-line
    error)."""
    log = getattr(getattr(cv2, "utils", None), "logging", None)
    if log is None:
        return cv2.VideoCapture(target)
    previous = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_ERROR)
    try:
        return cv2.VideoCapture(target)
    finally:
        log.setLogLevel(previous)


def undistort_points(
    cv2: Any, points_px: Any, camera_matrix: Any, distortion: Any, iterations: int, eps: float
) -> Any:
    """``cv2.undistortPoints`` back to pixels (P = the camera matrix) with an explicit stopping
    rule: OpenCV 4.x calls that variant ``undistortPointsIter``, 5.x gives ``undistortPoints`` a
    ``criteria`` argument. Returns what OpenCV returns, shape (N, 1, 2)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, eps)
    pts = points_px.reshape(-1, 1, 2)
    if hasattr(cv2, "undistortPointsIter"):
        return cv2.undistortPointsIter(pts, camera_matrix, distortion, None, camera_matrix, crit)
    return cv2.undistortPoints(pts, camera_matrix, distortion, R=None, P=camera_matrix, criteria=crit)
