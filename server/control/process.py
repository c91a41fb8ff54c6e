"""The control loop in a child process: :class:`ProcessHost` (server side) and the child's
entry point. Commands go down a pipe; status snapshots (50 Hz), recorded sample rows, camera
previews (2 Hz) and end-of-run metrics come back. If the server dies the child sees the pipe
close, stops the robot (zero duty, disarm) and exits.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
import numpy.typing as npt
from omniball.drivers.motor_driver import DriverStatus, LinkState
from omniball.drivers.realtime import raise_priority
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.planner.state import Twist2D
from omniball.server.control.commands import Commands
from omniball.server.control.hosts import ControlHostError, FinishCallback, LoopCore, RowsCallback, ThreadHost
from omniball.server.control.loop import EndStatus, LoopBusy, LoopMode, LoopSnapshot
from omniball.server.errors import StartupError
from omniball.server.settings import Settings
from omniball.server.startup_errors import startup_error

_MUTATING = frozenset({"arm", "start_run", "start_jog", "abort", "estop", "clear_estop", "set_geometry"})
_FRAME_EVERY = 25  # camera preview to the parent every 25 pumps = 2 Hz
_ROW_FLUSH_S = 0.02  # rows and status to the parent at 50 Hz
#: ProcessHost.estop returns within this (s); the child answers once the stop is latched.
ESTOP_ANSWER_S = 0.05
#: With no answer by then (s), the child is stopped: it cannot be trusted to hold zero.
ESTOP_CONFIRM_S = 1.0
_log = logging.getLogger("omniball.control")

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
    scheduling = [f"omniball control process (pid {os.getpid()}): {raise_priority()}"]
    try:
        core = LoopCore(settings, geometry, jog_limits, on_rows, on_finish)
    except Exception as exc:
        # A bad --truth, --device or camera is the user's: its one line crosses as text.
        user = startup_error(exc, settings)
        send(("failed", f"{type(exc).__name__}: {exc}" if user is exc else str(user), user is not exc))
        return
    core.loop.start()
    if core.hardware.sim is not None:
        scheduling.append(core.hardware.sim.scheduling)
    send(("ready", core.hardware.device, tuple(scheduling)))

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
    # This thread only receives; commands run on a worker, the e-stop at once (control_commands).
    commands = Commands(core, send)
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break  # the parent is gone: stop the robot and exit
            call_id, name, args = msg
            if name == "stop":
                break
            commands.handle(call_id, name, args)
    finally:
        commands.close()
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
        self._halted = False  # stopped by an e-stop it could not confirm
        self._status_n = 0  # status messages received
        self._estop_order = threading.Lock()  # ThreadHost.clear_estop's; the child orders its own
        self._frame: npt.NDArray[np.uint8] | None = None
        self._books = ThreadPoolExecutor(max_workers=1, thread_name_prefix="omniball-books")
        self._proc.start()
        child.close()
        if not self._conn.poll(start_timeout_s):
            self._proc.kill()
            raise ControlHostError("the control process did not start")
        first = self._conn.recv()
        if first[0] == "failed":
            self._proc.join(timeout=5)
            raise StartupError(first[1]) if len(first) > 2 and first[2] else ControlHostError(first[1])
        self.device = str(first[1])
        #: One line per process on the scheduling it got (the console prints them at start).
        self.scheduling: tuple[str, ...] = tuple(first[2]) if len(first) > 2 else ()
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
        self._books.shutdown(wait=True)

    def _read(self) -> None:
        """The control-receive thread. Nothing a message leads to may stop it: it carries the
        status and the answers to commands, the e-stop's included."""
        try:
            while True:
                try:
                    msg = self._conn.recv()
                except (EOFError, OSError):
                    break
                except Exception as exc:  # one message that does not unpickle: skip it
                    _log.error("control rx: unreadable message: %s", exc)
                    continue
                if msg[0] == "stopped":
                    break
                try:
                    self._dispatch(msg)
                except Exception:
                    _log.exception("control rx: handling %r failed; going on", msg[0])
        finally:
            with self._lock:
                self._dead = self._dead or "the control process exited"
                waiters = list(self._pending.values())
                self._pending.clear()
            for ev, box in waiters:
                box.append(("err", 0, "error", self._dead))
                ev.set()

    def _dispatch(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "status":
            with self._lock:
                self._snapshot, self._status = msg[1], msg[2]
                self._status_n += 1
        elif kind == "frame":
            with self._lock:
                self._frame = msg[1]
        elif kind == "rows":
            self._on_rows(msg[1], msg[2])  # queues for the sample writer; no I/O here
        elif kind == "finished":
            # Database work (it can wait seconds on a locked file) runs on the bookkeeping
            # thread, so status and command answers keep flowing meanwhile.
            self._books.submit(self._finish, msg[1], EndStatus(msg[2]), msg[3], msg[4])
        elif kind in ("ok", "err"):
            with self._lock:
                waiter = self._pending.pop(msg[1], None)
            if waiter is not None:
                waiter[1].append(msg)
                waiter[0].set()

    def _finish(self, run_id: int, status: EndStatus, metrics: dict[str, float], reason: str | None) -> None:
        try:
            self._on_finish(run_id, status, metrics, reason)
        except Exception:
            _log.exception("bookkeeping of the end of run %d failed", run_id)

    def _send(
        self, name: str, args: tuple[Any, ...], lock_timeout_s: float = -1
    ) -> tuple[threading.Event, list[Any]]:
        """Send one command; returns the event set when its answer is in the box."""
        ev = threading.Event()
        box: list[Any] = []
        with self._lock:
            if self._dead:
                raise ControlHostError(self._dead)
            self._next_id += 1
            call_id = self._next_id
            self._pending[call_id] = (ev, box)
        try:
            if not self._send_lock.acquire(timeout=lock_timeout_s):
                raise OSError("the pipe to the control process is blocked")
            try:
                self._conn.send((call_id, name, args))
            finally:
                self._send_lock.release()
        except (OSError, ValueError) as exc:
            with self._lock:
                self._pending.pop(call_id, None)
            raise ControlHostError(f"cannot reach the control process: {exc}") from None
        return ev, box

    def _call(self, name: str, *args: Any) -> Any:
        ev, box = self._send(name, args)
        if not ev.wait(10.0):
            raise ControlHostError(f"the control process did not answer {name!r}")
        reply = box[0]
        if reply[0] == "ok":
            if name in _MUTATING:
                self._refresh()
            return reply[2]
        if reply[2] == "busy":
            raise LoopBusy(reply[3])
        raise ControlHostError(reply[3])

    def _refresh(self) -> None:
        # Refresh the cached status now, so a reader right after a command sees it.
        snap, st = self._call("snapshot"), self._call("driver_status")
        with self._lock:
            self._snapshot, self._status = snap, st

    def estop(self) -> None:
        """E-stop, answered within ESTOP_ANSWER_S whatever else has failed. The child latches it
        and zeroes the duty before it answers, ahead of any command in progress, and has the
        controller confirm the ESTOP after. If the child cannot confirm (this side's reader or
        the child is dead, or no answer within ESTOP_CONFIRM_S) the child is stopped: a clean
        exit zeroes and disarms, and if it is hung the firmware watchdog zeroes the motors."""
        with self._lock:
            status_n = self._status_n
        try:
            ev, box = self._send("estop", (), lock_timeout_s=ESTOP_ANSWER_S / 2)
        except ControlHostError as exc:
            self._stop_child(f"e-stop: {exc}")
            return
        if not ev.wait(ESTOP_ANSWER_S):
            confirm = threading.Thread(target=self._confirm_estop, args=(ev, box, status_n), daemon=True)
            confirm.start()
            return
        if box[0][0] != "ok":
            self._stop_child(f"e-stop failed in the control process: {box[0][3]}")
            return
        with self._lock:  # seen by status at once, before the child's next status message
            if self._snapshot is not None:
                self._snapshot = dataclasses.replace(
                    self._snapshot, estopped=True, duty=(0.0,) * len(self._snapshot.duty)
                )

    def _confirm_estop(self, ev: threading.Event, box: list[Any], status_n: int) -> None:
        # Confirmed by the answer, or by a status from the child that shows the latch (on a
        # loaded host this side's reader may be slow, not the child).
        deadline = time.monotonic() + ESTOP_CONFIRM_S - ESTOP_ANSWER_S
        while time.monotonic() < deadline:
            if ev.wait(0.02):
                if box[0][0] == "ok":
                    return
                break
            with self._lock:
                snap, fresh = self._snapshot, self._status_n > status_n
                if fresh and snap is not None and snap.estopped and self._dead is None:
                    return
        self._stop_child("the control process did not confirm the e-stop")

    def _stop_child(self, reason: str) -> None:
        """Stop the control process in the background; from now on status says it is stopped."""
        _log.error("%s: stopping the control process", reason)
        with self._lock:
            self._dead = self._dead or reason
            self._halted = True

        def halt() -> None:
            if self._send_lock.acquire(timeout=0.2):
                try:
                    self._conn.send((0, "stop", ()))  # a clean exit: zero duty, disarm
                except (OSError, ValueError):
                    pass
                finally:
                    self._send_lock.release()
            self._proc.join(timeout=0.5)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=2.0)  # reap it

        threading.Thread(target=halt, name="omniball-halt", daemon=True).start()

    def snapshot(self) -> LoopSnapshot:
        with self._lock:
            snap, dead, halted = self._snapshot, self._dead, self._halted
        if snap is None:
            snap = self._call("snapshot")
        if dead is not None:
            # Nothing this console commands is moving: say so rather than repeat the last
            # status of a process that is gone.
            snap = dataclasses.replace(
                snap,
                mode=LoopMode.IDLE,
                estopped=snap.estopped or halted,
                run_id=None,
                run_kind=None,
                command=Twist2D(0.0, 0.0, 0.0),
                duty=(0.0,) * len(snap.duty),
                last_fault=dead,
            )
        return snap

    def driver_status(self) -> DriverStatus:
        with self._lock:
            st, dead = self._status, self._dead
        if st is None:
            st = self._call("driver_status")
        if dead is not None:
            st = dataclasses.replace(st, link=LinkState.DISCONNECTED, telemetry=None, last_error=dead)
        return st

    def camera_frame(self) -> npt.NDArray[np.uint8] | None:
        with self._lock:
            return self._frame
