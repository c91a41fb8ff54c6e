"""Exceptions of the camera pose source. Input errors in a layout are
:class:`omniball.planner.errors.InvalidParameter` (field, value, rule), like every other input file."""

from __future__ import annotations

from omniball.drivers.errors import DriverError

INSTALL_HINT = "pip install omniball[camera]"


class CameraError(DriverError):
    """Base class of every camera failure (OpenCV missing, a device or file that cannot be read)."""


class OpenCVMissing(CameraError):
    """``cv2`` (with the ArUco module) cannot be imported."""

    def __init__(self, detail: str) -> None:
        super().__init__(f"OpenCV with ArUco is not available ({detail}): {INSTALL_HINT}")
        self.detail = detail


class CaptureError(CameraError):
    """A frame source cannot be opened or read. ``source`` names it (``--camera-device 0``)."""

    def __init__(self, source: str, problem: str) -> None:
        super().__init__(f"{source}: {problem}")
        self.source = source
        self.problem = problem
