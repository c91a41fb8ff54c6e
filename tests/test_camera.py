"""The overhead-camera pose source (drivers/camera) on synthetic frames, and ``omniball camera``.

Frames are rendered by ``omniball.drivers.camera.synth``: the example layout's ground markers and the
robot marker (0.25 m above the ground) seen by a tilted 1280×720 pinhole camera, through the
exact plane-to-image homographies, anti-aliased, then optionally blurred, noised, unevenly lit,
occluded or lens-distorted. The layout tests and the no-OpenCV tests run without cv2; the rest
need the ``camera`` extra.
"""

from __future__ import annotations

import dataclasses
import json
import math
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from omniball.drivers.camera.homography import apply_homography, correct_parallax, fit_homography
from omniball.drivers.camera.layout import (
    CameraPosition,
    MarkerLayout,
    RobotMarker,
    layout_from_json,
    load_layout,
    marker_corners,
)
from omniball.planner.errors import InvalidParameter
from omniball.planner.state import Pose2D

ROOT = Path(__file__).resolve().parent.parent
LAYOUT_FILE = ROOT / "examples" / "camera_layout.json"


def example_json() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(LAYOUT_FILE.read_text())
    return data


def heading_err_deg(a: float, b: float) -> float:
    return abs(math.degrees(math.remainder(a - b, 2.0 * math.pi)))


def pose_errors(found: Pose2D, true: Pose2D) -> tuple[float, float]:
    """(position error in mm, heading error in degrees)."""
    return (
        1000.0 * math.hypot(found.x_m - true.x_m, found.y_m - true.y_m),
        heading_err_deg(found.heading_rad, true.heading_rad),
    )


# ---------------------------------------------------------------- layout (no OpenCV needed)


def test_example_layout_loads_and_round_trips() -> None:
    layout = load_layout(LAYOUT_FILE)
    assert [m.id for m in layout.ground_markers] == [0, 1, 2, 3, 4]
    assert layout.robot_marker == RobotMarker(10, 0.15, 0.05, 0.0, 0.0, 0.25)
    assert layout.camera == CameraPosition(1.5, -0.4, 3.0)
    assert layout_from_json(json.loads(json.dumps(layout.to_json()))) == layout
    # Marker 3 is turned 90° CCW: its corner 0 (printed top-left, local (-h, +h)) goes to (-h, -h).
    assert layout.ground_markers[3].corners_world()[0] == pytest.approx([-0.1, 1.9])


def _edit(path: str, value: object) -> dict[str, Any]:
    """The example layout with one field set (``value`` ...: delete it)."""
    data = example_json()
    keys: list[Any] = [
        int(k) if k.isdigit() else k for k in path.replace("[", ".").replace("]", "").split(".")
    ]
    node: Any = data
    for k in keys[:-1]:
        node = node[k]
    if value is ...:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return data


@pytest.mark.parametrize(
    ("path", "value", "field", "rule"),
    [
        ("dictionary", "DICT_9X9_1", "layout.dictionary", "must be one of"),
        ("dictionary", ..., "layout.dictionary", "is required"),
        ("ground_markers", [], "layout.ground_markers", "at least 4"),
        ("ground_markers[1].id", 0, "layout.ground_markers[1].id", "duplicates ground_markers[0].id"),
        ("ground_markers[2].id", 50, "layout.ground_markers[2].id", "within [0, 49]"),
        ("ground_markers[2].id", True, "layout.ground_markers[2].id", "must be an integer"),
        ("ground_markers[1].size_m", -0.2, "layout.ground_markers[1].size_m", "> 0"),
        ("ground_markers[0].x_m", "1.0", "layout.ground_markers[0].x_m", "must be a number"),
        ("ground_markers[0].size", 0.2, "layout.ground_markers[0].size", "unknown field"),
        ("ground_markers[4].x_m", 0.05, "layout.ground_markers[4]", "overlaps ground_markers[3]"),
        ("robot_marker.id", 2, "layout.robot_marker.id", "must differ"),
        ("robot_marker.height_m", 3.5, "layout.robot_marker.height_m", "below camera.z_m"),
        ("robot_marker.yaw_deg", None, "layout.robot_marker.yaw_deg", "must be a number"),
        ("camera", ..., "layout.camera", "required when robot_marker.height_m > 0"),
        ("camera.z_m", -1.0, "layout.camera.z_m", "above the ground"),
        ("intrinsics", {"fx_px": 900, "fy_px": 900, "cx_px": 640}, "layout.intrinsics.cy_px", "is required"),
        (
            "intrinsics",
            {"fx_px": 900, "fy_px": 900, "cx_px": 640, "cy_px": 360, "distortion": [0.1, 0.0, 0.0]},
            "layout.intrinsics.distortion",
            "list of 4, 5, 8, 12, 14",
        ),
    ],
)
def test_layout_errors_name_the_field(path: str, value: object, field: str, rule: str) -> None:
    with pytest.raises(InvalidParameter) as err:
        layout_from_json(_edit(path, value))
    assert err.value.field == field
    assert rule in err.value.rule


