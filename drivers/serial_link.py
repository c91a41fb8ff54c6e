"""SerialLink: the port lifecycle under SerialMotorDriver (open + handshake, reader thread,
reconnect with back-off, frame writes, closing), over any pyserial URL or device path.

Threads: a reader thread (sole reader and sole closer of ports), an optional supervisor
thread (reconnects with back-off), and any number of caller threads writing. The link shares
the driver's ``lock`` (guards the link's fields and the driver's state, so that a port change
and the driver's disarm happen atomically) and ``write_lock`` (one frame on the wire at a
time). Lock order is ``write_lock`` then ``lock``; never the other way round. Neither lock is
reentrant: code holding ``write_lock`` calls :meth:`SerialLink.write_locked`, never
:meth:`SerialLink.write`, and nothing on the write path closes a port (closing takes
``write_lock``).
"""

from __future__ import annotations

import io
import select
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass
from typing import Protocol

import serial
from omniball.drivers.errors import DriverError, LinkError
from omniball.drivers.motor_driver import LinkState
from omniball.drivers.protocol import FrameReader, Message
from omniball.drivers.urlhandler import register as register_url_handlers

register_url_handlers()  # unix:// (the simulated controller's socket) beside pyserial's own URLs

BACKOFF_MIN_S = 0.05
BACKOFF_MAX_S = 1.0
POLL_S = 0.02  # reader wake-up period: bounds close() latency and unplug detection


class _Port(Protocol):
    in_waiting: int

    def read(self, size: int) -> bytes: ...
    def write(self, data: bytes) -> int | None: ...
    def close(self) -> None: ...
    def fileno(self) -> int: ...


def _fileno(port: _Port) -> int | None:
    try:
        return port.fileno()
    except (OSError, io.UnsupportedOperation, AttributeError):
        return None  # loop://, socket:// ... : poll in_waiting instead


@dataclass(frozen=True, slots=True)
class LinkHooks:
    """The driver's side of the link. The ``*_locked`` hooks run with ``lock`` held and must
    take neither lock (``lock`` is not reentrant; ``write_lock`` would invert the lock order)."""

    #: A new port is in place: forget per-connection state (arming, echo tracking).
    attached_locked: Callable[[], None]
    #: The port is gone (the reason is given); returns what to run once ``lock`` is released.
    detached_locked: Callable[[str], Callable[[], None]]
    #: Runs on each new port without locks held; raising DriverError drops the port.
    handshake: Callable[[], None]
    #: Messages the reader thread decoded, with their receive time (s, on the driver's clock).
    received: Callable[[list[Message], float], None]


