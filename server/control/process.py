"""The control loop in a child process: :class:`ProcessHost`, the server's side. Commands go
down a pipe (``messages.Request``); status snapshots (50 Hz), recorded sample rows, camera
previews (2 Hz) and end-of-run metrics come back. The child is ``omniball.server.control.child``.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar, cast

import numpy as np
import numpy.typing as npt
from omniball.drivers.motor_driver import DriverStatus, LinkState
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.planner.state import Twist2D
from omniball.server.control.child import child_main
from omniball.server.control.commands import MUTATING, Call, Estop, GetDriverStatus, GetSnapshot
from omniball.server.control.core import ControlHostError, FinishCallback, RowsCallback
from omniball.server.control.hosts import LoopProxy
from omniball.server.control.messages import (
    Answer,
    Finished,
    Frame,
    Ready,
    Refused,
    Request,
    Rows,
    Shutdown,
    StartFailed,
    Status,
    Stopped,
)
from omniball.server.control.status import LoopBusy, LoopMode, LoopSnapshot
from omniball.server.errors import StartupError
from omniball.server.settings import Settings

T = TypeVar("T")
#: ProcessHost.estop returns within this (s); the child answers once the stop is latched.
ESTOP_ANSWER_S = 0.05
#: With no answer by then (s), the child is stopped: it cannot be trusted to hold zero.
ESTOP_CONFIRM_S = 1.0
_ANSWER_S = 10.0  # any other command
_log = logging.getLogger("omniball.control")
_Box = tuple[threading.Event, list[Answer | Refused]]


@dataclasses.dataclass(frozen=True, slots=True)
class _View:
    """The newest status from the child; ``dead``: why this side no longer trusts it."""

    snapshot: LoopSnapshot | None
    status: DriverStatus | None
    status_n: int  # status messages received
    frame: npt.NDArray[np.uint8] | None
    dead: str | None


class _Pipe:
    """The server's end of the pipe, a ``Channel``: sends requests, and on its receive thread
    matches answers to them, keeps the newest status and hands rows and run ends on."""

    def __init__(self, conn: Any, on_rows: RowsCallback, on_finish: FinishCallback) -> None:
        self._conn = conn
        self._on_rows, self._on_finish = on_rows, on_finish
        self.send_lock = threading.Lock()
        self._lock = threading.Lock()
        self._pending: dict[int, _Box] = {}
        self._next_id = 0
        self._view = _View(None, None, 0, None, None)
        self._books = ThreadPoolExecutor(max_workers=1, thread_name_prefix="omniball-books")
        self._reader = threading.Thread(target=self._read, name="omniball-control-rx", daemon=True)
        self._reader.start()

    def view(self) -> _View:
        with self._lock:
            return self._view

    def update(self, change: Callable[[_View], _View]) -> None:
        with self._lock:
            self._view = change(self._view)

    def mark_dead(self, reason: str) -> None:
        self.update(lambda v: v if v.dead else dataclasses.replace(v, dead=reason))

    def send(self, command: Call[object], lock_timeout_s: float = -1) -> _Box:
        """Send one command; returns the event set when its answer is in the box."""
        ev = threading.Event()
        box: list[Answer | Refused] = []
        with self._lock:
            if self._view.dead:
                raise ControlHostError(self._view.dead)
            self._next_id += 1
            call_id = self._next_id
            self._pending[call_id] = (ev, box)
        try:
            if not self.send_lock.acquire(timeout=lock_timeout_s):
                raise OSError("the pipe to the control process is blocked")
            try:
                self._conn.send(Request(call_id, command))
            finally:
                self.send_lock.release()
        except (OSError, ValueError) as exc:
            with self._lock:
                self._pending.pop(call_id, None)
            raise ControlHostError(f"cannot reach the control process: {exc}") from None
        return ev, box

    def call(self, command: Call[T]) -> T:
        ev, box = self.send(command)
        if not ev.wait(_ANSWER_S):
            raise ControlHostError(f"the control process did not answer {type(command).__name__}")
        reply = box[0]
        if isinstance(reply, Refused):
            raise LoopBusy(reply.message) if reply.busy else ControlHostError(reply.message)
        if isinstance(command, MUTATING):
            self.refresh()
        return cast(T, reply.value)

    def refresh(self) -> None:
        """Refresh the cached status now, so a reader right after a command sees it."""
        snap, st = self.call(GetSnapshot()), self.call(GetDriverStatus())
        self.update(lambda v: dataclasses.replace(v, snapshot=snap, status=st))

    def shutdown(self, timeout_s: float | None = None) -> bool:
        """Ask the child to stop (a clean exit: zero duty, disarm); False if the pipe was busy."""
        if not self.send_lock.acquire(timeout=-1 if timeout_s is None else timeout_s):
            return False
        try:
            self._conn.send(Shutdown())
        except (OSError, ValueError):
            pass
        finally:
            self.send_lock.release()
        return True

    def close(self) -> None:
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
                if isinstance(msg, Stopped):
                    break
                try:
                    self._dispatch(msg)
                except Exception:
                    _log.exception("control rx: handling %s failed; going on", type(msg).__name__)
        finally:
            self.mark_dead("the control process exited")
            with self._lock:
                waiters = list(self._pending.values())
                self._pending.clear()
                dead = self._view.dead or ""
            for ev, box in waiters:
                box.append(Refused(0, False, dead))
                ev.set()

    def _dispatch(self, msg: object) -> None:
        match msg:
            case Status(snapshot, driver):
                self.update(
                    lambda v: dataclasses.replace(
                        v, snapshot=snapshot, status=driver, status_n=v.status_n + 1
                    )
                )
            case Frame(rgb):
                self.update(lambda v: dataclasses.replace(v, frame=rgb))
            case Rows(run_id, block):
                self._on_rows(run_id, block)  # queues for the sample writer; no I/O here
            case Finished():
                # Database work (it can wait seconds on a locked file) runs on the bookkeeping
                # thread, so status and command answers keep flowing meanwhile.
                self._books.submit(self._finish, msg)
            case Answer() | Refused():
                with self._lock:
                    waiter = self._pending.pop(msg.call_id, None)
                if waiter is not None:
                    waiter[1].append(msg)
                    waiter[0].set()

    def _finish(self, msg: Finished) -> None:
        try:
            self._on_finish(msg.run_id, msg.status, msg.metrics, msg.reason)
        except Exception:
            _log.exception("bookkeeping of the end of run %d failed", msg.run_id)


class ProcessHost:
    """The control loop in a child process; commands go over a pipe, status comes back at 50 Hz."""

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
        conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=child_main,
            args=(child, settings, geometry, jog_limits),
            name="omniball-control",
            daemon=True,
        )
        self._halted = False  # stopped by an e-stop it could not confirm
        self._proc.start()
        child.close()
        if not conn.poll(start_timeout_s):
            self._proc.kill()
            raise ControlHostError("the control process did not start")
        match conn.recv():
            case StartFailed(message, user_error):
                self._proc.join(timeout=5)
                raise StartupError(message) if user_error else ControlHostError(message)
            case Ready(device, scheduling):
                self.device = device
                #: One line per process on the scheduling it got (the console prints them at start).
                self.scheduling: tuple[str, ...] = scheduling
            case other:
                self._proc.kill()
                raise ControlHostError(f"the control process sent {type(other).__name__} first")
        self._pipe = _Pipe(conn, on_rows, on_finish)
        self.loop = LoopProxy(self._pipe)
        # The commands that mean the same here as in thread mode are the proxy's.
        self.arm, self.start_run, self.start_jog = self.loop.arm, self.loop.start_run, self.loop.start_jog
        self.jog, self.jog_release, self.abort = self.loop.jog, self.loop.jog_release, self.loop.abort
        self.set_geometry, self.clear_estop = self.loop.set_geometry, self.loop.clear_estop
        self.period_errors_s, self.jog_write_times_s = self.loop.period_errors_s, self.loop.jog_write_times_s
        # Block until the first status arrives so status() always has data.
        self._pipe.refresh()

    def start(self) -> None:
        return None  # the child started its loop already

    def stop(self) -> None:
        self._pipe.shutdown()
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
        self._pipe.close()

    def estop(self) -> None:
        """E-stop, answered within ESTOP_ANSWER_S whatever else has failed. The child latches it
        and zeroes the duty before it answers, ahead of any command in progress, and has the
        controller confirm the ESTOP after. If the child cannot confirm (this side's reader or
        the child is dead, or no answer within ESTOP_CONFIRM_S) the child is stopped: a clean
        exit zeroes and disarms, and if it is hung the firmware watchdog zeroes the motors."""
        status_n = self._pipe.view().status_n
        try:
            ev, box = self._pipe.send(Estop(), lock_timeout_s=ESTOP_ANSWER_S / 2)
        except ControlHostError as exc:
            self._stop_child(f"e-stop: {exc}")
            return
        if not ev.wait(ESTOP_ANSWER_S):
            confirm = threading.Thread(target=self._confirm_estop, args=(ev, box, status_n), daemon=True)
            confirm.start()
            return
        if isinstance(reply := box[0], Refused):
            self._stop_child(f"e-stop failed in the control process: {reply.message}")
            return

        def latched(v: _View) -> _View:  # seen by status at once, before the child's next status
            if v.snapshot is None:
                return v
            snap = dataclasses.replace(v.snapshot, estopped=True, duty=(0.0,) * len(v.snapshot.duty))
            return dataclasses.replace(v, snapshot=snap)

        self._pipe.update(latched)

    def _confirm_estop(self, ev: threading.Event, box: list[Answer | Refused], status_n: int) -> None:
        # Confirmed by the answer, or by a status from the child that shows the latch (on a
        # loaded host this side's reader may be slow, not the child).
        deadline = time.monotonic() + ESTOP_CONFIRM_S - ESTOP_ANSWER_S
        while time.monotonic() < deadline:
            if ev.wait(0.02):
                if isinstance(box[0], Answer):
                    return
                break
            v = self._pipe.view()
            if v.status_n > status_n and v.snapshot is not None and v.snapshot.estopped and v.dead is None:
                return
        self._stop_child("the control process did not confirm the e-stop")

    def _stop_child(self, reason: str) -> None:
        """Stop the control process in the background; from now on status says it is stopped."""
        _log.error("%s: stopping the control process", reason)
        self._halted = True
        self._pipe.mark_dead(reason)

        def halt() -> None:
            self._pipe.shutdown(timeout_s=0.2)
            self._proc.join(timeout=0.5)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=2.0)  # reap it

        threading.Thread(target=halt, name="omniball-halt", daemon=True).start()

    def snapshot(self) -> LoopSnapshot:
        v = self._pipe.view()
        snap = v.snapshot if v.snapshot is not None else self.loop.snapshot()
        if v.dead is None:
            return snap
        # Nothing this console commands is moving: say so rather than repeat the last status
        # of a process that is gone.
        return dataclasses.replace(
            snap,
            mode=LoopMode.IDLE,
            estopped=snap.estopped or self._halted,
            run_id=None,
            run_kind=None,
            command=Twist2D(0.0, 0.0, 0.0),
            duty=(0.0,) * len(snap.duty),
            last_fault=v.dead,
        )

    def driver_status(self) -> DriverStatus:
        v = self._pipe.view()
        st = v.status if v.status is not None else self.loop.driver_status()
        if v.dead is not None:
            st = dataclasses.replace(st, link=LinkState.DISCONNECTED, telemetry=None, last_error=v.dead)
        return st

    def camera_frame(self) -> npt.NDArray[np.uint8] | None:
        return self._pipe.view().frame