def test_layout_file_errors_name_the_flag(tmp_path: Path) -> None:
    with pytest.raises(InvalidParameter) as err:
        load_layout(tmp_path / "missing.json")
    assert (err.value.field, err.value.rule) == ("--layout", "file not found")
    bad = tmp_path / "bad.json"
    bad.write_text('{"dictionary": "DICT_4X4_50",')
    with pytest.raises(InvalidParameter, match="invalid JSON at line 1"):
        load_layout(bad)
    nan = tmp_path / "nan.json"
    nan.write_text(json.dumps(example_json()).replace('"x_m": 3.0', '"x_m": NaN', 1))
    with pytest.raises(InvalidParameter, match="NaN is not allowed"):
        load_layout(nan)


# ------------------------------------------------------------ homography maths (no OpenCV)


def test_homography_fit_recovers_a_projective_map() -> None:
    rng = np.random.default_rng(3)
    h_true = np.array([[1.2, 0.1, 30.0], [-0.05, 0.9, 12.0], [1e-4, -2e-4, 1.0]])
    src = rng.uniform(0, 1000, (16, 2))
    dst = apply_homography(h_true, src)
    h = fit_homography(src, dst)
    assert h is not None
    assert np.allclose(h, h_true, rtol=1e-8, atol=1e-10)
    assert fit_homography(np.column_stack([src[:, 0], 2 * src[:, 0]]), dst) is None  # collinear
    assert fit_homography(src[:3], dst[:3]) is None


def test_parallax_is_a_scaling_about_the_nadir() -> None:
    cam = CameraPosition(1.0, -0.5, 3.0)
    true = np.array([[2.0, 1.5], [1.0, -0.5], [-1.0, 0.0]])
    h = 0.3
    # Where the ray from the lens through each point at height h meets the ground.
    c = np.array([cam.x_m, cam.y_m])
    seen = c + (true - c) * cam.z_m / (cam.z_m - h)
    assert np.allclose(correct_parallax(seen, cam, h), true, atol=1e-12)
    assert correct_parallax(seen, cam, 0.0) is seen


# ------------------------------------------------------------- OpenCV: detection and pose

CLEAN_POSES = [
    Pose2D(1.5, 1.0, 0.0),
    Pose2D(0.5, 0.4, math.radians(90.0)),
    Pose2D(2.5, 0.4, math.radians(-90.0)),
    Pose2D(2.6, 1.7, math.radians(179.9)),
    Pose2D(0.4, 1.7, math.radians(-179.9)),
    Pose2D(1.0, 1.2, math.pi),
    Pose2D(2.0, 0.8, math.radians(45.0)),
    Pose2D(1.2, 0.5, math.radians(-135.0)),
    Pose2D(0.8, 1.5, math.radians(135.0)),
    Pose2D(2.2, 1.4, math.radians(-45.0)),
    Pose2D(1.5, 1.0, math.radians(1.0)),
    Pose2D(1.9, 0.3, math.radians(-0.5)),
]


def random_poses(n: int, seed: int) -> list[Pose2D]:
    rng = np.random.default_rng(seed)
    return [
        Pose2D(rng.uniform(0.4, 2.6), rng.uniform(0.3, 1.7), rng.uniform(-math.pi, math.pi)) for _ in range(n)
    ]


@pytest.fixture(scope="module")
def cv2() -> Any:
    return pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def layout() -> MarkerLayout:
    return load_layout(LAYOUT_FILE)


