"""The threaded :class:`CameraPoseSource`: a capture thread over a frame source
(``sources.py``) and a :class:`FrameAnalyzer`, implementing :class:`omniball.drivers.pose_source.PoseSource`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from omniball.drivers.camera.detector import FrameAnalyzer, FrameResult
from omniball.drivers.camera.errors import CameraError
from omniball.drivers.camera.layout import MarkerLayout
from omniball.drivers.camera.sources import DeviceFrames, Frame, FrameSource, open_replay
from omniball.drivers.pose_source import PoseSample
from omniball.planner.errors import InvalidParameter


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
        except Exception as exc:  # a bug or an OpenCV error must not leave the last pose standing
            self._set(CaptureState.FAILED, f"capture thread stopped: {type(exc).__name__}: {exc}")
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


def open_camera_pose_source(
    layout: MarkerLayout,
    *,
    device: int | str | None = None,
    replay: str | Path | None = None,
    width_px: int | None = None,
    height_px: int | None = None,
    fps: float | None = None,
    latency_s: float = 0.0,
    realtime: bool = True,
) -> CameraPoseSource:
    """A started :class:`CameraPoseSource` on a live ``device`` (reopened after a failure) or on
    a ``replay`` (session folder, video file or image folder; in real time unless ``realtime``
    is False). Exactly one of the two. Raises CaptureError if the source cannot be opened and
    OpenCVMissing without the ``camera`` extra."""
    if (device is None) == (replay is None):
        raise InvalidParameter("device/replay", (device, replay), "give exactly one of the two")
    analyzer = FrameAnalyzer(layout)
    if replay is not None:
        return CameraPoseSource(open_replay(replay), analyzer, realtime=realtime).start()
    dev = device if device is not None else 0

    def open_device() -> FrameSource:
        return DeviceFrames(dev, width_px=width_px, height_px=height_px, fps=fps, latency_s=latency_s)

    return CameraPoseSource(open_device(), analyzer, reopen=open_device).start()
