"""Recording a camera session for later calibration: the frames (an MJPG video, or lossless PNG
images) and one JSON line per frame with its time and the pose found.

A session folder holds::

    session.json   {"format": "video"|"images", "video": "video.avi", "layout": {...},
                    "source": "--camera-device 0", "started_unix_s": ..., "width_px": ..., "height_px": ...,
                    "frames": N, "poses": M}
    video.avi      (format "video")  or  frames/000000.png, ... (format "images")
    poses.jsonl    {"frame": 0, "t_s": 0.0, "capture_t_s": 8123.456, "status": "ok",
                    "x_m": 1.2, "y_m": 0.4, "heading_deg": 12.5, "ground_ids": [0, 1, 2, 3],
                    "file": "frames/000000.png"}

``t_s`` is seconds from the first frame, ``capture_t_s`` the source's own clock; ``x_m``,
``y_m``, ``heading_deg`` are null when the frame gave no pose, and ``status`` says why. A session
in the images format replays to exactly the same poses (``sources.open_replay``); MJPG is lossy,
so a video replays to poses within the detector's noise of the recorded ones.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from omniball.drivers.camera.detector import FrameResult
from omniball.drivers.camera.errors import CaptureError
from omniball.drivers.camera.layout import MarkerLayout
from omniball.drivers.camera.opencv import cv2_module
from omniball.drivers.camera.sources import POSES_FILE, SESSION_FILE, Frame
from omniball.planner.errors import InvalidParameter

VIDEO_FILE = "video.avi"
FRAMES_DIR = "frames"
_QUEUE_FRAMES = 64  # frames buffered for the writer thread before ``write`` blocks


class RecordFormat(Enum):
    VIDEO = "video"
    IMAGES = "images"


@dataclass(frozen=True, slots=True)
class RecordSummary:
    """What a finished recording holds: frames, frames with a pose, span of t_s (s), folder."""

    frames: int
    poses: int
    duration_s: float
    folder: Path


def pose_line(
    frame: Frame, result: FrameResult, t0_s: float, layout: MarkerLayout, file: str | None
) -> dict[str, Any]:
    """The ``poses.jsonl`` record of one frame (see the module docstring)."""
    pose = result.robot.pose if result.robot is not None else None
    return {
        "frame": frame.index,
        "t_s": frame.t_s - t0_s,
        "capture_t_s": frame.t_s,
        "status": result.status.value,
        "x_m": None if pose is None else pose.x_m,
        "y_m": None if pose is None else pose.y_m,
        "heading_deg": None if pose is None else math.degrees(pose.heading_rad),
        "ground_ids": list(result.ground_ids(layout)),
        "file": file,
    }


class SessionRecorder:
    """Writes a session folder; frames are encoded on a writer thread. ``out`` must not exist or
    be an empty folder. Call :meth:`close` (or use as a context manager) to finish the files."""

    def __init__(
        self,
        out: str | Path,
        layout: MarkerLayout,
        *,
        source: str,
        fmt: RecordFormat = RecordFormat.VIDEO,
        fps: float = 30.0,
    ) -> None:
        if not (math.isfinite(fps) and 0.0 < fps <= 1000.0):
            raise InvalidParameter("fps", fps, "must be within (0, 1000]")
        self._cv2 = cv2_module()
        self.folder = Path(out)
        if self.folder.exists() and (not self.folder.is_dir() or any(self.folder.iterdir())):
            raise InvalidParameter("--out", str(out), "must be a new or empty folder")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            if fmt is RecordFormat.IMAGES:
                (self.folder / FRAMES_DIR).mkdir()
            self._poses = (self.folder / POSES_FILE).open("w", encoding="utf-8")
        except OSError as exc:
            raise InvalidParameter("--out", str(out), f"cannot create: {exc.strerror}") from None
        self.layout = layout
        self.format = fmt
        self._fps = fps
        self._meta: dict[str, Any] = {
            "format": fmt.value,
            "layout": layout.to_json(),
            "source": source,
            "started_unix_s": time.time(),
            "fps_nominal": fps,
        }
        if fmt is RecordFormat.VIDEO:
            self._meta["video"] = VIDEO_FILE
        self._t0: float | None = None
        self._last_t = 0.0
        self._frames = 0
        self._poses_n = 0
        self._writer: Any = None
        self._error: str | None = None
        self._queue: queue.Queue[tuple[Frame, str] | None] = queue.Queue(maxsize=_QUEUE_FRAMES)
        self._thread = threading.Thread(target=self._write_frames, name="camera recorder", daemon=True)
        self._thread.start()
        self._closed = False
        self._write_meta()

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, frame: Frame, result: FrameResult) -> None:
        """Queue the frame for encoding and append its pose line."""
        if self._closed:
            raise CaptureError(str(self.folder), "recorder is closed")
        if self._error is not None:
            raise CaptureError(str(self.folder), self._error)
        if self._t0 is None:
            self._t0 = frame.t_s
            h, w = frame.image.shape[:2]
            self._meta.update(width_px=int(w), height_px=int(h))
            self._write_meta()
        file = f"{FRAMES_DIR}/{self._frames:06d}.png" if self.format is RecordFormat.IMAGES else None
        line = pose_line(frame, result, self._t0, self.layout, file)
        self._poses.write(json.dumps(line) + "\n")
        self._queue.put((frame, file or ""))
        self._frames += 1
        self._poses_n += result.robot is not None
        self._last_t = frame.t_s - self._t0

    def close(self) -> RecordSummary:
        """Flush and close every file; idempotent. Raises CaptureError if encoding failed."""
        if not self._closed:
            self._closed = True
            self._queue.put(None)
            self._thread.join()
            self._poses.close()
            self._meta.update(frames=self._frames, poses=self._poses_n)
            self._write_meta()
        if self._error is not None:
            raise CaptureError(str(self.folder), self._error)
        return RecordSummary(self._frames, self._poses_n, self._last_t, self.folder)

    def _write_meta(self) -> None:
        (self.folder / SESSION_FILE).write_text(json.dumps(self._meta, indent=2) + "\n", encoding="utf-8")

    def _write_frames(self) -> None:
        cv2 = self._cv2
        while True:
            item = self._queue.get()
            if item is None:
                break
            if self._error is not None:
                continue  # keep draining so ``write`` never blocks on a dead writer
            frame, file = item
            try:
                if self.format is RecordFormat.IMAGES:
                    if not cv2.imwrite(str(self.folder / file), frame.image):
                        self._error = f"cannot write {file}"
                    continue
                if self._writer is None:
                    h, w = frame.image.shape[:2]
                    fourcc = cv2.VideoWriter_fourcc(*"MJPG")
                    self._writer = cv2.VideoWriter(str(self.folder / VIDEO_FILE), fourcc, self._fps, (w, h))
                    if not self._writer.isOpened():
                        self._error = f"cannot open {VIDEO_FILE} for writing (MJPG)"
                        continue
                self._writer.write(frame.image)
            except Exception as exc:  # an encoder error must surface in close(), not kill the thread
                self._error = f"encoding failed: {exc}"
        if self._writer is not None:
            self._writer.release()
