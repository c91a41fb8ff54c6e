"""``omniball camera check | record | markers``: the overhead camera from the command line.

``check`` reads frames for a while (``--seconds``, default 5) and prints what it sees: the ground
markers, the homography's fit, the robot pose, then the frame and pose rates. ``record`` saves a
session (video or images plus ``poses.jsonl``) for a later calibration, until ``--seconds`` or
Ctrl-C. Both read a live camera (``--camera-device 0``) or a recording (``--replay PATH``: a
session folder, a video file or a folder of images). ``markers`` writes printable SVG sheets
of a layout's markers at their true size. OpenCV is the optional extra
``omniball[camera]``; without it every subcommand prints one line and exits 2.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omniball.drivers.camera.detector import FrameAnalyzer, FrameResult, PoseStatus
from omniball.drivers.camera.errors import CameraError
from omniball.drivers.camera.layout import MarkerLayout, load_layout
from omniball.drivers.camera.opencv import cv2_module
from omniball.drivers.camera.sources import DeviceFrames, Frame, FrameSource, open_replay
from omniball.server.errors import UsageError

MAX_SECONDS = 24 * 3600.0


def _add_source(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--camera-device", metavar="DEV", help="camera index (0, 1, ...) or device path (/dev/video2)"
    )
    src.add_argument(
        "--replay", metavar="PATH", help="a recorded session folder, a video file or an image folder"
    )
    p.add_argument("--layout", required=True, help="marker layout JSON (see docs/camera.md)")
    p.add_argument("--width", type=int, help="ask the camera for this frame width (px)")
    p.add_argument("--height", type=int, help="ask the camera for this frame height (px)")
    p.add_argument("--fps", type=float, help="ask the camera for this frame rate")
    p.add_argument("--latency-ms", type=float, default=0.0, help="capture latency to subtract (ms)")
    p.add_argument("--frames", type=int, help="stop after this many frames")


def add_arguments(p: argparse.ArgumentParser) -> None:
    cs = p.add_subparsers(dest="camera_command", required=True, parser_class=type(p))
    ck = cs.add_parser("check", help="print the detections, the robot pose and the pose rate")
    _add_source(ck)
    ck.add_argument(
        "--seconds", type=float, default=5.0, help="how long to read (s of frame time; default 5)"
    )
    ck.add_argument("--every", type=float, default=0.5, help="print a frame line every this many s (0: all)")
    ck.add_argument("--json", action="store_true", help="print one JSON summary object")
    rec = cs.add_parser("record", help="save a video (or images) plus poses.jsonl for calibration")
    _add_source(rec)
    rec.add_argument("--out", required=True, help="new or empty folder for the session")
    rec.add_argument("--seconds", type=float, help="how long to record (default: until Ctrl-C or the end)")
    rec.add_argument(
        "--format", choices=["video", "images"], default="video", help="MJPG video or PNG images"
    )
    mk = cs.add_parser("markers", help="write printable SVGs (true size in mm) of a layout's markers")
    mk.add_argument("--layout", required=True, help="marker layout JSON")
    mk.add_argument("--out", required=True, help="folder for the SVG files")
    p.set_defaults(handler=run)


def _positive(name: str, value: float | int | None, hi: float) -> None:
    if value is not None and not (math.isfinite(value) and 0 < value <= hi):
        raise UsageError(f"{name} = {value!r}: must be within (0, {hi:g}]")


def _open_source(args: argparse.Namespace) -> FrameSource:
    if args.replay is not None:
        return open_replay(args.replay)
    dev: int | str = int(args.camera_device) if str(args.camera_device).isdigit() else str(args.camera_device)
    return DeviceFrames(
        dev, width_px=args.width, height_px=args.height, fps=args.fps, latency_s=args.latency_ms / 1000.0
    )


def _frames(source: FrameSource, seconds: float | None, limit: int | None) -> Iterator[Frame]:
    t0: float | None = None
    n = 0
    while limit is None or n < limit:
        frame = source.read()
        if frame is None:
            return
        t0 = frame.t_s if t0 is None else t0
        if seconds is not None and frame.t_s - t0 > seconds:
            return
        n += 1
        yield frame


@dataclass
class _Tally:
    layout: MarkerLayout
    frames: int = 0
    poses: int = 0
    fits: int = 0
    first_t: float | None = None
    last_t: float = 0.0
    analysis_ms: list[float] = field(default_factory=list)
    ground_seen: dict[int, int] = field(default_factory=dict)
    ground_resid: dict[int, list[float]] = field(default_factory=dict)
    robot_sizes: list[float] = field(default_factory=list)
    size_px: tuple[int, int] = (0, 0)
    statuses: dict[str, int] = field(default_factory=dict)

    def add(self, r: FrameResult) -> None:
        self.frames += 1
        self.first_t = r.t_s if self.first_t is None else self.first_t
        self.last_t = r.t_s
        self.analysis_ms.append(r.detect_ms)
        self.statuses[r.status.value] = self.statuses.get(r.status.value, 0) + 1
        for i in r.ground_ids(self.layout):
            self.ground_seen[i] = self.ground_seen.get(i, 0) + 1
        if r.homography is not None and r.homography_fresh:
            self.fits += 1
            for i, res in r.homography.marker_residuals_m:
                self.ground_resid.setdefault(i, []).append(res)
        if r.robot is not None:
            self.poses += 1
            self.robot_sizes.append(r.robot.measured_size_m)

    def span_s(self) -> float:
        return 0.0 if self.first_t is None else self.last_t - self.first_t

    def frame_rate_hz(self) -> float:
        span = self.span_s()
        return (self.frames - 1) / span if span > 0.0 else 0.0  # n frames span n - 1 periods

    def summary(self) -> dict[str, Any]:
        ms = self.analysis_ms or [0.0]
        return {
            "frames": self.frames,
            "width_px": self.size_px[0],
            "height_px": self.size_px[1],
            "poses": self.poses,
            "duration_s": self.span_s(),
            "frame_rate_hz": self.frame_rate_hz(),
            "pose_rate_hz": self.frame_rate_hz() * self.poses / max(self.frames, 1),
            "analysis_ms_median": statistics.median(ms),
            "analysis_ms_max": max(ms),
            "statuses": self.statuses,
            "ground_markers": {
                str(m.id): {
                    "seen": self.ground_seen.get(m.id, 0),
                    "residual_rms_m": statistics.median(self.ground_resid[m.id])
                    if m.id in self.ground_resid
                    else None,
                }
                for m in self.layout.ground_markers
            },
            "robot_marker": {
                "id": self.layout.robot_marker.id,
                "seen": self.poses,
                "measured_size_m": statistics.median(self.robot_sizes) if self.robot_sizes else None,
                "layout_size_m": self.layout.robot_marker.size_m,
            },
        }


def _frame_line(r: FrameResult, layout: MarkerLayout, t0: float) -> str:
    n = len(r.ground_ids(layout))
    fit = "none" if r.homography is None else ("fresh" if r.homography_fresh else "held")
    resid = f"{r.homography.residual_rms_m * 1000:8.2f}" if r.homography is not None else f"{'-':>8}"
    if r.robot is not None:
        p = r.robot.pose
        robot = f"x {p.x_m:8.4f}  y {p.y_m:8.4f}  θ {math.degrees(p.heading_rad):8.2f}°"
    else:
        robot = f"{r.status.value:<38}"
    ground = f"{n:>2}/{len(layout.ground_markers):<2} {fit:<5}"
    return f"{r.t_s - t0:8.3f}  {ground} {resid}  {robot}  {r.detect_ms:6.1f}"


def _print_summary(s: dict[str, Any], layout: MarkerLayout) -> None:
    share = 100.0 * s["poses"] / s["frames"] if s["frames"] else 0.0
    print(
        f"summary: {s['frames']} frames of {s['width_px']}x{s['height_px']} in {s['duration_s']:.2f} s "
        f"({s['frame_rate_hz']:.1f} frames/s), "
        f"pose in {s['poses']} ({s['pose_rate_hz']:.1f} poses/s, {share:.1f} %), "
        f"analysis median {s['analysis_ms_median']:.1f} ms (max {s['analysis_ms_max']:.1f} ms)"
    )
    parts = []
    for mid, g in s["ground_markers"].items():
        res = "-" if g["residual_rms_m"] is None else f"{g['residual_rms_m'] * 1000:.2f} mm"
        parts.append(f"{mid}: {g['seen']}/{s['frames']} ({res})")
    print("ground markers: " + ", ".join(parts))
    rob = s["robot_marker"]
    size = "-" if rob["measured_size_m"] is None else f"{rob['measured_size_m']:.4f} m"
    print(
        f"robot marker {rob['id']}: seen {rob['seen']}/{s['frames']}, measured side {size} "
        f"(layout {layout.robot_marker.size_m:g} m)"
    )
    others = {k: v for k, v in s["statuses"].items() if k != PoseStatus.OK.value}
    if others:
        print("no pose: " + ", ".join(f"{k} {v}" for k, v in others.items()))


def _check(
    args: argparse.Namespace, layout: MarkerLayout, source: FrameSource, analyzer: FrameAnalyzer
) -> int:
    if not (math.isfinite(args.every) and 0.0 <= args.every <= MAX_SECONDS):
        raise UsageError(f"--every = {args.every!r}: must be within [0, {MAX_SECONDS:g}] (0: every frame)")
    tally = _Tally(layout)
    next_print = -math.inf
    t0: float | None = None
    if not args.json:
        r = layout.robot_marker
        ids = [m.id for m in layout.ground_markers]
        print(
            f"camera check: {source.name}, layout {args.layout}: {layout.dictionary}, "
            f"ground ids {ids}, robot id {r.id}"
        )
        print(f"{'t s':>8}  {'ground':<11} {'resid mm':>8}  {'robot (m, °)':<38}  {'ms':>6}")
    for frame in _frames(source, args.seconds, args.frames):
        result = analyzer.analyze(frame.image, frame.t_s, frame.index)
        tally.add(result)
        t0 = frame.t_s if t0 is None else t0
        tally.size_px = (int(frame.image.shape[1]), int(frame.image.shape[0]))
        if not args.json and frame.t_s >= next_print:
            print(_frame_line(result, layout, t0))
            next_print = frame.t_s + args.every
    if tally.frames == 0:
        raise UsageError(f"{source.name}: no frames")
    summary = tally.summary()
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary, layout)
    if tally.fits == 0:
        if not args.json:
            print(
                f"check failed: never {analyzer.min_ground_markers} ground markers in one frame; "
                "is the layout's dictionary right, are the markers in view?"
            )
        return 1
    return 0


def _record(
    args: argparse.Namespace, layout: MarkerLayout, source: FrameSource, analyzer: FrameAnalyzer
) -> int:
    from omniball.drivers.camera.record import RecordFormat, SessionRecorder

    recorder = SessionRecorder(
        args.out, layout, source=source.name, fmt=RecordFormat(args.format), fps=args.fps or 30.0
    )
    print(f"recording {source.name} to {args.out} ({args.format}); Ctrl-C to stop")
    last_print = time.monotonic()
    try:
        try:
            for frame in _frames(source, args.seconds, args.frames):
                result = analyzer.analyze(frame.image, frame.t_s, frame.index)
                recorder.write(frame, result)
                if time.monotonic() - last_print >= 1.0:
                    last_print = time.monotonic()
                    print(f"  frame {frame.index + 1}: {result.status.value}")
        except KeyboardInterrupt:
            pass  # Ctrl-C ends a recording normally; the files are closed below
    finally:
        summary = recorder.close()
    if summary.frames == 0:
        raise UsageError(f"{source.name}: no frames")
    print(
        f"wrote {summary.folder}: {summary.frames} frames ({summary.poses} with a pose) over "
        f"{summary.duration_s:.2f} s"
    )
    return 0


def _markers(args: argparse.Namespace) -> int:
    from omniball.drivers.camera.markers import write_marker_sheets

    layout = load_layout(args.layout)
    try:
        paths = write_marker_sheets(layout, Path(args.out))
    except CameraError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"--out = {args.out!r}: cannot write: {exc.strerror}") from None
    print(
        f"wrote {len(paths)} marker sheets to {args.out} (print at 100 %, then check the black squares' size)"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    if args.camera_command == "markers":
        return _markers(args)
    _positive("--seconds", args.seconds, MAX_SECONDS)
    _positive("--frames", args.frames, 10**9)
    _positive("--width", args.width, 100_000)
    _positive("--height", args.height, 100_000)
    _positive("--fps", args.fps, 1000.0)
    if not (math.isfinite(args.latency_ms) and 0.0 <= args.latency_ms <= 1000.0):
        raise UsageError(f"--latency-ms = {args.latency_ms!r}: must be within [0, 1000]")
    layout = load_layout(args.layout)
    try:
        cv2_module()
        analyzer = FrameAnalyzer(layout)
        source = _open_source(args)
    except CameraError as exc:
        raise UsageError(str(exc)) from None
    try:
        if args.camera_command == "check":
            return _check(args, layout, source, analyzer)
        return _record(args, layout, source, analyzer)
    except CameraError as exc:
        raise UsageError(str(exc)) from None
    finally:
        source.close()