@pytest.fixture(scope="module")
def renderer(cv2: Any, layout: MarkerLayout) -> Any:
    from omniball.drivers.camera.synth import SceneCamera, SceneRenderer

    cam = SceneCamera()
    assert layout.camera == CameraPosition(*cam.position)  # the example layout matches the camera
    return SceneRenderer(layout, cam)


def analyzer(layout: MarkerLayout, **kw: Any) -> Any:
    from omniball.drivers.camera.detector import FrameAnalyzer

    return FrameAnalyzer(layout, **kw)


def test_clean_frames_give_the_pose_within_5_mm_and_half_a_degree(
    renderer: Any, layout: MarkerLayout
) -> None:
    from omniball.drivers.camera.detector import PoseStatus

    an = analyzer(layout)
    worst = (0.0, 0.0)
    for k, true in enumerate(CLEAN_POSES + random_poses(12, seed=11)):
        result = an.analyze(renderer.render(true), t_s=0.1 * k, frame_index=k)
        assert result.status is PoseStatus.OK, (true, result.status)
        # The robot may hide one ground marker (it does near (0.4, 1.7)); the fit needs 4.
        assert result.homography_fresh and len(result.homography.marker_ids) >= 4
        sample = result.pose_sample()
        assert sample is not None and sample.t_s == pytest.approx(0.1 * k)
        assert -math.pi < sample.pose.heading_rad <= math.pi
        pos_mm, head_deg = pose_errors(sample.pose, true)
        assert pos_mm <= 5.0 and head_deg <= 0.5, (true, sample.pose)
        worst = (max(worst[0], pos_mm), max(worst[1], head_deg))
        assert result.robot.measured_size_m == pytest.approx(0.15, abs=0.002)
    print(f"clean: worst {worst[0]:.3f} mm, {worst[1]:.3f} deg over {len(CLEAN_POSES) + 12} poses")


