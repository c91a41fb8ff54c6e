"""Frame sources (a live device, a video file, a folder of images, a recorded session) and the
threaded :class:`CameraPoseSource`, which implements :class:`drivers.pose_source.PoseSource`.

Timestamps: a live device stamps each frame with its capture time on ``time.monotonic()`` (the
control loop's clock): the driver's buffer timestamp when the backend gives one on that clock
(V4L2 does), else the time ``grab()`` returned minus ``latency_s``. Replayed frames carry their
recorded times (seconds from the first frame) or ``index / fps``; ``CameraPoseSource(...,
realtime=True)`` replays them in real time, re-stamped on the monotonic clock.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from drivers.camera.detector import FrameAnalyzer, FrameResult
from drivers.camera.errors import CameraError, CaptureError
from drivers.camera.opencv import cv2_module
from drivers.pose_source import PoseSample
from planner.errors import InvalidParameter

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
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise CaptureError(self.name, "cannot open the camera")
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
        self._cap = cv2.VideoCapture(str(path))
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


class CaptureState(Enum):
    """What the capture thread is doing."""

    STARTING = "starting"
    RUNNING = "running"
    ENDED = "ended"  # the file or folder has no more frames
    RECONNECTING = "reconnecting"  # the device failed; reopening it
    FAILED = "failed"  # the device failed and cannot be reopened
    CLOSED = "closed"


@dataclass(frozen=True, slots=True)
class CameraStats:
    """Counts since start, rates over the last ``RATE_WINDOW_S`` (Hz), the state and last error."""

    state: CaptureState
    frames: int
    poses: int
    frame_rate_hz: float
    pose_rate_hz: float
    last_error: str | None


RATE_WINDOW_S = 2.0


class CameraPoseSource:
    """A :class:`PoseSource` fed by a capture thread: read a frame, analyze it, publish.

    ``latest()`` is the pose of the newest analysed frame, or None when that frame did not show
    the robot (marker lost, occluded, no ground plane): it never returns a pose from an older
    frame once a newer one has been analysed. It is also None before the first frame, while a
    failed device is being reopened (``reopen`` given), after a failure and after ``close()``.
    At the end of a replay the last frame's pose stays. ``latest_frame()`` gives the newest
    image and its result (for the page's overlay).

    ``realtime``: deliver frame k at start + (t_k − t_0) and stamp it with that time on ``clock``,
    so a recording stands in for a live camera (for replays; a device paces itself).
    The thread owns the frame source and closes it when it stops.
    """

    def __init__(
        self,
        frames: FrameSource,
        analyzer: FrameAnalyzer,
        *,
        reopen: Callable[[], FrameSource] | None = None,
        retry_s: float = 1.0,
        realtime: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(retry_s) and 0.01 <= retry_s <= 60.0):
            raise InvalidParameter("retry_s", retry_s, "must be within [0.01, 60] s")
        self._frames = frames
        self._analyzer = analyzer
        self._reopen = reopen
        self._retry_s = retry_s
        self._realtime = realtime
        self._clock = clock
        self._origin: tuple[float, float] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._state = CaptureState.STARTING
        self._last: tuple[Frame, FrameResult] | None = None
        self._frames_n = 0
        self._poses_n = 0
        self._frame_times: deque[float] = deque(maxlen=1000)
        self._pose_times: deque[float] = deque(maxlen=1000)
        self._error: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"camera {frames.name}", daemon=True)

    def start(self) -> CameraPoseSource:
        self._thread.start()
        return self

    def latest(self) -> PoseSample | None:
        with self._lock:
            if self._last is None or self._state in _NO_POSE_STATES:
                return None
            return self._last[1].pose_sample()

    def latest_frame(self) -> tuple[Frame, FrameResult] | None:
        with self._lock:
            return None if self._state is CaptureState.CLOSED else self._last

    def stats(self) -> CameraStats:
        with self._lock:
            return CameraStats(
                self._state,
                self._frames_n,
                self._poses_n,
                _rate(self._frame_times),
                _rate(self._pose_times, self._frame_times),
                self._error,
            )

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for the capture thread to finish (end of a replay, failure, close); True if it has."""
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def close(self) -> None:
        """Stop the thread (it releases the source); ``latest`` returns None from now on.
        Waits up to 5 s for a blocked device read. Idempotent."""
        self._stop.set()
        with self._lock:
            self._state = CaptureState.CLOSED
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        elif not self._thread.is_alive() and self._thread.ident is None:
            self._frames.close()  # never started

    def _set(self, state: CaptureState, error: str | None = None) -> None:
        with self._lock:
            if self._state is not CaptureState.CLOSED:
                self._state = state
            if error is not None:
                self._error = error

    def _run(self) -> None:
        try:
            self._loop()
        finally:
            self._frames.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self._frames.read()
            except CameraError as exc:
                if self._reopen is None or self._stop.is_set():
                    self._set(CaptureState.FAILED, str(exc))
                    return
                self._set(CaptureState.RECONNECTING, str(exc))
                if not self._reconnect(self._reopen):
                    return
                continue
            if frame is None:
                self._set(CaptureState.ENDED)
                return
            if self._realtime:
                frame = self._pace(frame)
                if frame is None:
                    return
            result = self._analyzer.analyze(frame.image, frame.t_s, frame.index)
            with self._lock:
                if self._state is CaptureState.CLOSED:
                    return
                self._state = CaptureState.RUNNING
                self._last = (frame, result)
                self._frames_n += 1
                self._frame_times.append(frame.t_s)
                if result.robot is not None:
                    self._poses_n += 1
                    self._pose_times.append(frame.t_s)

    def _pace(self, frame: Frame) -> Frame | None:
        if self._origin is None:
            self._origin = (self._clock(), frame.t_s)
        due = self._origin[0] + (frame.t_s - self._origin[1])
        delay = due - self._clock()
        if delay > 0.0 and self._stop.wait(delay):
            return None
        return Frame(frame.index, due, frame.image)

    def _reconnect(self, reopen: Callable[[], FrameSource]) -> bool:
        self._frames.close()
        while not self._stop.wait(self._retry_s):
            try:
                self._frames = reopen()
            except CameraError as exc:
                self._set(CaptureState.RECONNECTING, str(exc))
                continue
            return True
        return False


_NO_POSE_STATES = (CaptureState.RECONNECTING, CaptureState.FAILED, CaptureState.CLOSED)


def _rate(times: deque[float], reference: deque[float] | None = None) -> float:
    """Events per second over the last RATE_WINDOW_S of ``reference`` (default ``times``)."""
    ref = reference if reference is not None else times
    if len(ref) < 2:
        return 0.0
    end = ref[-1]
    start = max(ref[0], end - RATE_WINDOW_S)
    span = end - start
    if span <= 0.0:
        return 0.0
    n = sum(1 for t in times if start < t <= end)
    return n / span
