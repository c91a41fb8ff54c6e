"""Image → ground-plane homography from the ground markers, and the parallax correction for a
marker above the ground. Pure numpy (no OpenCV): the fit is a Hartley-normalised DLT over every
corner of every ground marker seen (4 per marker), so 4 markers give 16 correspondences.

Image points are pixels (x right, y down; pixel centres at integers, as OpenCV reports them),
already undistorted when the layout has intrinsics. World points are metres on the ground (z = 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.drivers.camera.layout import CameraPosition, MarkerLayout

FloatArray = npt.NDArray[np.float64]

# Below this ratio of the two smallest singular values the points do not fix a homography
# (all collinear, or repeated): the fit is refused rather than returned with noise in it.
_MIN_SINGULAR_GAP = 1e-9


@dataclass(frozen=True, slots=True)
class GroundHomography:
    """A fitted image → ground map. ``image_to_world`` is 3×3 (normalised so [2, 2] = 1);
    ``marker_ids`` the ground markers it was fitted on; residuals are the distances (m) on the
    ground between each fitted corner and its layout position: RMS over all corners, the
    largest, and the RMS per marker (``(id, rms_m)`` pairs, in ``marker_ids`` order)."""

    image_to_world: FloatArray
    marker_ids: tuple[int, ...]
    residual_rms_m: float
    residual_max_m: float
    marker_residuals_m: tuple[tuple[int, float], ...]

    def to_world(self, points_px: FloatArray) -> FloatArray:
        """Map (N, 2) image points to (N, 2) ground points (m)."""
        return apply_homography(self.image_to_world, points_px)


def _normaliser(points: FloatArray) -> FloatArray:
    centre = points.mean(axis=0)
    spread = float(np.sqrt(((points - centre) ** 2).sum(axis=1)).mean())
    scale = math.sqrt(2.0) / spread if spread > 0.0 else 1.0
    return np.array(
        [[scale, 0.0, -scale * centre[0]], [0.0, scale, -scale * centre[1]], [0.0, 0.0, 1.0]],
        dtype=np.float64,
    )


def fit_homography(src: FloatArray, dst: FloatArray) -> FloatArray | None:
    """The 3×3 homography H with dst ~ H·src (least squares on normalised points, DLT), or None
    when the (N ≥ 4, 2) point sets do not determine one."""
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2 or src.shape[0] < 4:
        return None
    t_src, t_dst = _normaliser(src), _normaliser(dst)
    ones = np.ones((src.shape[0], 1), dtype=np.float64)
    s = (np.hstack([src, ones]) @ t_src.T)[:, :2]
    d = (np.hstack([dst, ones]) @ t_dst.T)[:, :2]
    n = s.shape[0]
    a = np.zeros((2 * n, 9), dtype=np.float64)
    x, y, u, v = s[:, 0], s[:, 1], d[:, 0], d[:, 1]
    a[0::2, 0], a[0::2, 1], a[0::2, 2] = -x, -y, -1.0
    a[0::2, 6], a[0::2, 7], a[0::2, 8] = u * x, u * y, u
    a[1::2, 3], a[1::2, 4], a[1::2, 5] = -x, -y, -1.0
    a[1::2, 6], a[1::2, 7], a[1::2, 8] = v * x, v * y, v
    _, sv, vt = np.linalg.svd(a)
    if sv.shape[0] < 9 or sv[-2] <= _MIN_SINGULAR_GAP * sv[0]:
        return None
    hn = vt[-1].reshape(3, 3)
    h: FloatArray = np.linalg.inv(t_dst) @ hn @ t_src
    if not np.all(np.isfinite(h)) or abs(h[2, 2]) < 1e-12:
        return None
    out: FloatArray = h / h[2, 2]
    return out


def apply_homography(h: FloatArray, points: FloatArray) -> FloatArray:
    """(N, 2) points through the 3×3 homography ``h``."""
    ones = np.ones((points.shape[0], 1), dtype=np.float64)
    p = np.hstack([points.astype(np.float64), ones]) @ h.T
    out: FloatArray = p[:, :2] / p[:, 2:3]
    return out


def fit_ground(
    corners_px: Mapping[int, FloatArray], layout: MarkerLayout, min_markers: int
) -> GroundHomography | None:
    """Fit the image → ground homography on the ground markers among ``corners_px`` (marker id →
    (4, 2) ArUco corners in pixels); None with fewer than ``min_markers`` of them, or when the
    corners do not determine a homography."""
    known = layout.ground_by_id()
    ids = tuple(sorted(i for i in corners_px if i in known))
    if len(ids) < max(1, min_markers):
        return None
    src = np.vstack([corners_px[i] for i in ids]).astype(np.float64)
    dst = np.vstack([known[i].corners_world() for i in ids])
    h = fit_homography(src, dst)
    if h is None:
        return None
    err = np.linalg.norm(apply_homography(h, src) - dst, axis=1)
    per_marker = tuple((i, float(np.sqrt(np.mean(err[4 * k : 4 * k + 4] ** 2)))) for k, i in enumerate(ids))
    return GroundHomography(
        image_to_world=h,
        marker_ids=ids,
        residual_rms_m=float(np.sqrt(np.mean(err**2))),
        residual_max_m=float(err.max()),
        marker_residuals_m=per_marker,
    )


def correct_parallax(ground_xy: FloatArray, camera: CameraPosition, height_m: float) -> FloatArray:
    """Where points at ``height_m`` above the ground really are, given where the ground
    homography put them (``ground_xy``, (N, 2) m).

    Seen from the lens centre C, a point P at height h lands on the ground at
    G = C + (P − C)·z/(z − h): a scaling about the point under the camera by z/(z − h),
    whatever the camera's tilt. So P = N + (G − N)·(z − h)/z with N = (C.x, C.y).
    """
    if height_m == 0.0:
        return ground_xy
    nadir = np.array([camera.x_m, camera.y_m], dtype=np.float64)
    out: FloatArray = nadir + (ground_xy - nadir) * ((camera.z_m - height_m) / camera.z_m)
    return out
