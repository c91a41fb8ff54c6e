"""The control loop in a child process: :class:`ProcessHost` (server side) and the child's
entry point. Commands go down a pipe; status snapshots (50 Hz), recorded sample rows, camera
previews (2 Hz) and end-of-run metrics come back. If the server dies the child sees the pipe
close, stops the robot (zero duty, disarm) and exits.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.motor_driver import DriverStatus
from drivers.realtime import raise_priority
from planner.geometry import DriveGeometry
from planner.params import MotionParams
from server.control_host import ControlHostError, FinishCallback, LoopCore, RowsCallback, ThreadHost
from server.control_loop import EndStatus, LoopBusy, LoopSnapshot
from server.settings import Settings

_MUTATING = frozenset({"arm", "start_run", "start_jog", "abort", "estop", "clear_estop", "set_geometry"})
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

    def on_finish(run_id: int, status: EndStatus, metrics: dict[str, float], reason: str | None) -> None:
        flush_rows()  # every row reaches the parent before the run is closed
        send(("finished", run_id, status.value, metrics, reason))

    # Run ahead of the web server, the page and other work when the CPU is contended, before
    # any thread starts (the loop, the serial reader and the pump inherit the policy).
    print(f"omniball control process (pid {os.getpid()}): {raise_priority()}", flush=True)
    try:
        core = LoopCore(settings, geometry, jog_limits, on_rows, on_finish)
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
                if ticks % _FRAME_EVERY == 0 and core.camera_layout is not None:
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
                self._on_finish(msg[1], EndStatus(msg[2]), msg[3], msg[4])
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
