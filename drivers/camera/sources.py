"""Frame sources: a live device, a video file, a folder of images, a recorded session. The
capture thread that analyses them is ``capture.CameraPoseSource``.

Timestamps: a live device stamps each frame with its capture time on ``time.monotonic()`` (the
control loop's clock): the driver's buffer timestamp when the backend gives one on that clock
(V4L2 does), else the time ``grab()`` returned minus ``latency_s``. Replayed frames carry their
recorded times (seconds from the first frame) or ``index / fps``; ``CameraPoseSource(...,
realtime=True)`` replays them in real time, re-stamped on the monotonic clock.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from omniball.drivers.camera.errors import CaptureError
from omniball.drivers.camera.opencv import cv2_module, open_capture
from omniball.planner.errors import InvalidParameter

ImageU8 = npt.NDArray[np.uint8]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
SESSION_FILE = "session.json"
POSES_FILE = "poses.jsonl"


@dataclass(frozen=True, slots=True)
class Frame:
    """One captured image (BGR uint8), its index from the source's start and capture time (s)."""

    index: int
    t_s: float
    image: ImageU8


class FrameSource(Protocol):
    """A stream of frames. ``read`` returns None at the end of a file or folder and raises
    :class:`CaptureError` when a device fails; ``name`` names the source in messages."""

    name: str

    def read(self) -> Frame | None: ...

    def close(self) -> None: ...


def _image(data: Any, source: str) -> ImageU8:
    img = np.asarray(data, dtype=np.uint8)
    if img.ndim == 2:
        img = np.asarray(cv2_module().cvtColor(img, cv2_module().COLOR_GRAY2BGR), dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise CaptureError(source, f"unexpected image shape {img.shape}")
    return img


class DeviceFrames:
    """A live camera, ``cv2.VideoCapture(device)`` (an index such as 0, or a path/URL)."""

    def __init__(
        self,
        device: int | str,
        *,
        width_px: int | None = None,
        height_px: int | None = None,
        fps: float | None = None,
        latency_s: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(latency_s) and 0.0 <= latency_s <= 1.0):
            raise InvalidParameter("latency_s", latency_s, "must be within [0, 1] s")
        cv2 = cv2_module()
        self.name = f"--camera-device {device}"
        self._cv2 = cv2
        self._cap = open_capture(cv2, device)
        if not self._cap.isOpened():
            raise CaptureError(self.name, "cannot open the camera (connected? free? see `ls /dev/video*`)")
        if width_px is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(width_px))
        if height_px is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(height_px))
        if fps is not None:
            self._cap.set(cv2.CAP_PROP_FPS, float(fps))
        # Keep at most one frame queued in the driver: a late frame is worse than a dropped one.
        self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1.0)
        self._latency_s = latency_s
        self._clock = clock
        self._index = 0

    def read(self) -> Frame:
        if not self._cap.grab():
            raise CaptureError(self.name, "no frame (camera unplugged or busy?)")
        now = self._clock()
        t_s = now - self._latency_s
        # The driver's buffer timestamp, when it is on our clock: it excludes the USB transfer.
        stamp = float(self._cap.get(self._cv2.CAP_PROP_POS_MSEC)) / 1000.0
        if self._clock is time.monotonic and 0.0 <= now - stamp < 1.0:
            t_s = stamp
        ok, data = self._cap.retrieve()
        if not ok or data is None:
            raise CaptureError(self.name, "frame could not be decoded")
        frame = Frame(self._index, t_s, _image(data, self.name))
        self._index += 1
        return frame

    def close(self) -> None:
        self._cap.release()


