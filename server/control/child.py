"""The control process itself (the child side of ``omniball.server.control.process``).

Its main thread only receives: every command but the e-stop goes to one worker thread and
runs in order; the e-stop is served at once on the receiving thread, ahead of whatever command
is in progress (an ARM retrying on a bad link, say). A pump thread sends recorded rows and the
status at 50 Hz and a camera preview at 2 Hz. If the server dies the pipe closes: the child
stops the robot (zero duty, disarm) and exits.
"""

from __future__ import annotations

import os
import queue
import signal
import sys
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
from omniball.drivers.realtime import raise_priority
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.server.control import messages
from omniball.server.control.commands import Estop
from omniball.server.control.core import LoopCore, confirm_estop
from omniball.server.control.status import EndStatus, LoopBusy
from omniball.server.settings import Settings
from omniball.server.startup_errors import startup_error

_FRAME_EVERY = 25  # camera preview to the parent every 25 pumps = 2 Hz
_ROW_FLUSH_S = 0.02  # rows and status to the parent at 50 Hz
_PIPE_GONE = (OSError, EOFError, BrokenPipeError)
#: Python's GIL switch interval in this process (s; default 5 ms): the loop thread, woken at
#: its deadline, waits at most this long for a busy thread (the serial reader, the pump).
_SWITCH_INTERVAL_S = 0.001


class _Outbox:
    """The child's end of the pipe: one sender at a time; rows buffered between flushes."""

    def __init__(self, conn: Any) -> None:
        self._conn = conn
        self._send_lock = threading.Lock()
        self._rows: dict[int, list[npt.NDArray[np.float64]]] = {}
        self._rows_lock = threading.Lock()

    def send(self, msg: messages.ToServer) -> None:
        with self._send_lock:
            self._conn.send(msg)

    def on_rows(self, run_id: int, row: npt.NDArray[np.float64]) -> None:
        with self._rows_lock:
            self._rows.setdefault(run_id, []).append(row)

    def flush_rows(self) -> None:
        with self._rows_lock:
            batch = {k: np.vstack(v) for k, v in self._rows.items() if v}
            self._rows.clear()
        for run_id, block in batch.items():
            self.send(messages.Rows(run_id, block))

    def on_finish(
        self, run_id: int, status: EndStatus, metrics: dict[str, float], reason: str | None
    ) -> None:
        self.flush_rows()  # every row reaches the parent before the run is closed
        self.send(messages.Finished(run_id, status, metrics, reason))


class _Commands:
    """Serves the requests that reach the child: ``handle`` each one, ``close`` at the end."""

    def __init__(self, core: LoopCore, send: Callable[[messages.ToServer], None]) -> None:
        self._core, self._send = core, send
        self._queue: queue.SimpleQueue[messages.Request | None] = queue.SimpleQueue()
        # Held while a command runs and while the controller confirms an e-stop, so a command
        # sent after the e-stop (a clear, say) never reaches the controller before its ESTOP.
        self._order = threading.Lock()
        self._worker = threading.Thread(target=self._serve, name="omniball-commands", daemon=True)
        self._worker.start()

    def handle(self, request: messages.Request) -> None:
        match request.command:
            case Estop():
                self._estop_now(request.call_id)
            case _:
                self._queue.put(request)

    def close(self) -> None:
        self._queue.put(None)
        self._worker.join(timeout=2.0)

    def _serve(self) -> None:
        while (request := self._queue.get()) is not None:
            with self._order:
                self._reply(request)

    def _reply(self, request: messages.Request) -> None:
        call_id, send = request.call_id, self._send
        try:
            send(messages.Answer(call_id, self._core.call(request.command)))
        except LoopBusy as exc:
            send(messages.Refused(call_id, True, str(exc)))
        except Exception as exc:
            send(messages.Refused(call_id, False, f"{type(exc).__name__}: {exc}"))

    def _estop_now(self, call_id: int) -> None:
        """Latch the e-stop and zero the duty, answer, then have the controller confirm its
        ESTOP (it may retry on a bad link) before the next command runs."""
        loop = self._core.loop
        try:
            loop.latch_estop()
        except Exception as exc:
            self._send(messages.Refused(call_id, False, f"{type(exc).__name__}: {exc}"))
            return
        self._send(messages.Answer(call_id, None))
        confirm_estop(loop, self._order, _report_unconfirmed)


def _report_unconfirmed(exc: Exception) -> None:
    print(f"e-stop: the controller did not confirm ESTOP: {exc}", file=sys.stderr, flush=True)


def _pump(core: LoopCore, out: _Outbox, done: threading.Event) -> None:
    ticks = 0
    while not done.wait(_ROW_FLUSH_S):
        ticks += 1
        try:
            out.flush_rows()
            out.send(messages.Status(core.loop.snapshot(), core.hardware.driver.status()))
            if ticks % _FRAME_EVERY == 0 and core.camera_layout is not None:
                out.send(messages.Frame(core.camera_frame()))
        except _PIPE_GONE:
            done.set()


def _receive(conn: Any, commands: _Commands) -> None:
    """Hand each request to ``commands`` until told to stop or the parent is gone."""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the parent is gone: stop the robot and exit
        match msg:
            case messages.Shutdown():
                return
            case messages.Request():
                commands.handle(msg)


def child_main(conn: Any, settings: Settings, geometry: DriveGeometry, jog_limits: MotionParams) -> None:
    """Entry point of the control process: serve commands until told to stop or the pipe closes."""
    # Ctrl-C reaches the whole process group; the server stops this process through the pipe
    # (zero duty, disarm), so the child must not die half-way on the same signal.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.setswitchinterval(_SWITCH_INTERVAL_S)
    out = _Outbox(conn)
    # Run ahead of the web server, the page and other work when the CPU is contended, before
    # any thread starts (the loop, the serial reader and the pump inherit the policy).
    scheduling = [f"omniball control process (pid {os.getpid()}): {raise_priority()}"]
    try:
        core = LoopCore(settings, geometry, jog_limits, out.on_rows, out.on_finish, own_process=True)
    except Exception as exc:
        # A bad --truth, --device or camera is the user's: its one line crosses as text.
        user = startup_error(exc, settings)
        text = f"{type(exc).__name__}: {exc}" if user is exc else str(user)
        out.send(messages.StartFailed(text, user is not exc))
        return
    core.loop.start()
    if core.hardware.sim is not None:
        scheduling.append(core.hardware.sim.scheduling)
    out.send(messages.Ready(core.hardware.device, tuple(scheduling)))
    done = threading.Event()
    threading.Thread(target=_pump, args=(core, out, done), name="omniball-pump", daemon=True).start()
    commands = _Commands(core, out.send)
    try:
        _receive(conn, commands)
    finally:
        commands.close()
        done.set()
        core.close()
        try:
            out.flush_rows()
            out.send(messages.Stopped())
        except _PIPE_GONE:
            pass
