"""``omniball serve --pose camera``: the OpenCV ArUco pose source wired into the console.

A recorded folder of synthetic overhead frames stands in for the camera (``--camera-replay``);
the console's measured pose must be the robot pose the frames were rendered at."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
from omniball.planner.state import Pose2D

from tests.serverproc import start_server, wait_for

ROOT = Path(__file__).resolve().parent.parent
LAYOUT = ROOT / "examples" / "camera_layout.json"


def test_serve_uses_the_camera_pose(tmp_path: Path) -> None:
    cv2: Any = pytest.importorskip("cv2")
    from omniball.drivers.camera.layout import load_layout
    from omniball.drivers.camera.synth import SceneCamera, SceneRenderer

    renderer = SceneRenderer(load_layout(LAYOUT), SceneCamera())
    truth = Pose2D(1.2, 0.9, math.radians(30.0))
    frames = tmp_path / "frames"
    frames.mkdir()
    image = renderer.render(truth)
    for k in range(300):  # 10 s of replay at 30 fps
        cv2.imwrite(str(frames / f"{k:04d}.png"), image)
    srv = start_server(tmp_path, "--pose", "camera", "--camera-replay", str(frames), "--layout", str(LAYOUT))
    try:
        with srv.client() as c:
            assert wait_for(lambda: c.get("/api/status").json()["pose"] is not None, 10.0), srv.output()
            pose = c.get("/api/status").json()["pose"]
        assert math.hypot(pose["x_m"] - truth.x_m, pose["y_m"] - truth.y_m) < 0.005
        assert abs(pose["heading_deg"] - 30.0) < 0.5
    finally:
        srv.stop()


def test_serve_camera_needs_a_layout(tmp_path: Path) -> None:
    import subprocess
    import sys

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "omniball.server.cli",
            "serve",
            "--pose",
            "camera",
            "--camera-device",
            "0",
            "--db",
            str(tmp_path / "x.db"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "layout" in lines[0] and "Traceback" not in r.stderr
