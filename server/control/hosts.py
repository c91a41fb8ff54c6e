"""Where the control loop runs: in a thread of this process, or in a child process.

The loop is real-time work; in the server process the GIL is shared with planning requests,
JSON encoding and the page, which adds tens of milliseconds of jitter under load. So
``omniball serve`` runs the loop, the serial driver (and in simulation the emulator and the
plant) in a child process (``omniball.server.control.process.ProcessHost``). :class:`ThreadHost`
runs the same code in a thread, for tests that need to reach the emulator directly.

Both are a :class:`ControlHost`, and both hold a :class:`LoopProxy`: the typed commands over
a :class:`~omniball.server.control.commands.Channel` (the loop itself here, the pipe there).
Both call ``on_rows(run_id, block)`` with recorded sample rows and ``on_finish(run_id,
status, metrics, reason)`` when a run ends, on a thread of their own.
"""

from __future__ import annotations

import logging
import threading
from typing import Protocol

import numpy as np
import numpy.typing as npt
from omniball.drivers.motor_driver import DriverStatus
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.server.control.commands import (
    Abort,
    Arm,
    Channel,
    ClearEstop,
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
from omniball.server.control.core import FinishCallback, LoopCore, RowsCallback, confirm_estop
from omniball.server.control.sources import RunSpec
from omniball.server.control.status import LoopSnapshot
from omniball.server.settings import Settings

_log = logging.getLogger("omniball.control")


class ControlHost(Protocol):
    """What the console asks of the control loop, wherever it runs."""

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


class LoopProxy:
    """The control loop's commands as typed methods, each one command over ``channel``."""

    def __init__(self, channel: Channel) -> None:
        self.channel = channel

    def snapshot(self) -> LoopSnapshot:
        return self.channel.call(GetSnapshot())

    def driver_status(self) -> DriverStatus:
        return self.channel.call(GetDriverStatus())

    def camera_frame(self) -> npt.NDArray[np.uint8] | None:
        return self.channel.call(GetCameraFrame())

    def period_errors_s(self) -> list[float]:
        return self.channel.call(GetPeriodErrors())

    def jog_write_times_s(self) -> list[float]:
        return self.channel.call(GetJogWriteTimes())

    def arm(self) -> None:
        self.channel.call(Arm())

    def start_run(self, spec: RunSpec, run_id: int, kind: str) -> None:
        self.channel.call(StartRun(spec, run_id, kind))

    def start_jog(self, run_id: int, params: MotionParams) -> None:
        self.channel.call(StartJog(run_id, params))

    def jog(self, vx: float, vy: float, wz: float, received_s: float | None = None) -> bool:
        """``received_s``: when the input reached the server (time.monotonic()); see ControlLoop.jog."""
        return self.channel.call(Jog(vx, vy, wz, received_s))

    def jog_release(self) -> None:
        self.channel.call(JogRelease())

    def abort(self) -> bool:
        return self.channel.call(Abort())

    def clear_estop(self) -> None:
        self.channel.call(ClearEstop())

    def set_geometry(self, geometry: DriveGeometry) -> None:
        self.channel.call(SetGeometry(geometry))


class ThreadHost:
    """The control loop in a thread of this process (tests; ``control = "thread"``). Commands
    are served on the caller's thread; ``hardware`` reaches the emulator and the plant."""

    def __init__(
        self,
        settings: Settings,
        geometry: DriveGeometry,
        jog_limits: MotionParams,
        on_rows: RowsCallback,
        on_finish: FinishCallback,
    ) -> None:
        self._core = LoopCore(settings, geometry, jog_limits, on_rows, on_finish)
        self.loop = LoopProxy(self._core)
        # Held while the controller confirms an e-stop, so a clear never reaches it first.
        self._estop_order = threading.Lock()
        self.hardware = self._core.hardware
        self.device = self.hardware.device
        self.scheduling: tuple[str, ...] = ()
        # The commands that mean the same here as in the control process are the proxy's.
        self.snapshot = self.loop.snapshot
        self.driver_status = self.loop.driver_status
        self.camera_frame = self.loop.camera_frame
        self.arm, self.start_run, self.start_jog = self.loop.arm, self.loop.start_run, self.loop.start_jog
        self.jog, self.jog_release, self.abort = self.loop.jog, self.loop.jog_release, self.loop.abort
        self.set_geometry = self.loop.set_geometry
        self.period_errors_s, self.jog_write_times_s = self.loop.period_errors_s, self.loop.jog_write_times_s

    def start(self) -> None:
        self._core.loop.start()

    def stop(self) -> None:
        self._core.close()

    def estop(self) -> None:
        """Latch the e-stop and zero the duty now; the controller's ESTOP command (which waits
        for its ACK and retries on a bad link) is confirmed on a thread of its own, as in the
        control process, so this never waits on the link."""
        self._core.loop.latch_estop()
        confirm_estop(
            self._core.loop,
            self._estop_order,
            lambda exc: _log.error("e-stop: the controller did not confirm ESTOP: %s", exc),
        )

    def clear_estop(self) -> None:
        with self._estop_order:  # never before the ESTOP it clears
            self.loop.clear_estop()
