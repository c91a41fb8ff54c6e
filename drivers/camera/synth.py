"""Synthetic overhead-camera frames of a marker layout and a robot at a known pose, for the
tests and the benchmark (no camera needed).

A pinhole camera (optionally with lens distortion) looks at the ground from ``position`` towards
``target``. Each planar item — ground-marker sheets, the robot's top plate and its marker sheet
(at ``robot_marker.height_m``) — is drawn with ``warpPerspective`` from its texture through the
exact plane-to-image homography, on a ``supersample``-times finer grid that is then reduced with
``INTER_AREA`` (anti-aliased edges). Blur, Gaussian noise, a lighting gradient and an occluder
over the robot marker can be added. Everything is seeded: same arguments, same image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from omniball.drivers.camera.layout import Intrinsics, MarkerLayout
from omniball.drivers.camera.opencv import cv2_module, undistort_points
from omniball.planner.state import Pose2D, compose

FloatArray = npt.NDArray[np.float64]
ImageU8 = npt.NDArray[np.uint8]

MARKER_CELL_PX = 12  # texture pixels per marker bit
QUIET_CELLS = 2  # white paper around the black square, in bits


@dataclass(frozen=True, slots=True)
class SceneCamera:
    """The synthetic camera: image size (px), focal length (px; principal point at the image
    centre), lens centre and the ground point it looks at (m), and distortion coefficients."""

    width_px: int = 1280
    height_px: int = 720
    f_px: float = 900.0
    position: tuple[float, float, float] = (1.5, -0.4, 3.0)
    target: tuple[float, float] = (1.5, 1.0)
    distortion: tuple[float, ...] = ()

    def intrinsics(self) -> Intrinsics:
        """The intrinsics a calibration of this camera would give (for the layout)."""
        return Intrinsics(
            self.f_px, self.f_px, 0.5 * (self.width_px - 1), 0.5 * (self.height_px - 1), self.distortion
        )

    def rotation(self) -> FloatArray:
        """World → camera rotation (rows: camera x right, y down, z along the optical axis)."""
        c = np.array(self.position, dtype=np.float64)
        z = np.array([self.target[0], self.target[1], 0.0]) - c
        z /= np.linalg.norm(z)
        x = np.cross(np.array([0.0, -1.0, 0.0]), z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return np.vstack([x, y, z])

    def plane_to_image(self, height_m: float) -> FloatArray:
        """Homography from world (x, y) on the plane z = ``height_m`` to undistorted pixels."""
        r = self.rotation()
        t = -r @ np.array(self.position, dtype=np.float64)
        m = np.column_stack([r[:, 0], r[:, 1], height_m * r[:, 2] + t])
        out: FloatArray = self.intrinsics().matrix() @ m
        return out


@dataclass(frozen=True, slots=True)
class Effects:
    """Image degradations: Gaussian blur σ (px), noise σ (grey levels of 255), a lighting
    gain from ``gain_left`` to ``gain_right`` across the image plus ``offset`` grey levels, and an
    occluder covering ``occlude_fraction`` of the robot marker (0 = none, 1 = all of it)."""

    blur_sigma_px: float = 0.0
    noise_sigma: float = 0.0
    gain_left: float = 1.0
    gain_right: float = 1.0
    offset: float = 0.0
    occlude_fraction: float = 0.0


CLEAN = Effects()


def _marker_texture(cv2: Any, dictionary: str, marker_id: int) -> tuple[ImageU8, float]:
    aruco = cv2.aruco
    d = aruco.getPredefinedDictionary(getattr(aruco, dictionary))
    bits = int(d.markerSize) + 2
    side = bits * MARKER_CELL_PX
    img = np.asarray(aruco.generateImageMarker(d, marker_id, side, borderBits=1), dtype=np.uint8)
    pad = QUIET_CELLS * MARKER_CELL_PX
    sheet = np.full((side + 2 * pad, side + 2 * pad), 255, dtype=np.uint8)
    sheet[pad : pad + side, pad : pad + side] = img
    return sheet, float(side)


def _texture_to_plane(
    tex_px: int, black_px: float, size_m: float, x_m: float, y_m: float, yaw: float
) -> FloatArray:
    # Texture pixel centres are integers; the texture's centre is at (tex_px - 1) / 2.
    k = size_m / black_px
    h = 0.5 * (tex_px - 1)
    a = np.array([[k, 0.0, -k * h], [0.0, -k, k * h], [0.0, 0.0, 1.0]])
    c, s = math.cos(yaw), math.sin(yaw)
    rt = np.array([[c, -s, x_m], [s, c, y_m], [0.0, 0.0, 1.0]])
    out: FloatArray = rt @ a
    return out


class SceneRenderer:
    """Renders ``layout`` as seen by ``camera``; :meth:`render` draws the robot at a pose."""

    def __init__(
        self, layout: MarkerLayout, camera: SceneCamera | None = None, *, supersample: int = 2
    ) -> None:
        self._cv2 = cv2_module()
        self.layout = layout
        self.camera = camera or SceneCamera()
        self._ss = int(supersample)
        s = float(self._ss)
        # Fine-grid pixel centre of a coarse pixel p is s·p + (s - 1)/2.
        self._to_fine = np.array([[s, 0.0, 0.5 * (s - 1.0)], [0.0, s, 0.5 * (s - 1.0)], [0.0, 0.0, 1.0]])
        self._fine_size = (self.camera.width_px * self._ss, self.camera.height_px * self._ss)
        self._textures: dict[int, tuple[ImageU8, float]] = {}
        self._distort_map: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]] | None = None
        self._background = self._render_ground()

    def _texture(self, marker_id: int) -> tuple[ImageU8, float]:
        if marker_id not in self._textures:
            self._textures[marker_id] = _marker_texture(self._cv2, self.layout.dictionary, marker_id)
        return self._textures[marker_id]

    def _warp(self, dst: ImageU8, tex: ImageU8, tex_to_world: FloatArray, height_m: float) -> None:
        m = self._to_fine @ self.camera.plane_to_image(height_m) @ tex_to_world
        cv2 = self._cv2
        cv2.warpPerspective(
            tex, m, self._fine_size, dst=dst, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT
        )

    def _project(self, xy: FloatArray, height_m: float) -> npt.NDArray[np.int32]:
        ones = np.ones((xy.shape[0], 1))
        p = np.hstack([xy, ones]) @ (self._to_fine @ self.camera.plane_to_image(height_m)).T
        # fillPoly with 4 fractional bits: sub-pixel polygon edges.
        return np.round(p[:, :2] / p[:, 2:3] * 16.0).astype(np.int32)

    def _render_ground(self) -> ImageU8:
        w, h = self._fine_size
        rng = np.random.default_rng(1234)
        coarse = rng.normal(0.0, 1.0, (h // 64 + 2, w // 64 + 2)).astype(np.float32)
        cv2 = self._cv2
        texture = np.asarray(cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC), dtype=np.float32)
        floor: ImageU8 = np.clip(110.0 + 12.0 * texture, 0, 255).astype(np.uint8)
        for m in self.layout.ground_markers:
            tex, black = self._texture(m.id)
            self._warp(
                floor, tex, _texture_to_plane(tex.shape[0], black, m.size_m, m.x_m, m.y_m, m.yaw_rad), 0.0
            )
        return floor

    def robot_marker_centre(self, pose: Pose2D) -> tuple[float, float]:
        r = self.layout.robot_marker
        centre = compose(pose, Pose2D(r.offset_x_m, r.offset_y_m, 0.0))
        return centre.x_m, centre.y_m

    def render(self, pose: Pose2D | None, effects: Effects = CLEAN, *, seed: int = 0) -> ImageU8:
        """A BGR uint8 frame with the robot at ``pose`` (None: no robot in view)."""
        cv2 = self._cv2
        img = self._background.copy()
        r = self.layout.robot_marker
        if pose is not None:
            mx, my = self.robot_marker_centre(pose)
            yaw = pose.heading_rad + r.yaw_rad
            plate = 1.2 * r.size_m  # a dark top plate under the marker sheet
            ang = np.linspace(0.0, 2.0 * math.pi, 48, endpoint=False)
            disc = np.column_stack([mx + plate * np.cos(ang), my + plate * np.sin(ang)])
            cv2.fillPoly(img, [self._project(disc, r.height_m)], 40, lineType=cv2.LINE_AA, shift=4)
            tex, black = self._texture(r.id)
            self._warp(img, tex, _texture_to_plane(tex.shape[0], black, r.size_m, mx, my, yaw), r.height_m)
            if effects.occlude_fraction > 0.0:
                # A bar (an arm, a cable) across the marker, from its -x edge inwards.
                h = 0.5 * r.size_m * 1.05
                f = min(1.0, effects.occlude_fraction)
                local = np.array([[-h, -h], [-h + 2 * h * f, -h], [-h + 2 * h * f, h], [-h, h]])
                c, s = math.cos(yaw), math.sin(yaw)
                bar = local @ np.array([[c, s], [-s, c]]) + np.array([mx, my])
                cv2.fillPoly(img, [self._project(bar, r.height_m + 0.01)], 90, lineType=cv2.LINE_AA, shift=4)
        if self.camera.distortion:
            img = self._distort(img)
        w, h = self.camera.width_px, self.camera.height_px
        out = np.asarray(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA), dtype=np.float32)
        if effects.blur_sigma_px > 0.0:
            out = np.asarray(cv2.GaussianBlur(out, (0, 0), effects.blur_sigma_px), dtype=np.float32)
        if effects.gain_left != 1.0 or effects.gain_right != 1.0 or effects.offset != 0.0:
            gain = np.linspace(effects.gain_left, effects.gain_right, w, dtype=np.float32)
            out = out * gain[None, :] + np.float32(effects.offset)
        if effects.noise_sigma > 0.0:
            rng = np.random.default_rng(seed)
            out = out + rng.normal(0.0, effects.noise_sigma, out.shape).astype(np.float32)
        grey = np.clip(np.rint(out), 0, 255).astype(np.uint8)
        return np.asarray(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), dtype=np.uint8)

    def _distort(self, fine: ImageU8) -> ImageU8:
        cv2 = self._cv2
        if self._distort_map is None:
            # For every distorted (fine) pixel, the undistorted pixel it shows: the inverse of the
            # lens model, solved to 1e-12 on a grid every 8 fine pixels and interpolated (linear)
            # between; the map is smooth: under 0.003 px off for k1 = -0.12 (measured).
            w, h = self._fine_size
            s = float(self._ss)
            step = 8
            pad = 1  # a grid node beyond the image on each side
            gx = np.arange(-pad * step, w + (pad + 1) * step, step, dtype=np.float64)
            gy = np.arange(-pad * step, h + (pad + 1) * step, step, dtype=np.float64)
            xs, ys = np.meshgrid(gx, gy)
            coarse = np.column_stack([(xs.ravel() - 0.5 * (s - 1)) / s, (ys.ravel() - 0.5 * (s - 1)) / s])
            k = self.camera.intrinsics().matrix()
            d = np.array(self.camera.distortion, dtype=np.float64)
            und = undistort_points(cv2, coarse, k, d, 100, 1e-12)
            und = np.asarray(und, dtype=np.float64).reshape(-1, 2) * s + 0.5 * (s - 1)
            grid_x = und[:, 0].reshape(gy.size, gx.size).astype(np.float32)
            grid_y = und[:, 1].reshape(gy.size, gx.size).astype(np.float32)
            fx, fy = np.meshgrid(
                np.arange(w, dtype=np.float32) / step + pad, np.arange(h, dtype=np.float32) / step + pad
            )
            self._distort_map = (
                np.asarray(cv2.remap(grid_x, fx, fy, cv2.INTER_LINEAR), dtype=np.float32),
                np.asarray(cv2.remap(grid_y, fx, fy, cv2.INTER_LINEAR), dtype=np.float32),
            )
        mx, my = self._distort_map
        return np.asarray(
            cv2.remap(fine, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), dtype=np.uint8
        )
