"""Where the control loop runs: in a thread of this process, or in a child process.

The loop is real-time work; in the server process the GIL is shared with planning requests,
JSON encoding and the page, which adds tens of milliseconds of jitter under load. So
``omniball serve`` runs the loop, the serial driver (and in simulation the emulator and the
plant) in a child process (``omniball.server.control.process.ProcessHost``). :class:`ThreadHost` runs
the same code in a thread, for tests that need to reach the emulator directly.

Both call ``on_rows(run_id, block)`` with recorded sample rows and ``on_finish(run_id,
status, metrics, reason)`` when a run ends, on a thread of their own.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from omniball.drivers.motor_driver import DriverStatus
from omniball.planner.arena import Arena
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.server.control.hardware import Hardware, build_hardware, camera_layout
from omniball.server.control.loop import ControlLoop, EndStatus, LoopSnapshot
from omniball.server.control.recorder import RunRecorder
from omniball.server.control.sources import PlanRun, RunSpec
from omniball.server.settings import Settings

_log = logging.getLogger("omniball.control")

RowsCallback = Callable[[int, npt.NDArray[np.float64]], None]
FinishCallback = Callable[[int, EndStatus, dict[str, float], str | None], None]


class ControlHostError(Exception):
    """The control host failed (the child process died, or a command raised)."""


class ControlHost(Protocol):
    device: str
    #: One line per process on the scheduling priority it got (empty in thread mode).
    scheduling: tuple[str, ...]

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def snapshot(self) -> LoopSnapshot: ...
    def driver_status(self) -> DriverStatus: ...
    def arm(self) -> None: ...
    def start_run(self, spec: RunSpec, run_id: int, kind: str) -> None: ...
    def start_jog(self, run_id: int, params: MotionParams) -> None: ...
    def jog(self, vx: float, vy: float, wz: float, received_s: float | None = None) -> bool: ...
    def jog_release(self) -> None: ...
    def abort(self) -> bool: ...
    def estop(self) -> None: ...
    def clear_estop(self) -> None: ...
    def set_geometry(self, geometry: DriveGeometry) -> None: ...
    def period_errors_s(self) -> list[float]: ...
    def jog_write_times_s(self) -> list[float]: ...
    def camera_frame(self) -> npt.NDArray[np.uint8] | None: ...


def arm_driver(hardware: Hardware) -> None:
    """Clear a latched fault if any and arm, unless already armed on this connection."""
    drv = hardware.driver
    st = drv.status()
    if st.state is not None and st.state.name in ("FAULT", "ESTOP"):
        drv.clear_fault()
    if not st.armed_since_connect or (st.state is not None and st.state.name != "ARMED"):
        drv.arm()


class LoopCore:
    """The loop plus its hardware; shared by both hosts."""

    def __init__(
        self,
        settings: Settings,
        geometry: DriveGeometry,
        jog_limits: MotionParams,
        on_rows: RowsCallback,
        on_finish: FinishCallback,
    ) -> None:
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
        )

    def recorder(self, run_id: int, spec: RunSpec | None) -> RunRecorder:
        sink = self._on_rows

        def append(row: npt.NDArray[np.float64]) -> None:
            sink(run_id, row)

        return RunRecorder(self.motor_count, append, spec.plan if isinstance(spec, PlanRun) else None)

    def call(self, name: str, args: tuple[Any, ...]) -> Any:
        loop = self.loop
        if name == "snapshot":
            return loop.snapshot()
        if name == "driver_status":
            return self.hardware.driver.status()
        if name == "arm":
            return arm_driver(self.hardware)
        if name == "start_run":
            spec, run_id, kind = args
            return loop.start_run(spec, run_id, self.recorder(run_id, spec), kind=kind)
        if name == "start_jog":
            run_id, params = args
            return loop.start_jog(run_id, self.recorder(run_id, None), params)
        if name == "camera_frame":
            return self.camera_frame()
        if name == "set_geometry":
            (geometry,) = args
            loop.set_geometry(geometry)
            self.motor_count = geometry.motor_count
            return None
        if name in (
            "jog",
            "jog_release",
            "abort",
            "estop",
            "clear_estop",
            "period_errors_s",
            "jog_write_times_s",
        ):
            return getattr(loop, name)(*args)
        raise ControlHostError(f"unknown control command {name!r}")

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


class ThreadHost:
    """The control loop in a thread of this process (tests; ``control = "thread"``)."""

    def __init__(
        self,
        settings: Settings,
        geometry: DriveGeometry,
        jog_limits: MotionParams,
        on_rows: RowsCallback,
        on_finish: FinishCallback,
    ) -> None:
        self._core = LoopCore(settings, geometry, jog_limits, on_rows, on_finish)
        self._estop_order = threading.Lock()
        self.hardware = self._core.hardware
        self.device = self.hardware.device
        self.scheduling: tuple[str, ...] = ()

    def start(self) -> None:
        self._core.loop.start()

    def stop(self) -> None:
        self._core.close()

    def _call(self, name: str, *args: Any) -> Any:
        return self._core.call(name, args)

    def snapshot(self) -> LoopSnapshot:
        snap: LoopSnapshot = self._call("snapshot")
        return snap

    def driver_status(self) -> DriverStatus:
        st: DriverStatus = self._call("driver_status")
        return st

    def arm(self) -> None:
        self._call("arm")

    def start_run(self, spec: RunSpec, run_id: int, kind: str) -> None:
        self._call("start_run", spec, run_id, kind)

    def start_jog(self, run_id: int, params: MotionParams) -> None:
        self._call("start_jog", run_id, params)

    def jog(self, vx: float, vy: float, wz: float, received_s: float | None = None) -> bool:
        """``received_s``: when the input reached the server (time.monotonic()); see ControlLoop.jog."""
        return bool(self._call("jog", vx, vy, wz, received_s))

    def jog_release(self) -> None:
        self._call("jog_release")

    def abort(self) -> bool:
        return bool(self._call("abort"))

    def estop(self) -> None:
        """Latch the e-stop and zero the duty now; the controller's ESTOP command (which waits
        for its ACK and retries on a bad link) is confirmed on a thread of its own, as in the
        control process, so this never waits on the link."""
        self._core.loop.latch_estop()

        def confirm() -> None:
            with self._estop_order:
                try:
                    self._call("estop")
                except Exception as exc:  # the loop holds zero duty regardless
                    _log.error("e-stop: the controller did not confirm ESTOP: %s", exc)

        threading.Thread(target=confirm, name="omniball-estop", daemon=True).start()

    def clear_estop(self) -> None:
        with self._estop_order:  # never before the ESTOP it clears
            self._call("clear_estop")

    def set_geometry(self, geometry: DriveGeometry) -> None:
        self._call("set_geometry", geometry)

    def period_errors_s(self) -> list[float]:
        errs: list[float] = self._call("period_errors_s")
        return errs

    def jog_write_times_s(self) -> list[float]:
        times: list[float] = self._call("jog_write_times_s")
        return times

    def camera_frame(self) -> npt.NDArray[np.uint8] | None:
        frame: npt.NDArray[np.uint8] | None = self._call("camera_frame")
        return frame
