"""Camera pose-source benchmark: pose rate on 1280×720 frames on one core, and the accuracy.

Renders ``--frames`` synthetic frames per scene (``omniball.drivers.camera.synth``: the example layout,
the robot marker 0.25 m up, a tilted 1280×720 camera) with the robot driving an arc and
turning, at three image qualities (clean; noisy: blur σ 1 px, noise σ 6, uneven light; harsh:
blur σ 1.5 px, noise σ 12, light 0.4–1.0), then with ``cv2.setNumThreads(1)`` times

* ``FrameAnalyzer.analyze`` per frame (ArUco detection, edge refinement, homography, pose),
  as frames/s of wall time and of this thread's CPU time (the VM is shared: CPU time is the
  steadier figure; on an idle machine the two agree), median over ``--rounds``;
* ArUco ``detectMarkers`` alone, for the share of the detector;
* the threaded ``CameraPoseSource`` end to end over the frames held in memory (poses/s).

It also prints the pose errors against the rendered truth. Target: ≥ 30 frames/s on one core.
Run: ``.venv/bin/python bench/camera_bench.py [--frames 60] [--rounds 3]``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from omniball.drivers.camera.capture import CameraPoseSource, CaptureState
from omniball.drivers.camera.detector import FrameAnalyzer
from omniball.drivers.camera.layout import load_layout
from omniball.drivers.camera.opencv import cv2_module
from omniball.drivers.camera.sources import Frame
from omniball.drivers.camera.synth import Effects, SceneRenderer
from omniball.planner.state import Pose2D, wrap_angle

LAYOUT = Path(__file__).resolve().parent.parent / "examples" / "camera_layout.json"
SCENES = {
    "clean": Effects(),
    "noisy": Effects(blur_sigma_px=1.0, noise_sigma=6.0, gain_left=0.6, gain_right=1.3, offset=-10.0),
    "harsh": Effects(blur_sigma_px=1.5, noise_sigma=12.0, gain_left=0.4, gain_right=1.0),
}


class ListFrames:
    """Frames from memory, for timing the capture thread without a camera or a decoder."""

    name = "memory"

    def __init__(self, frames: list[Frame]) -> None:
        self._frames = iter(frames)

    def read(self) -> Frame | None:
        return next(self._frames, None)

    def close(self) -> None:
        return None


def trajectory(n: int) -> list[Pose2D]:
    """An arc across the arena with a full turn and a half of heading."""
    out = []
    for k in range(n):
        s = k / max(1, n - 1)
        out.append(
            Pose2D(0.5 + 2.0 * s, 1.0 + 0.6 * math.sin(math.pi * s), wrap_angle(-math.pi + 3.0 * math.pi * s))
        )
    return out


def time_analysis(
    analyzer: FrameAnalyzer, images: list[Any], rounds: int
) -> tuple[float, float, list[float]]:
    """Median frames/s over ``rounds`` of wall time and thread CPU time, and per-frame ms."""
    wall, cpu, per_frame = [], [], []
    for _ in range(rounds):
        w0, c0 = time.perf_counter(), time.thread_time()
        for k, img in enumerate(images):
            t = time.perf_counter()
            analyzer.analyze(img, k / 30.0, k)
            per_frame.append((time.perf_counter() - t) * 1000.0)
        wall.append(len(images) / (time.perf_counter() - w0))
        cpu.append(len(images) / max(time.thread_time() - c0, 1e-9))
    return statistics.median(wall), statistics.median(cpu), per_frame


def time_aruco(cv2: Any, layout_dictionary: str, images: list[Any], rounds: int) -> float:
    """Median frames/s (thread CPU) of ``ArucoDetector.detectMarkers`` with default parameters."""
    aruco = cv2.aruco
    det = aruco.ArucoDetector(aruco.getPredefinedDictionary(getattr(aruco, layout_dictionary)))
    greys = [cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) for img in images]
    rates = []
    for _ in range(rounds):
        c0 = time.thread_time()
        for g in greys:
            det.detectMarkers(g)
        rates.append(len(greys) / max(time.thread_time() - c0, 1e-9))
    return statistics.median(rates)


def errors(
    analyzer: FrameAnalyzer, images: list[Any], truth: list[Pose2D]
) -> tuple[float, float, float, float, int]:
    """Position RMS and max (mm), heading RMS and max (deg), frames without a pose."""
    pos, head, missing = [], [], 0
    for img, true in zip(images, truth, strict=True):
        r = analyzer.analyze(img, 0.0)
        if r.robot is None:
            missing += 1
            continue
        p = r.robot.pose
        pos.append(1000.0 * math.hypot(p.x_m - true.x_m, p.y_m - true.y_m))
        head.append(abs(math.degrees(math.remainder(p.heading_rad - true.heading_rad, 2.0 * math.pi))))
    if not pos:
        return math.nan, math.nan, math.nan, math.nan, missing
    e, h = np.array(pos), np.array(head)
    return (
        float(np.sqrt((e**2).mean())),
        float(e.max()),
        float(np.sqrt((h**2).mean())),
        float(h.max()),
        missing,
    )


def threaded_rate(layout: Any, images: list[Any]) -> float:
    frames = [Frame(k, k / 30.0, img) for k, img in enumerate(images)]
    src = CameraPoseSource(ListFrames(frames), FrameAnalyzer(layout))
    t0 = time.perf_counter()
    src.start()
    src.wait(120.0)
    elapsed = time.perf_counter() - t0
    stats = src.stats()
    src.close()
    if stats.state is not CaptureState.ENDED:
        raise RuntimeError(f"capture thread did not finish: {stats}")
    return stats.poses / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--frames", type=int, default=60, help="frames per scene")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    cv2 = cv2_module()
    cv2.setNumThreads(1)
    layout = load_layout(LAYOUT)
    renderer = SceneRenderer(layout)
    truth = trajectory(args.frames)
    print(f"camera bench: OpenCV {cv2.__version__}, 1 thread, {args.frames} frames of 1280x720 per scene")
    print(
        f"{'scene':<6} {'wall f/s':>9} {'cpu f/s':>8} {'ms p50':>7} {'ms p95':>7} {'aruco dflt':>10} "
        f"{'thread p/s':>10} | {'pos rms mm':>10} {'max':>6} {'head rms °':>10} {'max':>6} {'lost':>5}"
    )
    for name, effects in SCENES.items():
        images = [renderer.render(p, effects, seed=k) for k, p in enumerate(truth)]
        an = FrameAnalyzer(layout)
        wall, cpu, per_frame = time_analysis(an, images, args.rounds)
        aruco = time_aruco(cv2, layout.dictionary, images, args.rounds)
        threaded = threaded_rate(layout, images)
        pr, pm, hr, hm, lost = errors(FrameAnalyzer(layout), images, truth)
        p50, p95 = np.percentile(per_frame, [50, 95])
        print(
            f"{name:<6} {wall:9.1f} {cpu:8.1f} {p50:7.2f} {p95:7.2f} {aruco:10.1f} {threaded:10.1f} | "
            f"{pr:10.3f} {pm:6.3f} {hr:10.3f} {hm:6.3f} {lost:5d}"
        )
    print("target: >= 30 frames/s on one core (cpu f/s); aruco dflt: detectMarkers alone, default parameters")


if __name__ == "__main__":
    main()