class SerialLink:
    """One serial port at a time, reopened with back-off when ``reconnect`` is set.

    The public fields are guarded by ``lock``: ``state``, ``connected_t`` (clock time of the
    last port change to open, s), ``last_error``, ``frames`` (the reader's FrameReader, reset
    on every port change), ``frames_sent`` and ``reconnects``.
    """

    def __init__(
        self,
        url: str,
        *,
        baudrate: int,
        write_timeout_s: float,
        reconnect: bool,
        clock: Callable[[], float],
        lock: threading.Lock,
        write_lock: threading.Lock,
        hooks: LinkHooks,
    ) -> None:
        self.url = url
        self._baudrate = baudrate
        self._write_timeout_s = write_timeout_s
        self._reconnect = reconnect
        self._clock = clock
        self._lock = lock
        self._cond = threading.Condition(lock)
        self._write_lock = write_lock
        self._hooks = hooks
        self._closing = threading.Event()
        self._lost = threading.Event()
        self._running = False
        self._threads: list[threading.Thread] = []
        self._port: _Port | None = None
        self._to_close: list[_Port] = []
        self.state = LinkState.DISCONNECTED
        self.connected_t = 0.0
        self.last_error: str | None = None
        self.frames = FrameReader()
        self.frames_sent = 0
        self.reconnects = 0

    @property
    def has_port(self) -> bool:
        """A port is open (read without the lock: a hint, as it may change at once)."""
        return self._port is not None

    def open(self) -> None:
        """Start the reader, open the port and handshake, then (with reconnect) the supervisor.

        Does nothing while a port is open or the supervisor is reconnecting. On failure shuts
        down and raises DriverError (LinkError or HandshakeError)."""
        if self._port is not None or (self._running and self._reconnect):
            return
        self._closing.clear()
        self._start_thread(self._reader_loop, "serial-reader")
        try:
            self._open_and_handshake()
        except DriverError:
            self.shutdown()
            raise
        self._running = True
        if self._reconnect:
            self._start_thread(self._supervise, "serial-reconnect")

    def shutdown(self) -> None:
        """Detach the port, stop the threads (2 s join timeout each) and close every port."""
        self._running = False
        self._closing.set()
        self._lost.set()
        with self._lock:
            if self._port is not None:
                self._to_close.append(self._port)
                self._port = None
            self.state = LinkState.DISCONNECTED
            self._cond.notify_all()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._close_detached()

    def write(self, data: bytes) -> None:
        """Write one frame under ``write_lock`` (which the caller must not hold). Raises LinkError."""
        with self._write_lock:
            self.write_locked(data)

    def write_locked(self, data: bytes) -> None:
        """Write one frame; the caller holds ``write_lock``. Raises LinkError."""
        port = self._port
        if port is None:
            raise LinkError(f"not connected to {self.url}")
        try:
            port.write(data)
        except serial.SerialTimeoutException as exc:
            # Not a disconnect: pyserial raises this after a complete write too, when the
            # thread was descheduled past write_timeout. Treat the frame as maybe lost.
            with self._lock:
                self.last_error = f"write timeout on {self.url}: {exc}"
            return
        except (serial.SerialException, OSError) as exc:
            self._link_lost(port, f"write failed: {exc}")
            raise LinkError(f"write to {self.url} failed: {exc}") from exc
        with self._lock:
            self.frames_sent += 1

    # ------------------------------------------------------------ connection lifecycle
    def _start_thread(self, target: Callable[[], None], name: str) -> None:
        self._threads = [t for t in self._threads if t.is_alive()]
        if any(t.name == name for t in self._threads):
            return
        thread = threading.Thread(target=target, name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    def _open_and_handshake(self) -> None:
        with self._lock:
            self.state = LinkState.CONNECTING
        try:
            port: _Port = serial.serial_for_url(
                self.url, baudrate=self._baudrate, timeout=0, write_timeout=self._write_timeout_s
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            with self._lock:
                self.state = LinkState.DISCONNECTED
                self.last_error = f"cannot open {self.url}: {exc}"
            raise LinkError(f"cannot open {self.url}: {exc}") from exc
        with self._lock:
            if self._closing.is_set():  # close() ran while we were opening
                self._to_close.append(port)
                raise LinkError("driver closed during connect")
            self._port = port
            self.connected_t = self._clock()
            self.frames.foreign_version = None
            self._hooks.attached_locked()
            self._cond.notify_all()
        try:
            self._hooks.handshake()
        except DriverError as exc:
            self._link_lost(port, str(exc))
            raise
        with self._lock:
            if self._port is port:
                self.state = LinkState.CONNECTED

    def _link_lost(self, port: _Port, why: str) -> None:
        # Detaches only: closing takes write_lock, which the write path may hold.
        with self._lock:
            if self._port is not port:
                return
            self._port = None
            self._to_close.append(port)
            self.state = LinkState.DISCONNECTED
            self.last_error = why
            after = self._hooks.detached_locked(why)
            self._cond.notify_all()
        after()
        self._lost.set()

    def _supervise(self) -> None:
        delay = BACKOFF_MIN_S
        while not self._closing.is_set():
            with self._lock:
                up = self._port is not None
            if up:  # _lost only wakes us early; the port check is authoritative
                delay = BACKOFF_MIN_S
                self._lost.wait(POLL_S * 5)
                self._lost.clear()
                continue
            if self._closing.wait(delay):
                return
            try:
                self._open_and_handshake()
            except DriverError:
                delay = min(delay * 2, BACKOFF_MAX_S)
                continue
            with self._lock:
                self.reconnects += 1

    def _close_detached(self) -> None:
        with self._lock:
            ports, self._to_close = self._to_close, []
        for port in ports:
            with self._write_lock, suppress(serial.SerialException, OSError):
                port.close()

    # ------------------------------------------------------------ reader thread
    def _reader_loop(self) -> None:
        port: _Port | None = None
        fd: int | None = None
        while not self._closing.is_set():
            with self._lock:
                if self._port is not port:
                    port = self._port
                    fd = None if port is None else _fileno(port)
                    self.frames.reset()
                if port is None:
                    self._cond.wait(POLL_S)
            self._close_detached()  # only this thread closes: no fd reuse under select()
            if port is None:
                continue
            try:
                data = self._read_some(port, fd)
            except (serial.SerialException, OSError) as exc:
                self._link_lost(port, f"read failed: {exc}")
                continue
            if data:
                self._hooks.received(self.frames.feed(data), self._clock())

    @staticmethod
    def _read_some(port: _Port, fd: int | None) -> bytes:
        # Never read(n) with n > available: it would wait for all n bytes (pyserial#216).
        if fd is None:
            waiting = port.in_waiting
            if waiting:
                return port.read(waiting)
            time.sleep(0.001)
            return b""
        ready, _, _ = select.select([fd], [], [], POLL_S)
        if not ready:
            return b""
        # Readable with nothing waiting = hang-up; read(1) (timeout=0) then raises.
        return port.read(max(1, port.in_waiting))