class VideoFileFrames:
    """A video file; frame times from ``timestamps`` (s) if given, else the container's."""

    def __init__(self, path: str | Path, *, timestamps: Sequence[float] | None = None) -> None:
        cv2 = cv2_module()
        self.name = f"video {str(path)!r}"
        if not Path(path).is_file():
            raise CaptureError(self.name, "file not found")
        self._cv2 = cv2
        self._cap = open_capture(cv2, str(path))
        if not self._cap.isOpened():
            raise CaptureError(self.name, "cannot open (not a video OpenCV can read?)")
        self._timestamps = None if timestamps is None else list(timestamps)
        fps = float(self._cap.get(cv2.CAP_PROP_FPS))
        self._fps = fps if math.isfinite(fps) and fps > 0.0 else 30.0
        self._index = 0

    def read(self) -> Frame | None:
        if self._timestamps is not None and self._index >= len(self._timestamps):
            return None
        ok, data = self._cap.read()
        if not ok or data is None:
            return None
        t_s = self._timestamps[self._index] if self._timestamps is not None else self._index / self._fps
        frame = Frame(self._index, t_s, _image(data, self.name))
        self._index += 1
        return frame

    def close(self) -> None:
        self._cap.release()


class ImageFolderFrames:
    """Images in a folder, in name order; times from ``timestamps`` (s) or ``index / fps``."""

    def __init__(
        self,
        folder: str | Path,
        *,
        fps: float = 30.0,
        files: Sequence[Path] | None = None,
        timestamps: Sequence[float] | None = None,
    ) -> None:
        self.name = f"images {str(folder)!r}"
        if not (math.isfinite(fps) and fps > 0.0):
            raise InvalidParameter("fps", fps, "must be > 0 and finite")
        root = Path(folder)
        if not root.is_dir():
            raise CaptureError(self.name, "not a folder")
        self._files = (
            list(files)
            if files is not None
            else sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        )
        if not self._files:
            raise CaptureError(self.name, f"no images ({', '.join(IMAGE_SUFFIXES)})")
        if timestamps is not None and len(timestamps) != len(self._files):
            raise CaptureError(self.name, f"{len(timestamps)} timestamps for {len(self._files)} images")
        self._timestamps = None if timestamps is None else list(timestamps)
        self._fps = fps
        self._cv2 = cv2_module()
        self._index = 0

    def read(self) -> Frame | None:
        if self._index >= len(self._files):
            return None
        path = self._files[self._index]
        data = self._cv2.imread(str(path), self._cv2.IMREAD_COLOR)
        if data is None:
            raise CaptureError(self.name, f"cannot read image {path.name!r}")
        t_s = self._timestamps[self._index] if self._timestamps is not None else self._index / self._fps
        frame = Frame(self._index, t_s, _image(data, self.name))
        self._index += 1
        return frame

    def close(self) -> None:
        self._index = len(self._files)


def read_session_index(folder: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The ``session.json`` and the ``poses.jsonl`` lines of a recorded session folder."""
    root = Path(folder)
    name = f"session {str(folder)!r}"
    try:
        meta = json.loads((root / SESSION_FILE).read_text(encoding="utf-8"))
        lines = (root / POSES_FILE).read_text(encoding="utf-8").splitlines()
        rows = [json.loads(line) for line in lines if line.strip()]
    except (OSError, ValueError) as exc:
        raise CaptureError(name, f"not a readable recorded session: {exc}") from None
    if not isinstance(meta, dict) or not all(isinstance(r, dict) for r in rows):
        raise CaptureError(name, "session.json or poses.jsonl is not what `omniball camera record` writes")
    return meta, rows


def open_replay(path: str | Path) -> FrameSource:
    """A recorded session folder (``session.json``), a plain folder of images or a video file."""
    p = Path(path)
    if p.is_dir() and (p / SESSION_FILE).is_file():
        meta, rows = read_session_index(p)
        times = [float(r["t_s"]) for r in rows]
        if meta.get("format") == "video":
            return VideoFileFrames(p / str(meta.get("video", "video.avi")), timestamps=times)
        files = [p / str(r["file"]) for r in rows]
        return ImageFolderFrames(p, files=files, timestamps=times)
    if p.is_dir():
        return ImageFolderFrames(p)
    return VideoFileFrames(p)
