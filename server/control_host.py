"""Where the control loop runs: in a thread of this process, or in a child process.

The loop is real-time work; in the server process the GIL is shared with planning requests,
JSON encoding and the page, which adds tens of milliseconds of jitter under load. So
``omniball serve`` runs the loop, the serial driver (and in simulation the emulator and the
plant) in a child process (:class:`ProcessHost`). :class:`ThreadHost` runs the same code in a
thread, for tests that need to reach the emulator directly.

Both call ``on_rows(run_id, block)`` with recorded sample rows and ``on_finish(run_id,
status, metrics)`` when a run ends, on a thread of their own.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from drivers.motor_driver import DriverStatus
from planner.geometry import DriveGeometry
from planner.params import MotionParams
from planner.plan import Plan
from server.control_loop import ControlLoop, EndStatus, LoopBusy, LoopSnapshot
from server.hardware import Hardware, build_hardware, camera_layout
from server.metrics import RunRecorder
from server.settings import Settings

RowsCallback = Callable[[int, npt.NDArray[np.float64]], None]
FinishCallback = Callable[[int, EndStatus, dict[str, float]], None]


class ControlHostError(Exception):
    """The control host failed (the child process died, or a command raised)."""


class ControlHost(Protocol):
    device: str

    def start(self) -> None: ...
    def stop(self) -> None: ...
    def snapshot(self) -> LoopSnapshot: ...
    def driver_status(self) -> DriverStatus: ...
    def arm(self) -> None: ...
    def start_plan(self, plan: Plan, run_id: int, kind: str) -> None: ...
    def start_jog(self, run_id: int, params: MotionParams) -> None: ...
    def jog(self, vx: float, vy: float, wz: float) -> bool: ...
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


class _Core:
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
        self._layout = camera_layout(settings)
        self.motor_count = geometry.motor_count
        self._on_rows = on_rows

        def finished(run_id: int, status: EndStatus, metrics: dict[str, float], _rec: RunRecorder) -> None:
            on_finish(run_id, status, metrics)

        self.loop = ControlLoop(
            self.hardware.driver,
            self.hardware.pose_source,
            geometry,
            jog_limits,
            finished,
            rate_hz=settings.loop_hz,
        )

    def recorder(self, run_id: int, plan: Plan | None) -> RunRecorder:
        sink = self._on_rows

        def append(row: npt.NDArray[np.float64]) -> None:
            sink(run_id, row)

        return RunRecorder(self.motor_count, append, plan)

    def call(self, name: str, args: tuple[Any, ...]) -> Any:
        loop = self.loop
        if name == "snapshot":
            return loop.snapshot()
        if name == "driver_status":
            return self.hardware.driver.status()
        if name == "arm":
            return arm_driver(self.hardware)
        if name == "start_plan":
            plan, run_id, kind = args
            return loop.start_plan(plan, run_id, self.recorder(run_id, plan), kind=kind)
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
        if self._layout is None:
            return None
        from drivers.camera.capture import CameraPoseSource
        from drivers.camera.preview import preview_rgb

        src = self.hardware.pose_source
        if not isinstance(src, CameraPoseSource):
            return None
        return preview_rgb(src, self._layout)  # type: ignore[arg-type]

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
        self._core = _Core(settings, geometry, jog_limits, on_rows, on_finish)
        self.hardware = self._core.hardware
        self.device = self.hardware.device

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

    def start_plan(self, plan: Plan, run_id: int, kind: str) -> None:
        self._call("start_plan", plan, run_id, kind)

    def start_jog(self, run_id: int, params: MotionParams) -> None:
        self._call("start_jog", run_id, params)

    def jog(self, vx: float, vy: float, wz: float) -> bool:
        return bool(self._call("jog", vx, vy, wz))

    def jog_release(self) -> None:
        self._call("jog_release")

    def abort(self) -> bool:
        return bool(self._call("abort"))

    def estop(self) -> None:
        self._call("estop")

    def clear_estop(self) -> None:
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


# -- the child process -------------------------------------------------------------------------

_MUTATING = frozenset({"arm", "start_plan", "start_jog", "abort", "estop", "clear_estop", "set_geometry"})
_FRAME_EVERY = 25  # camera preview to the parent every 25 pumps = 2 Hz
_ROW_FLUSH_S = 0.02  # rows and status to the parent at 50 Hz


def _child_main(conn: Any, settings: Settings, geometry: DriveGeometry, jog_limits: MotionParams) -> None:
    """Entry point of the control process: serve commands until told to stop or the pipe closes."""
    # Ctrl-C reaches the whole process group; the server stops this process through the pipe
    # (zero duty, disarm), so the child must not die half-way on the same signal.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    send_lock = threading.Lock()
    rows: dict[int, list[npt.NDArray[np.float64]]] = {}
    rows_lock = threading.Lock()
    done = threading.Event()

    def send(msg: tuple[Any, ...]) -> None:
        with send_lock:
            conn.send(msg)

    def on_rows(run_id: int, row: npt.NDArray[np.float64]) -> None:
        with rows_lock:
            rows.setdefault(run_id, []).append(row)

    def flush_rows() -> None:
        with rows_lock:
            batch = {k: np.vstack(v) for k, v in rows.items() if v}
            rows.clear()
        for run_id, block in batch.items():
            send(("rows", run_id, block))

    def on_finish(run_id: int, status: EndStatus, metrics: dict[str, float]) -> None:
        flush_rows()  # every row reaches the parent before the run is closed
        send(("finished", run_id, status.value, metrics))

    try:
        # Run ahead of the web server when the CPU is contended; allowed for root only.
        os.nice(-10)
    except OSError:
        pass
    try:
        core = _Core(settings, geometry, jog_limits, on_rows, on_finish)
    except Exception as exc:
        send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    core.loop.start()
    send(("ready", core.hardware.device))

    def pump() -> None:
        ticks = 0
        while not done.wait(_ROW_FLUSH_S):
            ticks += 1
            try:
                flush_rows()
                send(("status", core.loop.snapshot(), core.hardware.driver.status()))
                if ticks % _FRAME_EVERY == 0 and core._layout is not None:
                    send(("frame", core.camera_frame()))
            except (OSError, EOFError, BrokenPipeError):
                done.set()

    pumper = threading.Thread(target=pump, name="omniball-pump", daemon=True)
    pumper.start()
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break  # the parent is gone: stop the robot and exit
            call_id, name, args = msg
            if name == "stop":
                break
            try:
                send(("ok", call_id, core.call(name, args)))
            except LoopBusy as exc:
                send(("err", call_id, "busy", str(exc)))
            except Exception as exc:
                send(("err", call_id, "error", f"{type(exc).__name__}: {exc}"))
    finally:
        done.set()
        core.close()
        try:
            flush_rows()
            send(("stopped",))
        except (OSError, EOFError, BrokenPipeError):
            pass


class ProcessHost(ThreadHost):
    """The control loop in a child process; commands go over a pipe, status comes back at 20 Hz."""

    def __init__(
        self,
        settings: Settings,
        geometry: DriveGeometry,
        jog_limits: MotionParams,
        on_rows: RowsCallback,
        on_finish: FinishCallback,
        *,
        start_timeout_s: float = 30.0,
    ) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_child_main,
            args=(child, settings, geometry, jog_limits),
            name="omniball-control",
            daemon=True,
        )
        self._on_rows, self._on_finish = on_rows, on_finish
        self._send_lock = threading.Lock()
        self._pending: dict[int, tuple[threading.Event, list[Any]]] = {}
        self._next_id = 0
        self._lock = threading.Lock()
        self._snapshot: LoopSnapshot | None = None
        self._status: DriverStatus | None = None
        self._dead: str | None = None
        self._frame: npt.NDArray[np.uint8] | None = None
        self._proc.start()
        child.close()
        if not self._conn.poll(start_timeout_s):
            self._proc.kill()
            raise ControlHostError("the control process did not start")
        first = self._conn.recv()
        if first[0] == "failed":
            self._proc.join(timeout=5)
            raise ControlHostError(first[1])
        self.device = str(first[1])
        self._reader = threading.Thread(target=self._read, name="omniball-control-rx", daemon=True)
        self._reader.start()
        # Block until the first status arrives so status() always has data.
        self._call("snapshot")
        self._status = self._call("driver_status")

    def start(self) -> None:
        return None  # the child started its loop already

    def stop(self) -> None:
        with self._send_lock:
            try:
                self._conn.send((0, "stop", ()))
            except (OSError, BrokenPipeError):
                pass
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
        self._reader.join(timeout=5)

    def _read(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == "status":
                with self._lock:
                    self._snapshot, self._status = msg[1], msg[2]
            elif kind == "frame":
                with self._lock:
                    self._frame = msg[1]
            elif kind == "rows":
                self._on_rows(msg[1], msg[2])
            elif kind == "finished":
                self._on_finish(msg[1], EndStatus(msg[2]), msg[3])
            elif kind in ("ok", "err"):
                with self._lock:
                    waiter = self._pending.pop(msg[1], None)
                if waiter is not None:
                    waiter[1].append(msg)
                    waiter[0].set()
            elif kind == "stopped":
                break
        with self._lock:
            self._dead = self._dead or "the control process exited"
            waiters = list(self._pending.values())
            self._pending.clear()
        for ev, box in waiters:
            box.append(("err", 0, "error", "the control process exited"))
            ev.set()

    def _call(self, name: str, *args: Any) -> Any:
        ev = threading.Event()
        box: list[Any] = []
        with self._lock:
            if self._dead:
                raise ControlHostError(self._dead)
            self._next_id += 1
            call_id = self._next_id
            self._pending[call_id] = (ev, box)
        with self._send_lock:
            self._conn.send((call_id, name, args))
        if not ev.wait(10.0):
            raise ControlHostError(f"the control process did not answer {name!r}")
        reply = box[0]
        if reply[0] == "ok":
            if name in _MUTATING:
                # Refresh the cached status now, so a reader right after a command sees it.
                snap, st = self._call("snapshot"), self._call("driver_status")
                with self._lock:
                    self._snapshot, self._status = snap, st
            return reply[2]
        if reply[2] == "busy":
            raise LoopBusy(reply[3])
        raise ControlHostError(reply[3])

    def snapshot(self) -> LoopSnapshot:
        with self._lock:
            snap = self._snapshot
        if snap is None:
            snap = self._call("snapshot")
        return snap

    def driver_status(self) -> DriverStatus:
        with self._lock:
            st = self._status
        return st if st is not None else self._call("driver_status")

    def camera_frame(self) -> npt.NDArray[np.uint8] | None:
        with self._lock:
            return self._frame
