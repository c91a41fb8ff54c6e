"""The control process's command handling (the child side of ``omniball.server.control.process``).

The child's main thread only receives: every command but the e-stop goes to one worker thread
and runs in order; the e-stop is served at once on the receiving thread, ahead of whatever
command is in progress (an ARM retrying on a bad link, say).
"""

from __future__ import annotations

import queue
import sys
import threading
from collections.abc import Callable
from typing import Any

from omniball.server.control.hosts import LoopCore
from omniball.server.control.loop import LoopBusy

Command = tuple[int, str, tuple[Any, ...]]
Send = Callable[[tuple[Any, ...]], None]


class Commands:
    """Serves the commands that reach the child: ``handle`` each one, ``close`` at the end."""

    def __init__(self, core: LoopCore, send: Send) -> None:
        self._core, self._send = core, send
        self._queue: queue.SimpleQueue[Command | None] = queue.SimpleQueue()
        # Held while a command runs and while the controller confirms an e-stop, so a command
        # sent after the e-stop (a clear, say) never reaches the controller before its ESTOP.
        self._order = threading.Lock()
        self._worker = threading.Thread(target=self._serve, name="omniball-commands", daemon=True)
        self._worker.start()

    def handle(self, call_id: int, name: str, args: tuple[Any, ...]) -> None:
        if name == "estop":
            self._estop_now(call_id)
        else:
            self._queue.put((call_id, name, args))

    def close(self) -> None:
        self._queue.put(None)
        self._worker.join(timeout=2.0)

    def _serve(self) -> None:
        while (command := self._queue.get()) is not None:
            with self._order:
                self._reply(command)

    def _reply(self, command: Command) -> None:
        call_id, name, args = command
        send = self._send
        try:
            send(("ok", call_id, self._core.call(name, args)))
        except LoopBusy as exc:
            send(("err", call_id, "busy", str(exc)))
        except Exception as exc:
            send(("err", call_id, "error", f"{type(exc).__name__}: {exc}"))

    def _estop_now(self, call_id: int) -> None:
        """Latch the e-stop and zero the duty, answer, then have the controller confirm its
        ESTOP (it may retry on a bad link) before the next command runs."""
        loop = self._core.loop
        try:
            loop.latch_estop()
        except Exception as exc:
            self._send(("err", call_id, "error", f"{type(exc).__name__}: {exc}"))
            return
        self._send(("ok", call_id, None))

        def confirm() -> None:
            with self._order:
                try:
                    loop.estop()
                except Exception as exc:  # the loop holds zero duty regardless
                    print(f"e-stop: the controller did not confirm ESTOP: {exc}", file=sys.stderr, flush=True)

        threading.Thread(target=confirm, name="omniball-estop", daemon=True).start()
