"""Runs a `FirmwareEmulator` in real time behind a Unix stream socket.

The host opens ``unix://<path>`` with pyserial (:mod:`omniball.drivers.urlhandler.protocol_unix`),
through the same :class:`omniball.drivers.serial_link.SerialLink` as a USB-serial device, and the
bytes are the same frames, paced at the same baud rate (:class:`WireFirmware`).

Why a socket and not a pty for the console's simulated robot: Linux hands pty bytes (like a
USB-serial adapter's) from writer to reader through a kernel worker at normal priority, and
a read waits for it. On a CPU-saturated 2-core host that worker waited 60-400 ms, so the
real-time control loop and the emulator stalled together and the firmware watchdog tripped,
while a socket pair's round trip stayed under 4 ms (docs/architecture.md, "Real time").

One host at a time: a second connection waits, unanswered, until the first closes. The
socket lives in a directory only this user can enter. `unplug()` closes the listener and the
connection (the host's next read fails, like a USB unplug); `replug()` listens again on the
same path and power-cycles the emulator. Output while no host is connected is dropped, as a
UART with nothing attached would drop it.
"""

from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path
from typing import Unpack

from omniball.drivers.sim.wire_link import WireEmulator, WireFirmware, WireOptions

_BACKLOG = 2


class SocketFirmware(WireFirmware):
    """A firmware emulator served on the Unix socket ``socket_path``; see :class:`WireFirmware`
    for the pacing options (``baudrate``, ``tx_fifo_bytes``, ``poll_interval_s``, ``on_step``)."""

    def __init__(
        self, emulator: WireEmulator, *, socket_path: str | Path, **wire: Unpack[WireOptions]
    ) -> None:
        super().__init__(emulator, **wire)
        self.socket_path = Path(socket_path)
        if len(os.fsencode(self.socket_path)) > 100:  # sun_path holds 108 bytes on Linux
            raise ValueError(f"socket_path={str(self.socket_path)!r}: longer than 100 bytes")
        self._listener: socket.socket | None = None
        self._conn: socket.socket | None = None

    @property
    def device_path(self) -> str:
        """The pyserial URL the host opens."""
        return f"unix://{self.socket_path}"

    @property
    def plugged(self) -> bool:
        return self._listener is not None

    @property
    def connected(self) -> bool:
        """A host has the port open."""
        return self._conn is not None

    # --- the host end --------------------------------------------------------------------
    def _plug(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.socket_path.unlink()
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(str(self.socket_path))
            listener.listen(_BACKLOG)
            listener.setblocking(False)
        except OSError:
            listener.close()
            raise
        self._listener = listener
        self._clear_wire()

    def _unplug(self) -> None:
        self._drop_host()
        listener, self._listener = self._listener, None
        if listener is not None:
            listener.close()
            with contextlib.suppress(FileNotFoundError):
                self.socket_path.unlink()
        self._clear_wire()

    def _drop_host(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.close()

    def _host_fd(self) -> int | None:
        if self._conn is not None:
            return self._conn.fileno()
        return None if self._listener is None else self._listener.fileno()

    def _host_read(self) -> bytes:
        if self._conn is None:
            self._accept()
            return b""
        try:
            data = self._conn.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:  # the host closed the port: wait for the next open
            self._drop_host()
            self._clear_wire()
        return data

    def _accept(self) -> None:
        if self._listener is None:
            return
        try:
            conn, _ = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        conn.setblocking(False)
        self._conn = conn

    def _host_write(self, data: bytes) -> int:
        conn = self._conn
        if conn is None:
            return 0
        try:
            return conn.send(data)
        except (BlockingIOError, InterruptedError):
            return 0  # the host is not reading: dropped, as a UART would drop them
        except OSError:
            self._drop_host()
            return 0