def test_error_under_noise_blur_and_lighting(renderer: Any, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.synth import Effects

    cases = {
        # effects, bound on the largest position error (mm) and heading error (deg)
        "noisy": (
            Effects(blur_sigma_px=1.0, noise_sigma=6.0, gain_left=0.6, gain_right=1.3, offset=-10.0),
            1.5,
            0.4,
        ),
        "harsh": (Effects(blur_sigma_px=1.5, noise_sigma=12.0, gain_left=0.4, gain_right=1.0), 3.0, 1.5),
    }
    an = analyzer(layout)
    for name, (effects, max_mm, max_deg) in cases.items():
        errs = []
        for k, true in enumerate(random_poses(16, seed=5)):
            result = an.analyze(renderer.render(true, effects, seed=k), 0.0)
            assert result.robot is not None, (name, true, result.status)
            errs.append(pose_errors(result.robot.pose, true))
        e = np.array(errs)
        rms = np.sqrt((e**2).mean(axis=0))
        print(
            f"{name}: position rms {rms[0]:.2f} max {e[:, 0].max():.2f} mm, "
            f"heading rms {rms[1]:.3f} max {e[:, 1].max():.3f} deg"
        )
        assert e[:, 0].max() <= max_mm and e[:, 1].max() <= max_deg, name


def test_marker_height_needs_the_parallax_correction(renderer: Any, layout: MarkerLayout) -> None:
    true = Pose2D(0.4, 1.7, 0.3)
    flat = dataclasses.replace(layout, robot_marker=dataclasses.replace(layout.robot_marker, height_m=0.0))
    image = renderer.render(true)
    good = analyzer(layout).analyze(image, 0.0).robot
    naive = analyzer(flat).analyze(image, 0.0).robot
    assert pose_errors(good.pose, true)[0] <= 5.0
    # Uncorrected, the marker centre appears pushed away from the nadir by (P - N)·h/(z - h).
    cam, h = layout.camera, layout.robot_marker.height_m
    mx, my = renderer.robot_marker_centre(true)
    expect = np.array([mx - cam.x_m, my - cam.y_m]) * h / (cam.z_m - h)
    got = np.array([naive.marker_x_m - mx, naive.marker_y_m - my])
    assert np.linalg.norm(expect) > 0.2
    assert np.linalg.norm(got - expect) < 0.005
    assert heading_err_deg(naive.pose.heading_rad, true.heading_rad) <= 0.5  # scaling keeps angles


def test_lens_distortion_is_corrected_with_intrinsics(cv2: Any, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.synth import SceneCamera, SceneRenderer

    cam = SceneCamera(distortion=(-0.12, 0.03, 0.0, 0.0, 0.0))
    scene = SceneRenderer(layout, cam)
    calibrated = analyzer(dataclasses.replace(layout, intrinsics=cam.intrinsics()))
    uncalibrated = analyzer(layout)
    for true in (Pose2D(1.0, 1.2, 0.5), Pose2D(0.4, 0.4, -2.0), Pose2D(2.7, 1.7, 3.0)):
        image = scene.render(true)
        good = calibrated.analyze(image, 0.0)
        bad = uncalibrated.analyze(image, 0.0)
        pos_mm, head_deg = pose_errors(good.robot.pose, true)
        assert pos_mm <= 5.0 and head_deg <= 0.5
        assert good.homography.residual_rms_m < 0.001
        # Without the lens model the ground fit shows it: residuals of several mm.
        assert bad.homography.residual_rms_m > 0.003
        assert pose_errors(bad.robot.pose, true)[0] > pos_mm


def test_occluded_or_absent_robot_gives_no_pose(renderer: Any, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.detector import PoseStatus
    from omniball.drivers.camera.synth import Effects

    an = analyzer(layout)
    true = Pose2D(1.5, 1.0, 0.7)
    assert an.analyze(renderer.render(true), 0.0).robot is not None
    for fraction in (0.5, 1.0):
        result = an.analyze(renderer.render(true, Effects(occlude_fraction=fraction)), 1.0)
        assert (result.status, result.robot, result.pose_sample()) == (PoseStatus.MARKER_NOT_SEEN, None, None)
        assert result.homography_fresh  # the ground plane is still there
    assert an.analyze(renderer.render(None), 2.0).status is PoseStatus.MARKER_NOT_SEEN


def _hide_ground_markers(cv2: Any, renderer: Any, image: np.ndarray, ids: set[int]) -> np.ndarray:
    out = image.copy()
    h = renderer.camera.plane_to_image(0.0)
    for m in renderer.layout.ground_markers:
        if m.id in ids:
            sheet = marker_corners(m.x_m, m.y_m, m.size_m * 2.0, m.yaw_rad)
            cv2.fillPoly(out, [np.round(apply_homography(h, sheet)).astype(np.int32)], (110, 110, 110))
    return out


def test_ground_plane_is_held_while_ground_markers_are_covered(
    cv2: Any, renderer: Any, layout: MarkerLayout
) -> None:
    from omniball.drivers.camera.detector import PoseStatus

    true = Pose2D(1.2, 0.9, -2.0)
    covered = _hide_ground_markers(cv2, renderer, renderer.render(true), {1, 2})
    fresh = analyzer(layout)
    assert fresh.analyze(covered, 0.0).status is PoseStatus.NO_GROUND_PLANE  # 3 of 5 < 4, none before
    an = analyzer(layout)
    assert an.analyze(renderer.render(true), 0.0).homography_fresh
    held = an.analyze(covered, 1.0)
    assert held.status is PoseStatus.OK and not held.homography_fresh
    assert held.homography.marker_ids == (0, 1, 2, 3, 4)
    assert pose_errors(held.robot.pose, true)[0] <= 5.0
    # With min_ground_markers=3 the same frame is fitted on its own three markers.
    own = analyzer(layout, min_ground_markers=3).analyze(covered, 0.0)
    assert own.homography_fresh and own.homography.marker_ids == (0, 3, 4)
    with pytest.raises(InvalidParameter) as err:
        analyzer(layout, min_ground_markers=6)
    assert err.value.field == "min_ground_markers"


def test_robot_marker_seen_twice_is_ambiguous(renderer: Any, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.detector import PoseStatus

    empty = renderer.render(None)
    a = renderer.render(Pose2D(0.8, 1.0, 0.0))
    b = renderer.render(Pose2D(2.2, 1.0, 1.0))
    both = np.where(b != empty, b, a)
    result = analyzer(layout).analyze(both, 0.0)
    assert result.status is PoseStatus.MARKER_SEEN_TWICE and result.robot is None
    assert [m.id for m in result.markers].count(10) == 2


def test_overlay_draws_on_a_copy(renderer: Any, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.detector import draw_overlay

    image = renderer.render(Pose2D(1.5, 1.0, 0.0))
    before = image.copy()
    out = draw_overlay(image, analyzer(layout).analyze(image, 0.0), layout)
    assert out.shape == image.shape and np.array_equal(image, before)
    assert int(np.count_nonzero(np.any(out != image, axis=2))) > 1000


def test_marker_sheets_are_true_size_and_match_the_detector(
    cv2: Any, layout: MarkerLayout, tmp_path: Path
) -> None:
    import re

    from omniball.drivers.camera.markers import write_marker_sheets

    paths = write_marker_sheets(layout, tmp_path)
    assert sorted(p.name for p in paths) == [*(f"ground-{i}.svg" for i in range(5)), "robot-10.svg"]
    svg = (tmp_path / "robot-10.svg").read_text()
    # 150 mm of black square in 6 cells of 25 mm, one cell of white margin each side.
    assert 'width="200.0000mm"' in svg
    cells = np.ones((6, 6), dtype=np.uint8)
    for x, y in re.findall(r'<rect x="([\d.]+)" y="([\d.]+)" width="25.0000"', svg):
        cells[round((float(y) - 25.0) / 25.0), round((float(x) - 25.0) / 25.0)] = 0
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    assert np.array_equal(cells, (cv2.aruco.generateImageMarker(d, 10, 6) > 127).astype(np.uint8))
    assert cells[0].sum() == 0 and cells[:, 0].sum() == 0  # the black border


# ---------------------------------------------------------------- sources and recordings


def _session_frames(renderer: Any) -> list[tuple[Pose2D | None, Any]]:
    from omniball.drivers.camera.synth import Effects

    frames: list[tuple[Pose2D | None, Any]] = []
    for k in range(8):
        pose = Pose2D(0.8 + 0.1 * k, 1.0, math.radians(-170.0 + 45.0 * k))
        if k == 5:
            frames.append((pose, renderer.render(pose, Effects(occlude_fraction=0.6))))
        else:
            frames.append((pose, renderer.render(pose, Effects(noise_sigma=4.0), seed=k)))
    return frames


@pytest.fixture(scope="module")
def image_folder(renderer: Any, cv2: Any, tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    for k, (_, image) in enumerate(_session_frames(renderer)):
        cv2.imwrite(str(folder / f"{k:04d}.png"), image)
    return folder


def _replay_poses(path: Path, layout: MarkerLayout) -> list[tuple[float, Pose2D | None]]:
    from omniball.drivers.camera.sources import open_replay

    an = analyzer(layout)
    source = open_replay(path)
    out = []
    while (frame := source.read()) is not None:
        r = an.analyze(frame.image, frame.t_s, frame.index)
        out.append((frame.t_s, None if r.robot is None else r.robot.pose))
    source.close()
    return out


def _record(src: Path, out: Path, layout: MarkerLayout, fmt: str) -> Any:
    from omniball.drivers.camera.record import RecordFormat, SessionRecorder
    from omniball.drivers.camera.sources import open_replay

    an = analyzer(layout)
    source = open_replay(src)
    with SessionRecorder(out, layout, source=source.name, fmt=RecordFormat(fmt)) as rec:
        while (frame := source.read()) is not None:
            rec.write(frame, an.analyze(frame.image, frame.t_s, frame.index))
    source.close()
    return rec.close()


def _jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (path / "poses.jsonl").read_text().splitlines()]


def test_recorded_image_session_replays_deterministically(
    image_folder: Path, layout: MarkerLayout, tmp_path: Path
) -> None:
    summary = _record(image_folder, tmp_path / "s", layout, "images")
    assert (summary.frames, summary.poses) == (8, 7)
    assert summary.duration_s == pytest.approx(7 / 30.0)
    rows = _jsonl(tmp_path / "s")
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    assert meta["format"] == "images" and meta["frames"] == 8 and meta["width_px"] == 1280
    assert layout_from_json(meta["layout"]) == layout
    assert rows[5]["status"] == "robot marker not seen" and rows[5]["x_m"] is None
    first = _replay_poses(tmp_path / "s", layout)
    second = _replay_poses(tmp_path / "s", layout)
    assert first == second
    assert [t for t, _ in first] == [r["t_s"] for r in rows]
    for (_, pose), row in zip(first, rows, strict=True):
        if pose is None:
            assert row["x_m"] is None
        else:  # bit-identical to what was recorded
            assert (pose.x_m, pose.y_m, math.degrees(pose.heading_rad)) == (
                row["x_m"],
                row["y_m"],
                row["heading_deg"],
            )


def test_recorded_video_session_replays_within_the_noise(
    image_folder: Path, layout: MarkerLayout, tmp_path: Path
) -> None:
    summary = _record(image_folder, tmp_path / "v", layout, "video")
    assert summary.frames == 8 and (tmp_path / "v" / "video.avi").stat().st_size > 10_000
    rows = _jsonl(tmp_path / "v")
    replay = _replay_poses(tmp_path / "v", layout)
    assert [t for t, _ in replay] == [r["t_s"] for r in rows]
    for (_, pose), row in zip(replay, rows, strict=True):
        if row["x_m"] is not None and pose is not None:  # MJPG is lossy: near, not equal
            assert math.hypot(pose.x_m - row["x_m"], pose.y_m - row["y_m"]) < 0.003
            assert heading_err_deg(pose.heading_rad, math.radians(row["heading_deg"])) < 0.5
    assert sum(p is not None for _, p in replay) >= 6


def test_recorder_refuses_a_folder_in_use(image_folder: Path, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.record import SessionRecorder

    with pytest.raises(InvalidParameter) as err:
        SessionRecorder(image_folder, layout, source="test")
    assert err.value.field == "--out"


class QueueFrames:
    """A frame source the test feeds by hand (an Exception in the queue is raised by read)."""

    def __init__(self, name: str = "queue") -> None:
        self.name = name
        self.items: queue.Queue[Any] = queue.Queue()
        self.closed = threading.Event()

    def read(self) -> Any:
        item = self.items.get(timeout=10.0)
        if isinstance(item, Exception):
            raise item
        return item

    def close(self) -> None:
        self.closed.set()


def _until(cond: Any, timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.005)


def test_pose_source_never_reports_a_stale_pose(renderer: Any, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.capture import CameraPoseSource, CaptureState
    from omniball.drivers.camera.errors import CaptureError
    from omniball.drivers.camera.sources import Frame
    from omniball.drivers.camera.synth import Effects

    true = Pose2D(1.5, 1.0, 2.0)
    seen, hidden = renderer.render(true), renderer.render(true, Effects(occlude_fraction=1.0))
    first, second = QueueFrames("first"), QueueFrames("second")
    src = CameraPoseSource(first, analyzer(layout), reopen=lambda: second, retry_s=0.01).start()
    assert src.latest() is None  # nothing captured yet
    first.items.put(Frame(0, 10.0, seen))
    _until(lambda: src.stats().frames == 1)
    sample = src.latest()
    assert sample is not None and sample.t_s == 10.0 and pose_errors(sample.pose, true)[0] < 5.0
    first.items.put(Frame(1, 10.033, hidden))
    _until(lambda: src.stats().frames == 2)
    assert src.latest() is None  # the marker is lost: no pose, not the one from frame 0
    frame_and_result = src.latest_frame()
    assert frame_and_result is not None and frame_and_result[0].index == 1
    first.items.put(Frame(2, 10.067, seen))
    _until(lambda: src.stats().frames == 3)
    assert src.latest() is not None
    first.items.put(CaptureError("first", "unplugged"))
    _until(lambda: first.closed.is_set())
    assert src.latest() is None  # while the device is being reopened
    assert src.stats().state in (CaptureState.RECONNECTING, CaptureState.STARTING, CaptureState.RUNNING)
    second.items.put(Frame(0, 20.0, seen))
    _until(lambda: src.stats().frames == 4)
    assert src.stats().state is CaptureState.RUNNING and src.latest().t_s == 20.0
    assert src.stats().last_error == "first: unplugged"
    second.items.put(None)  # the source ends: the thread stops and closes it
    assert src.wait(10.0) and second.closed.is_set()
    assert src.stats().state is CaptureState.ENDED and src.latest() is not None  # the last frame's pose stays
    src.close()
    assert src.latest() is None and src.latest_frame() is None
    assert src.stats().state is CaptureState.CLOSED


def test_pose_source_fails_closed_on_an_analysis_error(renderer: Any, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.capture import CameraPoseSource, CaptureState
    from omniball.drivers.camera.sources import Frame

    frames = QueueFrames()
    src = CameraPoseSource(frames, analyzer(layout)).start()
    frames.items.put(Frame(0, 1.0, renderer.render(Pose2D(1.5, 1.0, 0.0))))
    _until(lambda: src.latest() is not None)
    frames.items.put(Frame(1, 1.033, np.zeros((0, 0, 3), np.uint8)))  # OpenCV raises on it
    assert src.wait(10.0)
    stats = src.stats()
    assert stats.state is CaptureState.FAILED and "capture thread stopped" in (stats.last_error or "")
    assert src.latest() is None and frames.closed.is_set()
    src.close()


def test_open_camera_pose_source(image_folder: Path, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.capture import CaptureState, open_camera_pose_source
    from omniball.drivers.camera.errors import CaptureError

    src = open_camera_pose_source(layout, replay=image_folder, realtime=False)
    assert src.wait(10.0) and src.stats().state is CaptureState.ENDED and src.stats().frames == 8
    src.close()
    with pytest.raises(InvalidParameter):
        open_camera_pose_source(layout)
    with pytest.raises(CaptureError):
        open_camera_pose_source(layout, device="/nonexistent/video99")


def test_pose_source_replays_a_folder_in_real_time(image_folder: Path, layout: MarkerLayout) -> None:
    from omniball.drivers.camera.capture import CameraPoseSource, CaptureState
    from omniball.drivers.camera.sources import open_replay

    start = time.monotonic()
    src = CameraPoseSource(open_replay(image_folder), analyzer(layout), realtime=True).start()
    assert src.wait(10.0)
    elapsed = time.monotonic() - start
    stats = src.stats()
    assert (stats.state, stats.frames, stats.poses) == (CaptureState.ENDED, 8, 7)
    assert elapsed >= 7 / 30.0 - 0.01
    last = src.latest()
    assert last is not None and start <= last.t_s <= time.monotonic()  # re-stamped on the monotonic clock
    assert stats.frame_rate_hz == pytest.approx(30.0, rel=0.05)
    src.close()


def test_device_source_stamps_capture_times(image_folder: Path, layout: MarkerLayout, tmp_path: Path) -> None:
    from omniball.drivers.camera.errors import CaptureError
    from omniball.drivers.camera.sources import DeviceFrames

    _record(image_folder, tmp_path / "v", layout, "video")
    before = time.monotonic()
    dev = DeviceFrames(str(tmp_path / "v" / "video.avi"))  # VideoCapture takes a path as a device
    frames = [dev.read() for _ in range(3)]
    dev.close()
    assert [f.index for f in frames] == [0, 1, 2]
    assert all(before <= f.t_s <= time.monotonic() for f in frames)
    assert frames[0].t_s <= frames[1].t_s <= frames[2].t_s
    with pytest.raises(CaptureError, match="cannot open the camera"):
        DeviceFrames("/nonexistent/video99")


# ------------------------------------------------------------------------------- the CLI


def omniball() -> list[str]:
    exe = Path(sys.executable).parent / "omniball"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("omniball")
    if found is None:
        pytest.skip("omniball entry point is not installed")
    return [found]


def run_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*omniball(), "camera", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        check=False,
        env=env,
    )


def test_cli_check_and_record_on_a_replay(image_folder: Path, tmp_path: Path) -> None:
    res = run_cli("check", "--replay", str(image_folder), "--layout", str(LAYOUT_FILE), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert (out["frames"], out["poses"], out["width_px"]) == (8, 7, 1280)
    assert out["frame_rate_hz"] == pytest.approx(30.0) and out["pose_rate_hz"] == pytest.approx(30.0 * 7 / 8)
    assert out["statuses"] == {"ok": 7, "robot marker not seen": 1}
    assert all(g["seen"] == 8 for g in out["ground_markers"].values())
    res = run_cli("check", "--replay", str(image_folder), "--layout", str(LAYOUT_FILE), "--every", "0")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert len([ln for ln in lines if "fresh" in ln]) == 8 and lines[-1] == "no pose: robot marker not seen 1"
    res = run_cli(
        "record",
        "--replay",
        str(image_folder),
        "--layout",
        str(LAYOUT_FILE),
        "--out",
        str(tmp_path / "rec"),
        "--format",
        "images",
        "--frames",
        "4",
    )
    assert res.returncode == 0, res.stderr
    assert "wrote" in res.stdout and len(_jsonl(tmp_path / "rec")) == 4


def test_cli_check_fails_without_ground_markers(cv2: Any, tmp_path: Path) -> None:
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"{k}.png"), np.full((720, 1280, 3), 120, np.uint8))
    res = run_cli("check", "--replay", str(tmp_path), "--layout", str(LAYOUT_FILE))
    assert res.returncode == 1
    assert "check failed: never 4 ground markers" in res.stdout


def _one_line_error(res: subprocess.CompletedProcess[str]) -> str:
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert res.stdout == ""
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    return lines[0]


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    replay = ("--replay", str(tmp_path))  # the layout and the flags are checked first
    assert "--layout" in _one_line_error(run_cli("check", *replay, "--layout", str(tmp_path / "none.json")))
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert "invalid JSON" in _one_line_error(run_cli("check", *replay, "--layout", str(bad)))
    field = tmp_path / "field.json"
    field.write_text(json.dumps(_edit("ground_markers[1].size_m", 0)))
    assert "layout.ground_markers[1].size_m" in _one_line_error(
        run_cli("check", *replay, "--layout", str(field))
    )
    assert "--seconds" in _one_line_error(
        run_cli("check", *replay, "--layout", str(LAYOUT_FILE), "--seconds", "0")
    )
    assert "required" in _one_line_error(run_cli("check", "--layout", str(LAYOUT_FILE)))


def test_cli_bad_sources_are_one_line_and_exit_2(cv2: Any, image_folder: Path, tmp_path: Path) -> None:
    line = _one_line_error(run_cli("check", "--replay", str(tmp_path / "nope"), "--layout", str(LAYOUT_FILE)))
    assert "nope" in line and "file not found" in line
    line = _one_line_error(run_cli("check", "--replay", str(tmp_path), "--layout", str(LAYOUT_FILE)))
    assert "no images" in line
    args = ("--replay", str(image_folder), "--layout", str(LAYOUT_FILE), "--out", str(image_folder))
    line = _one_line_error(run_cli("record", *args))
    assert "--out" in line and "new or empty folder" in line


@pytest.fixture
def without_cv2(tmp_path: Path) -> dict[str, str]:
    """An environment whose Python cannot import cv2 (a sitecustomize that refuses it)."""
    import os

    site = tmp_path / "nocv2"
    site.mkdir()
    (site / "sitecustomize.py").write_text(
        "import sys\n\n"
        "class _NoCv2:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'cv2' or name.startswith('cv2.'):\n"
        "            raise ModuleNotFoundError(\"No module named 'cv2'\")\n"
        "        return None\n\n"
        "sys.meta_path.insert(0, _NoCv2())\n"
    )
    return {**os.environ, "PYTHONPATH": str(site)}


def test_without_opencv_the_project_imports_and_the_cli_says_how_to_install(
    without_cv2: dict[str, str], tmp_path: Path
) -> None:
    code = (
        "import importlib, sys\n"
        "for m in ('omniball.drivers.camera', 'omniball.drivers.camera.layout',"
        " 'omniball.drivers.camera.homography', 'omniball.drivers.camera.detector',"
        " 'omniball.drivers.camera.sources', 'omniball.drivers.camera.capture',"
        " 'omniball.drivers.camera.record', 'omniball.drivers.camera.synth',"
        " 'omniball.drivers.camera.markers',"
        " 'omniball.server.commands.camera_cmd', 'omniball.server.cli'):\n"
        "    importlib.import_module(m)\n"
        "from omniball.drivers.camera.opencv import opencv_available\n"
        "assert 'cv2' not in sys.modules and not opencv_available()\n"
        "print('ok')\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=without_cv2,
        timeout=60,
        check=False,
    )
    assert res.returncode == 0 and res.stdout == "ok\n", res.stderr
    help_ = subprocess.run(
        [*omniball(), "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=without_cv2,
        timeout=60,
        check=False,
    )
    assert help_.returncode == 0 and "camera" in help_.stdout
    line = _one_line_error(
        run_cli("check", "--replay", str(tmp_path), "--layout", str(LAYOUT_FILE), env=without_cv2)
    )
    assert "pip install omniball[camera]" in line
