"""Builds the robot side for a setting: the real serial driver either to hardware or to the
firmware emulator with the simulated robot. Both use the same ``SerialMotorDriver``.

In simulation the emulator and the plant run in a process of their own
(:class:`omniball.drivers.sim.sim_process.SimProcess`, reached as the pyserial URL ``unix://<socket>``)
when the control loop does (``control = "process"``, what ``omniball serve`` uses), as a real
controller runs on its own chip; with
``control = "thread"`` (tests that reach the emulator to unplug it or inject faults) they run
in a thread of this process, where ``Hardware.firmware`` and ``Hardware.robot`` are reachable."""

from __future__ import annotations

import itertools
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from omniball.drivers.motor_driver import MotorDriver
from omniball.drivers.pose_source import PoseSample, PoseSource
from omniball.drivers.roboclaw import RoboClawDriver
from omniball.drivers.serial_driver import SerialMotorDriver
from omniball.drivers.sim.avr_link import AvrFirmware
from omniball.drivers.sim.camera import SimulatedCamera, TruePoseSource
from omniball.drivers.sim.firmware import FirmwareEmulator
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.pty_link import PtyFirmware
from omniball.drivers.sim.roboclaw_emulator import roboclaw_bus
from omniball.drivers.sim.sim_process import SimProcess
from omniball.drivers.sim.truth import TruthParams, truth_preset
from omniball.planner.geometry import DriveGeometry
from omniball.server.inputs import load_json_file
from omniball.server.settings import RobotKind, Settings

_SIM_IDS = itertools.count()


class NoPoseSource:
    """Pose source for hardware without a camera: always "no pose"."""

    def latest(self) -> PoseSample | None:
        return None

    def close(self) -> None:
        return None


class RealtimeCamera:
    """The simulated camera driven by the wall clock (the plant runs on the pty thread, here
    or in the simulator process)."""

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
    """The driver, the pose source and, in simulation, the emulator on its pty: in this
    process (``firmware``, ``robot``) or in the simulator process (``sim``)."""

    driver: MotorDriver
    pose_source: PoseSource
    device: str
    firmware: PtyFirmware | None = None
    robot: SimulatedRobot | None = None
    sim: SimProcess | None = None
    avr: AvrFirmware | None = None
    extras: list[object] = field(default_factory=list)

    def close(self) -> None:
        try:
            self.driver.close()
        finally:
            self.pose_source.close()
            if self.firmware is not None:
                self.firmware.stop()
            if self.sim is not None:
                self.sim.stop()
            if self.avr is not None:
                self.avr.stop()


def load_truth(settings: Settings) -> TruthParams:
    if settings.truth:
        return TruthParams.from_json(load_json_file(settings.truth, "--truth"))
    return truth_preset(settings.preset)


def open_camera(settings: Settings) -> PoseSource:
    """The OpenCV ArUco pose source of ``--pose camera`` (imported only then: optional extra)."""
    from omniball.drivers.camera.capture import open_camera_pose_source
    from omniball.drivers.camera.layout import load_layout

    layout = load_layout(settings.layout or "")
    dev: int | str | None = settings.camera_device
    if isinstance(dev, str) and dev.isdigit():
        dev = int(dev)
    return open_camera_pose_source(layout, device=dev, replay=settings.camera_replay)


def camera_layout(settings: Settings) -> object | None:
    if settings.pose != "camera" or not settings.layout:
        return None
    from omniball.drivers.camera.layout import load_layout

    return load_layout(settings.layout)


def _sim_pose_source(settings: Settings, truth: TruePoseSource) -> PoseSource:
    if settings.pose == "camera":
        return open_camera(settings)
    if settings.pose == "none":
        return NoPoseSource()
    return RealtimeCamera(SimulatedCamera(truth, seed=settings.seed))


def _build_sim(settings: Settings, geometry: DriveGeometry) -> Hardware:
    """The emulator and the plant in their own process (on a Unix socket) or in a thread (on a
    fresh pty, which tests unplug and replug)."""
    truth = load_truth(settings)
    sim: SimProcess | None = None
    avr: AvrFirmware | None = None
    firmware: PtyFirmware | None = None
    robot: SimulatedRobot | None = None
    true_pose: TruePoseSource
    if settings.control == "process":
        sim = SimProcess.start_in_private_dir(
            truth, motor_count=geometry.motor_count, baudrate=settings.baud, seed=settings.seed,
            mcu="roboclaw" if settings.controller == "roboclaw" else settings.mcu,
        )
        device, true_pose = sim.device_path, sim.pose
    elif settings.mcu == "avr":
        robot = SimulatedRobot(truth, motor_count=geometry.motor_count)
        avr = AvrFirmware(robot, baudrate=settings.baud)
        avr.start()
        device, true_pose = avr.device_path, robot
    else:
        robot = SimulatedRobot(truth, motor_count=geometry.motor_count)
        emulator = (
            roboclaw_bus(robot, truth, seed=settings.seed)
            if settings.controller == "roboclaw"
            else FirmwareEmulator(robot, seed=settings.seed)
        )
        # A stable name for this process's emulator, so a replug re-points it (tests use that).
        link = str(Path(tempfile.gettempdir()) / f"omniball-sim-{os.getpid()}-{next(_SIM_IDS)}.pty")
        firmware = PtyFirmware(emulator, baudrate=settings.baud, link_path=link)
        firmware.start()
        device, true_pose = firmware.device_path, robot
    try:
        driver = (
            roboclaw_driver(settings, geometry, device, truth.encoder_counts_per_m)
            if settings.controller == "roboclaw"
            else SerialMotorDriver(device, motor_count=geometry.motor_count, baudrate=settings.baud)
        )
        driver.connect()
        pose = _sim_pose_source(settings, true_pose)
    except Exception:
        if sim is not None:
            sim.stop()
        if firmware is not None:
            firmware.stop()
        if avr is not None:
            avr.stop()
        raise
    return Hardware(driver, pose, device, firmware=firmware, robot=robot, sim=sim, avr=avr)


def roboclaw_driver(
    settings: Settings, geometry: DriveGeometry, device: str, default_counts_per_m: float | None = None
) -> RoboClawDriver:
    """The RoboClaw driver of ``settings.motor_map``; in speed mode each ball's counts/s at full
    duty is its counts_per_m over its duty gain (``default_counts_per_m`` where the map has none)."""
    motors = settings.motor_map
    speed = None
    if settings.roboclaw_mode == "speed":
        speed = []
        for m, ball in zip(motors, geometry.balls, strict=True):
            cpm = m.counts_per_m if m.counts_per_m is not None else default_counts_per_m
            if cpm is None:  # validated() refuses this for real RoboClaws
                raise ValueError(f"motors.{m.ball}.counts_per_m: missing in speed mode")
            speed.append(cpm / ball.gain_duty_per_m_s)
    return RoboClawDriver(device, motors=motors, baudrate=settings.baud, speed_counts_per_s=speed)


def build_hardware(settings: Settings, geometry: DriveGeometry) -> Hardware:
    """Open the robot link; in sim mode first start the emulator on a fresh pty."""
    if settings.robot is RobotKind.SIM:
        return _build_sim(settings, geometry)
    pose = open_camera(settings) if settings.pose == "camera" else NoPoseSource()
    driver: MotorDriver = (
        roboclaw_driver(settings, geometry, settings.device)
        if settings.robot is RobotKind.ROBOCLAW
        else SerialMotorDriver(settings.device, motor_count=geometry.motor_count, baudrate=settings.baud)
    )
    try:
        driver.connect()
    except Exception:
        pose.close()
        raise
    return Hardware(driver, pose, settings.device)
