"""Builds the robot side for a setting: the real serial driver either to hardware or to the
firmware emulator with the simulated robot on a pty. Both use the same ``SerialMotorDriver``."""

from __future__ import annotations

import itertools
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from drivers.motor_driver import MotorDriver
from drivers.pose_source import PoseSample, PoseSource
from drivers.serial_driver import SerialMotorDriver
from drivers.sim.camera import SimulatedCamera
from drivers.sim.firmware import FirmwareEmulator
from drivers.sim.plant import SimulatedRobot
from drivers.sim.pty_link import PtyFirmware
from drivers.sim.truth import TruthParams, truth_preset
from planner.geometry import DriveGeometry
from server.inputs import load_json_file
from server.settings import RobotKind, Settings

_SIM_IDS = itertools.count()


class NoPoseSource:
    """Pose source for hardware without a camera: always "no pose"."""

    def latest(self) -> PoseSample | None:
        return None

    def close(self) -> None:
        return None


class RealtimeCamera:
    """The simulated camera driven by the wall clock (the plant runs on the pty thread)."""

    def __init__(self, camera: SimulatedCamera) -> None:
        self._camera = camera
        self._lock = threading.Lock()

    def latest(self) -> PoseSample | None:
        with self._lock:
            self._camera.update(time.monotonic())
            return self._camera.latest()

    def close(self) -> None:
        return None


@dataclass
class Hardware:
    """The driver, the pose source and, in simulation, the emulator on its pty."""

    driver: MotorDriver
    pose_source: PoseSource
    device: str
    firmware: PtyFirmware | None = None
    robot: SimulatedRobot | None = None
    extras: list[object] = field(default_factory=list)

    def close(self) -> None:
        try:
            self.driver.close()
        finally:
            self.pose_source.close()
            if self.firmware is not None:
                self.firmware.stop()


def load_truth(settings: Settings) -> TruthParams:
    if settings.truth:
        return TruthParams.from_json(load_json_file(settings.truth, "--truth"))
    return truth_preset(settings.preset)


def open_camera(settings: Settings) -> PoseSource:
    """The OpenCV ArUco pose source of ``--pose camera`` (imported only then: optional extra)."""
    from drivers.camera.capture import open_camera_pose_source
    from drivers.camera.layout import load_layout

    layout = load_layout(settings.layout or "")
    dev: int | str | None = settings.camera_device
    if isinstance(dev, str) and dev.isdigit():
        dev = int(dev)
    return open_camera_pose_source(layout, device=dev, replay=settings.camera_replay)


def camera_layout(settings: Settings) -> object | None:
    if settings.pose != "camera" or not settings.layout:
        return None
    from drivers.camera.layout import load_layout

    return load_layout(settings.layout)


def build_hardware(settings: Settings, geometry: DriveGeometry) -> Hardware:
    """Open the robot link; in sim mode first start the emulator on a fresh pty."""
    if settings.robot is RobotKind.SIM:
        truth = load_truth(settings)
        robot = SimulatedRobot(truth, motor_count=geometry.motor_count)
        emulator = FirmwareEmulator(robot, seed=settings.seed)
        # A stable name for this process's emulator, so a replug re-points it (tests use that).
        link = str(Path(tempfile.gettempdir()) / f"omniball-sim-{os.getpid()}-{next(_SIM_IDS)}.pty")
        firmware = PtyFirmware(emulator, baudrate=settings.baud, link_path=link)
        firmware.start()
        driver = SerialMotorDriver(
            firmware.device_path, motor_count=geometry.motor_count, baudrate=settings.baud
        )
        driver.connect()
        pose: PoseSource
        if settings.pose == "camera":
            pose = open_camera(settings)
        elif settings.pose == "none":
            pose = NoPoseSource()
        else:
            pose = RealtimeCamera(SimulatedCamera(robot, seed=settings.seed))
        return Hardware(driver, pose, firmware.device_path, firmware=firmware, robot=robot)
    pose = open_camera(settings) if settings.pose == "camera" else NoPoseSource()
    driver = SerialMotorDriver(settings.device, motor_count=geometry.motor_count, baudrate=settings.baud)
    try:
        driver.connect()
    except Exception:
        pose.close()
        raise
    return Hardware(driver, pose, settings.device)
