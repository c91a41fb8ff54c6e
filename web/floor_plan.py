"""An optional floor-plan image drawn under the grid: a PNG, its scale (m per pixel) and the
world position (m, REP-103) of its lower-left corner; image right is +x, image up is +y.

:func:`load_floor_plan` reads and checks it where the settings enter (``server/settings.py``),
and every error names the setting (``floor_plan``, ``floor_plan_m_per_px``,
``floor_plan_origin_x_m``, ``floor_plan_origin_y_m``), the value and the rule.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: The largest floor-plan file read (bytes).
MAX_FLOOR_PLAN_BYTES = 16 * 1024 * 1024
#: The largest image side accepted (px): every browser's WebGL takes 8192² textures.
MAX_FLOOR_PLAN_PX = 8192
#: The image may reach this far from the origin (m), like a waypoint coordinate.
MAX_FLOOR_PLAN_EXTENT_M = 1.0e4


class FloorPlanError(ValueError):
    """A floor-plan setting is refused: ``f"{field} = {value!r}: {rule}"``."""

    def __init__(self, field: str, value: object, rule: str) -> None:
        self.field, self.value, self.rule = field, value, rule
        super().__init__(f"{field} = {value!r}: {rule}")


@dataclass(frozen=True, slots=True)
class FloorPlan:
    """A checked floor plan: PNG bytes, size (px), scale (m/px), lower-left corner (m)."""

    png: bytes
    width_px: int
    height_px: int
    m_per_px: float
    origin_x_m: float
    origin_y_m: float

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) on the floor (m)."""
        return self.width_px * self.m_per_px, self.height_px * self.m_per_px

    @property
    def centre_m(self) -> tuple[float, float]:
        """World position of the image's centre (m)."""
        w, h = self.size_m
        return self.origin_x_m + 0.5 * w, self.origin_y_m + 0.5 * h

    def pixels(self) -> npt.NDArray[np.uint8]:
        """The decoded image (rows top first), RGB or RGBA."""
        import imageio.v3 as iio  # viser's own image codec; only needed when a plan is drawn

        img = np.asarray(iio.imread(self.png, extension=".png"))
        if img.ndim == 2:
            img = np.stack([img] * 3, axis=-1)
        if img.dtype != np.uint8:  # 16-bit PNG
            img = (img.astype(np.float64) / np.iinfo(img.dtype).max * 255.0).round().astype(np.uint8)
        return img


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) in px from a PNG's IHDR chunk; ValueError if it is not a PNG."""
    if len(data) < 24 or not data.startswith(PNG_MAGIC) or data[12:16] != b"IHDR":
        raise ValueError("not a PNG file (no PNG signature and IHDR header)")
    width, height = struct.unpack(">II", data[16:24])
    return int(width), int(height)


def _finite(field: str, value: object, rule: str, ok: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or not ok:
        raise FloorPlanError(field, value, rule)
    return float(value)


def load_floor_plan(path: str, m_per_px: float, origin_x_m: float, origin_y_m: float) -> FloorPlan:
    """Read and check the floor plan at ``path`` (see the module docstring for the fields)."""
    scale = m_per_px
    _finite("floor_plan_m_per_px", scale, "must be > 0 and <= 10 (m per pixel)",
            isinstance(scale, int | float) and 0.0 < scale <= 10.0)
    for name, v in (("floor_plan_origin_x_m", origin_x_m), ("floor_plan_origin_y_m", origin_y_m)):
        _finite(name, v, f"must be finite and within ±{MAX_FLOOR_PLAN_EXTENT_M:g} m",
                isinstance(v, int | float) and abs(v) <= MAX_FLOOR_PLAN_EXTENT_M)
    try:
        with Path(path).open("rb") as f:
            data = f.read(MAX_FLOOR_PLAN_BYTES + 1)
    except FileNotFoundError:
        raise FloorPlanError("floor_plan", path, "file not found") from None
    except OSError as exc:
        raise FloorPlanError("floor_plan", path, f"cannot read: {exc.strerror or exc}") from None
    if len(data) > MAX_FLOOR_PLAN_BYTES:
        raise FloorPlanError("floor_plan", path, f"larger than {MAX_FLOOR_PLAN_BYTES >> 20} MiB")
    try:
        width, height = png_size(data)
    except ValueError as exc:
        raise FloorPlanError("floor_plan", path, str(exc)) from None
    if not (1 <= width <= MAX_FLOOR_PLAN_PX and 1 <= height <= MAX_FLOOR_PLAN_PX):
        rule = f"{width}×{height} px: each side must be 1..{MAX_FLOOR_PLAN_PX} px"
        raise FloorPlanError("floor_plan", path, rule)
    plan = FloorPlan(data, width, height, float(scale), float(origin_x_m), float(origin_y_m))
    far = max(abs(plan.origin_x_m) + plan.size_m[0], abs(plan.origin_y_m) + plan.size_m[1])
    if far > MAX_FLOOR_PLAN_EXTENT_M:
        rule = f"the image reaches {far:g} m from the origin (at most {MAX_FLOOR_PLAN_EXTENT_M:g})"
        raise FloorPlanError("floor_plan_m_per_px", scale, rule)
    try:
        plan.pixels()
    except Exception as exc:  # imageio raises many types for a damaged file
        raise FloorPlanError("floor_plan", path, f"cannot decode the PNG: {exc}") from None
    return plan
