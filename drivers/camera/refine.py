"""Sub-pixel marker corners from the four outer edges of the black square.

ArUco's own corner refinement looks at a small window round each corner and, on a blurred
corner, lands about 0.2–0.4 px inside the square (measured on synthetic frames), with 0.25 px
of scatter. Here every outer edge is located instead at ``SAMPLES_PER_EDGE`` points along its
middle 70 %, each by the area under the intensity step across it (for a straight edge blurred
by any symmetric kernel, the distance from the profile's outer end to the edge equals the area
above the normalised profile), a straight line is fitted through each edge's points (in
undistorted pixels when the lens model is known) and the corners are the intersections of
adjacent lines. Corners are ArUco's order: 0 top-left, then clockwise on the printed image.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
ImageU8 = npt.NDArray[np.uint8]

SAMPLES_PER_EDGE = 24
_SPAN = (0.15, 0.85)  # part of each edge sampled: away from the corners, where edges meet
_STEP_PX = 0.25  # profile sampling step
_MIN_CONTRAST = 12.0  # grey levels between the black square and the white paper
_MAX_SHIFT_PX = 4.0  # a refined corner further than this from ArUco's is not trusted
_PASSES = 4  # profile measurements per edge point (the last one is kept)


def _fit_lines(points: FloatArray, mask: npt.NDArray[np.bool_]) -> tuple[FloatArray, FloatArray]:
    """Total-least-squares lines through the masked points of each row of (L, K, 2) points:
    (L, 2) centroids and (L, 2) unit normals, closed form (the 2×2 scatter's eigenvector)."""
    w = mask.astype(np.float64)
    n = np.maximum(w.sum(axis=1), 1.0)
    centre = (points * w[..., None]).sum(axis=1) / n[:, None]
    d = points - centre[:, None, :]
    sxx = (w * d[..., 0] ** 2).sum(axis=1)
    syy = (w * d[..., 1] ** 2).sum(axis=1)
    sxy = (w * d[..., 0] * d[..., 1]).sum(axis=1)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # direction of the line
    normal = np.column_stack([-np.sin(theta), np.cos(theta)])
    return centre, normal


def _robust_lines(
    points: FloatArray, mask: npt.NDArray[np.bool_]
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """:func:`_fit_lines`, then again without the points more than 3 RMS (and 0.3 px) off."""
    centre, normal = _fit_lines(points, mask)
    res = ((points - centre[:, None, :]) * normal[:, None, :]).sum(axis=-1)
    rms = np.sqrt((np.where(mask, res, 0.0) ** 2).sum(axis=1) / np.maximum(mask.sum(axis=1), 1))
    mask = mask & (np.abs(res) <= np.maximum(0.3, 3.0 * rms)[:, None])
    centre, normal = _fit_lines(points, mask)
    return centre, normal, mask


def _edge_offsets(
    cv2: Any, grey: ImageU8, base: FloatArray, outward: FloatArray, half: FloatArray
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Offset (px, outward positive) of the edge from each (M, 4, K) sample point, measured on
    a profile of ±``half`` px along ``outward``, and whether the profile showed a clear step."""
    m, _, k, _ = base.shape
    j = int(np.ceil(2.0 * half.max() / _STEP_PX)) + 1
    offsets = half[:, None] * np.linspace(-1.0, 1.0, j)[None, :]  # (M, J)
    pts = base[:, :, :, None, :] + offsets[:, None, None, :, None] * outward[:, :, None, None, :]
    map_x = pts[..., 0].reshape(m * 4 * k, j).astype(np.float32)
    map_y = pts[..., 1].reshape(m * 4 * k, j).astype(np.float32)
    prof = np.asarray(
        cv2.remap(grey, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), dtype=np.float64
    ).reshape(m, 4, k, j)
    quarter = max(2, j // 4)
    dark = prof[..., :quarter].mean(axis=-1)
    bright = prof[..., -quarter:].mean(axis=-1)
    contrast = bright - dark
    ok = contrast >= _MIN_CONTRAST
    norm = np.clip((prof - dark[..., None]) / np.where(ok, contrast, 1.0)[..., None], -0.5, 1.5)
    step = (2.0 * half / (j - 1))[:, None, None]
    # Trapezoid rule on the normalised profile; for a step at s0 in [-h, h] the area is h - s0.
    area = step * (norm.sum(axis=-1) - 0.5 * (norm[..., 0] + norm[..., -1]))
    pos = half[:, None, None] - area
    ok &= np.abs(pos) < (half[:, None, None] - 0.5)
    return pos, ok


def refine_corners(
    cv2: Any,
    grey: ImageU8,
    corners_px: FloatArray,
    bits: int,
    undistort: Callable[[FloatArray], FloatArray] | None = None,
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Refined corners of M markers whose approximate corners are ``corners_px`` ((M, 4, 2), as
    detected, in image pixels), and for each marker whether its edges could be measured (not
    where contrast is low, an edge is partly hidden or the marker is under 12 px); where not,
    the row holds the input corners (undistorted). ``bits``: marker cells across the black
    square, border included (6 for a 4×4 dictionary). ``undistort`` maps (N, 2) image pixels to
    undistorted pixels; the corners returned are then undistorted pixels."""
    c = corners_px.astype(np.float64).reshape(-1, 4, 2)
    m = c.shape[0]
    ref = c if undistort is None else undistort(c.reshape(-1, 2)).reshape(m, 4, 2)
    if m == 0:
        return ref, np.zeros(0, dtype=bool)
    edges = np.roll(c, -1, axis=1) - c  # (M, 4, 2): edge e runs from corner e to e + 1
    lengths = np.linalg.norm(edges, axis=2)
    along = edges / np.maximum(lengths, 1e-9)[..., None]
    outward = np.stack([along[..., 1], -along[..., 0]], axis=-1)  # corners run clockwise on screen
    # Half-width of each marker's profile: inside, it stays within the black border cell.
    half = np.clip(0.45 * lengths.min(axis=1) / bits, 1.5, 6.0)  # (M,)
    t = np.linspace(_SPAN[0], _SPAN[1], SAMPLES_PER_EDGE)
    k = SAMPLES_PER_EDGE
    base = c[:, :, None, :] + t[None, None, :, None] * edges[:, :, None, :]  # (M, 4, K, 2)
    start = base
    # The area estimate is pulled towards the profile's centre when the blurred step does not
    # reach its plateaus inside the window, so the windows are re-centred on the fitted edges.
    for _ in range(_PASSES - 1):
        pos, ok = _edge_offsets(cv2, grey, base, outward, half)
        found = (base + pos[..., None] * outward[:, :, None, :]).reshape(m * 4, k, 2)
        centre, normal, mask = _robust_lines(found, ok.reshape(m * 4, k))
        centre, normal = centre.reshape(m, 4, 1, 2), normal.reshape(m, 4, 1, 2)
        shift = ((base - centre) * normal).sum(axis=-1, keepdims=True)
        moved = base - shift * normal
        usable = mask.sum(axis=1).reshape(m, 4) >= k // 2
        # Never walk further than the corners may move in all.
        usable &= np.linalg.norm(moved - start, axis=-1).max(axis=-1) <= _MAX_SHIFT_PX
        base = np.where(usable[:, :, None, None], moved, base)
    pos, ok = _edge_offsets(cv2, grey, base, outward, half)
    edge_pts = base + pos[..., None] * outward[:, :, None, :]
    if undistort is not None:
        edge_pts = undistort(edge_pts.reshape(-1, 2)).reshape(m, 4, k, 2)
    centre, normal, mask = _robust_lines(edge_pts.reshape(m * 4, k, 2), ok.reshape(m * 4, k))
    centre, normal = centre.reshape(m, 4, 2), normal.reshape(m, 4, 2)
    good = (mask.reshape(m, 4, k).sum(axis=2) >= k // 2).all(axis=1) & (lengths.min(axis=1) >= 12.0)
    # Corner i is where edge i - 1 (ending at it) meets edge i (starting at it).
    n1, p1 = np.roll(normal, 1, axis=1), np.roll(centre, 1, axis=1)
    n2, p2 = normal, centre
    b1 = (n1 * p1).sum(axis=-1)
    b2 = (n2 * p2).sum(axis=-1)
    det = n1[..., 0] * n2[..., 1] - n1[..., 1] * n2[..., 0]
    safe = np.where(np.abs(det) < 1e-6, 1.0, det)
    x = (b1 * n2[..., 1] - b2 * n1[..., 1]) / safe
    y = (n1[..., 0] * b2 - n2[..., 0] * b1) / safe
    out = np.stack([x, y], axis=-1)
    good &= (np.abs(det) >= 1e-6).all(axis=1)
    good &= np.linalg.norm(out - ref, axis=2).max(axis=1) <= _MAX_SHIFT_PX
    good &= np.isfinite(out).all(axis=(1, 2))
    result: FloatArray = np.where(good[:, None, None], out, ref)
    return result, good
