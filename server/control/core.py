"""The control loop with its hardware, and the one place its commands are served:
:meth:`LoopCore.call` (a ``commands.Channel``), in this process or in the control process."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TypeVar, cast

import numpy as np
import numpy.typing as npt
from omniball.drivers.protocol import ControllerState
from omniball.planner.arena import Arena
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.server.control.commands import (
    Abort,
    Arm,
    Call,
    ClearEstop,
    Estop,
    GetCameraFrame,
    GetDriverStatus,
    GetJogWriteTimes,
    GetPeriodErrors,
    GetSnapshot,
    Jog,
    JogRelease,
    SetGeometry,
    StartJog,
    StartRun,
)
from omniball.server.control.hardware import Hardware, build_hardware, camera_layout
from omniball.server.control.loop import ControlLoop
from omniball.server.control.recorder import RunRecorder
from omniball.server.control.sources import PlanRun, RunSpec
from omniball.server.control.status import EndStatus
from omniball.server.settings import Settings

T = TypeVar("T")
RowsCallback = Callable[[int, npt.NDArray[np.float64]], None]
"""``(run_id, rows)``: recorded sample rows of a run."""
FinishCallback = Callable[[int, EndStatus, dict[str, float], str | None], None]
"""``(run_id, status, metrics, reason)`` when a run ends."""


class ControlHostError(Exception):
    """The control host failed (the child process died, or a command raised)."""


def arm_driver(hardware: Hardware) -> None:
    """Clear a latched fault if any and arm, unless already armed on this connection."""
    drv = hardware.driver
    st = drv.status()
    if st.state in (ControllerState.FAULT, ControllerState.ESTOP):
        drv.clear_fault()
    if not st.armed_since_connect or (st.state is not None and st.state is not ControllerState.ARMED):
        drv.arm()


def confirm_estop(loop: ControlLoop, order: threading.Lock, on_error: Callable[[Exception], None]) -> None:
    """The second half of an e-stop whose latch is in (``loop.latch_estop``): on a thread of its
    own, holding ``order`` (so a command after the e-stop, a clear say, never reaches the
    controller before its ESTOP), have the controller confirm it; it may retry on a bad link."""

    def confirm() -> None:
        with order:
            try:
                loop.estop()
            except Exception as exc:  # the loop holds zero duty regardless
                on_error(exc)

    threading.Thread(target=confirm, name="omniball-estop", daemon=True).start()


class LoopCore:
    """The loop plus its hardware; shared by both hosts."""

    def __init__(
        self,
        settings: Settings,
        geometry: DriveGeometry,
        jog_limits: MotionParams,
        on_rows: RowsCallback,
        on_finish: FinishCallback,
        *,
        own_process: bool = False,
    ) -> None:
        """``own_process``: this process runs nothing but the loop and its hardware (the
        control process), so the loop may take over its garbage collector."""
        self.hardware = build_hardware(settings, geometry)
        self.camera_layout = camera_layout(settings)
        self.motor_count = geometry.motor_count
        self._on_rows = on_rows

        def finished(
            run_id: int, status: EndStatus, metrics: dict[str, float], _rec: RunRecorder, reason: str | None
        ) -> None:
            on_finish(run_id, status, metrics, reason)

        self.loop = ControlLoop(
            self.hardware.driver,
            self.hardware.pose_source,
            geometry,
            jog_limits,
            finished,
            rate_hz=settings.loop_hz,
            arena=Arena(settings.arena_half_size_m),
            gc_between_runs=own_process,
        )

    def recorder(self, run_id: int, spec: RunSpec | None) -> RunRecorder:
        sink = self._on_rows

        def append(row: npt.NDArray[np.float64]) -> None:
            sink(run_id, row)

        return RunRecorder(self.motor_count, append, spec.plan if isinstance(spec, PlanRun) else None)

    def call(self, command: Call[T]) -> T:
        """Serve one command here, on the caller's thread; its answer, or what it raised."""
        return cast(T, self._serve(command))

    def _serve(self, command: Call[object]) -> object:
        loop = self.loop
        match command:
            case GetSnapshot():
                return loop.snapshot()
            case GetDriverStatus():
                return self.hardware.driver.status()
            case GetCameraFrame():
                return self.camera_frame()
            case GetPeriodErrors():
                return loop.period_errors_s()
            case GetJogWriteTimes():
                return loop.jog_write_times_s()
            case Arm():
                arm_driver(self.hardware)
            case StartRun(spec, run_id, kind):
                loop.start_run(spec, run_id, self.recorder(run_id, spec), kind=kind)
            case StartJog(run_id, params):
                loop.start_jog(run_id, self.recorder(run_id, None), params)
            case Jog(vx, vy, wz, received_s):
                return loop.jog(vx, vy, wz, received_s)
            case JogRelease():
                loop.jog_release()
            case Abort():
                return loop.abort()
            case Estop():
                loop.estop()
            case ClearEstop():
                loop.clear_estop()
            case SetGeometry(geometry):
                loop.set_geometry(geometry)
                self.motor_count = geometry.motor_count
            case _:
                raise ControlHostError(f"unknown control command {command!r}")
        return None

    def camera_frame(self) -> npt.NDArray[np.uint8] | None:
        """A small RGB preview of the newest camera frame with detections, if a camera is used."""
        if self.camera_layout is None:
            return None
        from omniball.drivers.camera.capture import CameraPoseSource
        from omniball.drivers.camera.preview import preview_rgb

        src = self.hardware.pose_source
        if not isinstance(src, CameraPoseSource):
            return None
        return preview_rgb(src, self.camera_layout)  # type: ignore[arg-type]

    def close(self) -> None:
        try:
            self.loop.stop()
        finally:
            self.hardware.close()
