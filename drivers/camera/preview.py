"""A small RGB preview of the newest camera frame with the detections drawn, for the page."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from omniball.drivers.camera.capture import CameraPoseSource
from omniball.drivers.camera.detector import draw_overlay
from omniball.drivers.camera.layout import MarkerLayout
from omniball.drivers.camera.opencv import cv2_module


def preview_rgb(
    source: CameraPoseSource, layout: MarkerLayout, *, max_width_px: int = 640
) -> npt.NDArray[np.uint8] | None:
    """The newest frame (RGB, at most ``max_width_px`` wide) with its overlay, or None."""
    latest = source.latest_frame()
    if latest is None:
        return None
    frame, result = latest
    cv2 = cv2_module()
    img = draw_overlay(frame.image, result, layout)
    h, w = img.shape[:2]
    if w > max_width_px:
        img = cv2.resize(img, (max_width_px, round(h * max_width_px / w)), interpolation=cv2.INTER_AREA)
    rgb: npt.NDArray[np.uint8] = np.ascontiguousarray(img[:, :, ::-1])
    return rgb
