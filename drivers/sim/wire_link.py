"""Runs a controller emulator (a :class:`WireEmulator`) in real time behind a host-facing byte
stream, paced like a UART.

One thread owns the host end: it reads host bytes, feeds them to the emulator with
`time.monotonic()`, and writes the emulator's output paced at the configured baud rate (8N1,
10 bits per byte), because a pty or a socket moves bytes about 1000x faster than a real
115200 link. Host bytes are paced the same way before the emulator sees them. A byte is
released when its last bit would have arrived.

:class:`WireFirmware` is the transport-neutral loop; a subclass says how the host end is made
and what to select on: :class:`omniball.drivers.sim.pty_link.PtyFirmware` (a pseudo-terminal, opened
by the host as a device path) and :class:`omniball.drivers.sim.socket_link.SocketFirmware` (a Unix
socket, opened by the host as a pyserial ``unix://`` URL).
"""

from __future__ import annotations

import math
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, TypedDict

BITS_PER_BYTE = 10
"""8N1: start bit, 8 data bits, stop bit."""
_PACING_GRANULE_S = 0.0005  # bytes due within this are written together (fewer wake-ups)


class _WirePacer:
    """A FIFO that releases each byte only once its wire time has elapsed."""

    def __init__(self, byte_s: float) -> None:
        self.byte_s = byte_s
        self.buf = bytearray()
        self._start_s = -math.inf  # wire time at which buf[0] starts being sent

    def push(self, data: bytes, now_s: float) -> None:
        if not self.buf:
            self._start_s = max(self._start_s, now_s)  # an idle wire starts now, no credit
        self.buf += data

    def pop_due(self, now_s: float) -> bytes:
        if not self.buf:
            return b""
        n = min(len(self.buf), int((now_s - self._start_s) / self.byte_s + 1e-9))
        if n <= 0:
            return b""
        out = bytes(self.buf[:n])
        del self.buf[:n]
        self._start_s += n * self.byte_s
        return out

    def next_due_s(self) -> float:
        return self._start_s + self.byte_s if self.buf else math.inf

    def clear(self) -> None:
        self.buf.clear()
        self._start_s = -math.inf


class WireEmulator(Protocol):
    """A clock-free controller emulator the loop can serve: the omniball
    :class:`omniball.drivers.sim.firmware.FirmwareEmulator` or the RoboClaw
    :class:`omniball.drivers.sim.roboclaw_emulator.RoboClawEmulator`. Times are seconds on the caller's
    monotonic clock."""

    def receive(self, data: bytes, now_s: float) -> None: ...
    def advance(self, now_s: float) -> None: ...
    def take_output(self, max_bytes: int | None = None) -> bytes: ...
    def next_event_s(self) -> float: ...
    def power_on(self) -> None: ...


class WireOptions(TypedDict, total=False):
    """:class:`WireFirmware`'s pacing options (see there for their meaning and defaults), as a
    subclass takes them (``**wire: Unpack[WireOptions]``) and passes them on unchanged."""

    baudrate: int
    tx_fifo_bytes: int
    poll_interval_s: float
    on_step: Callable[[float], None] | None


@dataclass(frozen=True, slots=True)
class LinkCounters:
    """Byte counts on the host end since construction."""

    rx_bytes: int
    tx_bytes: int
    tx_bytes_unread: int
    """Dropped because the host end could not take them (a full pty buffer, no host)."""
    tx_bytes_unplugged: int
    replugs: int


class WireFirmware:
    """A controller emulator served on a host end; use as a context manager or start()/stop().

    tx_fifo_bytes models the controller's UART TX FIFO: whole frames are pulled from the
    emulator only while it has room (at least one frame at a time), so at a low baud rate
    the emulator drops stale telemetry rather than delaying ACKs behind it.
    The thread sleeps until the emulator's next event (telemetry, watchdog deadline, delayed
    reply), the next byte's wire time or host input; poll_interval_s bounds the sleep, and
    so how long unplug()/replug()/stop() wait for the thread. on_step(now_s), if given, runs on
    the I/O thread after each emulator step (the simulator process publishes the plant's
    pose there, where nothing else moves the plant).

    Subclasses implement the host end: ``_plug``/``_unplug`` make and remove it, ``_host_fd``
    is what to select on (None while unplugged), ``_host_read``/``_host_write`` move bytes.
    """

    def __init__(
        self,
        emulator: WireEmulator,
        *,
        baudrate: int = 115200,
        tx_fifo_bytes: int = 16,
        poll_interval_s: float = 0.01,
        on_step: Callable[[float], None] | None = None,
    ) -> None:
        if not (isinstance(baudrate, int) and 300 <= baudrate <= 20_000_000):
            raise ValueError(f"baudrate={baudrate!r}: must be an int in 300..20000000")
        if not (isinstance(tx_fifo_bytes, int) and 1 <= tx_fifo_bytes <= 1 << 20):
            raise ValueError(f"tx_fifo_bytes={tx_fifo_bytes!r}: must be an int in 1..1048576")
        if not (math.isfinite(poll_interval_s) and 0.0001 <= poll_interval_s <= 0.1):
            raise ValueError(f"poll_interval_s={poll_interval_s!r}: must be in [0.0001, 0.1]")
        self.emulator = emulator
        self.baudrate = baudrate
        self._tx_cap = tx_fifo_bytes
        self._poll_s = poll_interval_s
        self._on_step = on_step
        byte_s = BITS_PER_BYTE / baudrate
        self._tx = _WirePacer(byte_s)
        self._rx = _WirePacer(byte_s)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ops: list[tuple[Callable[[], None], threading.Event]] = []
        self._ops_lock = threading.Lock()
        self._error: BaseException | None = None
        self._n = dict.fromkeys(
            ("rx_bytes", "tx_bytes", "tx_bytes_unread", "tx_bytes_unplugged", "replugs"), 0
        )

    # --- the host end (subclasses) -------------------------------------------------------
    def _plug(self) -> None:
        raise NotImplementedError

    def _unplug(self) -> None:
        raise NotImplementedError

    def _host_fd(self) -> int | None:
        """What to select on for host input; None while unplugged (the thread then sleeps)."""
        raise NotImplementedError

    def _host_read(self) -> bytes:
        """Bytes from the host once ``_host_fd`` was readable (b"" if none or on a hang-up)."""
        raise NotImplementedError

    def _host_write(self, data: bytes) -> int:
        """Write to the host; how many bytes it took (the rest is dropped, as by a UART)."""
        raise NotImplementedError

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        """Make the host end and start the I/O thread."""
        if self._thread is not None:
            raise RuntimeError(f"{type(self).__name__}.start: already started")
        if self._host_fd() is None:  # replug() before start() already made one
            self._plug()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="wire-firmware", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and remove the host end; idempotent."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(timeout=5.0)
        self._unplug()
        if self._error is not None:
            err, self._error = self._error, None
            raise RuntimeError(f"{type(self).__name__} I/O thread failed") from err

    def __enter__(self) -> WireFirmware:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def unplug(self) -> None:
        """Remove the host end as a USB unplug would; the host's next read/write fails."""
        self._call(self._unplug)

    def replug(self) -> None:
        """Make a new host end and reboot the emulator to power-on state."""

        def op() -> None:
            self._unplug()
            self.emulator.power_on()
            self._plug()
            self._n["replugs"] += 1

        self._call(op)

    @property
    def running(self) -> bool:
        """The I/O thread is alive (False before start(), after stop() or if it failed)."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def counters(self) -> LinkCounters:
        return LinkCounters(**self._n)

    # --- internals -----------------------------------------------------------------------
    def _call(self, op: Callable[[], None]) -> None:
        """Run op on the I/O thread (so it never closes an fd under a select), or inline."""
        thread = self._thread
        if thread is None or not thread.is_alive():
            op()
            return
        done = threading.Event()
        with self._ops_lock:
            self._ops.append((op, done))
        if not done.wait(timeout=5.0):
            raise RuntimeError(f"{type(self).__name__}: I/O thread did not run the request within 5 s")

    def _run_ops(self) -> None:
        with self._ops_lock:
            ops, self._ops = self._ops, []
        for op, done in ops:
            try:
                op()
            finally:
                done.set()

    def _clear_wire(self) -> None:
        self._tx.clear()
        self._rx.clear()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._run_ops()
                self._iterate()
        except BaseException as e:  # surfaced by stop(); the thread must not die silently
            self._error = e

    def _iterate(self) -> None:
        now = time.monotonic()
        # Sleep until the next thing to do: an emulator event, a byte's wire time (in
        # granules, not per byte), or the poll bound for ops and stop().
        t_next = min(
            now + self._poll_s,
            self.emulator.next_event_s(),
            max(self._tx.next_due_s(), now + _PACING_GRANULE_S),
            max(self._rx.next_due_s(), now + _PACING_GRANULE_S),
        )
        wait = max(0.0, t_next - now)
        fd = self._host_fd()
        if fd is None:
            time.sleep(wait)
        else:
            ready, _, _ = select.select([fd], [], [], wait)
            data = self._host_read() if ready else b""
            if data:
                self._n["rx_bytes"] += len(data)
                self._rx.push(data, time.monotonic())
        now = time.monotonic()
        incoming = self._rx.pop_due(now)
        if incoming:
            self.emulator.receive(incoming, now)
        else:
            self.emulator.advance(now)
        if self._on_step is not None:
            self._on_step(now)
        self._send(now)

    def _send(self, now: float) -> None:
        if self._host_fd() is None:
            self._n["tx_bytes_unplugged"] += len(self.emulator.take_output())
            return
        if len(self._tx.buf) < self._tx_cap:
            # Pull whole frames only while the FIFO has room: backpressure lets the emulator
            # skip stale telemetry instead of queueing seconds of it ahead of an ACK.
            self._tx.push(self.emulator.take_output(self._tx_cap - len(self._tx.buf)), now)
        due = self._tx.pop_due(now)
        if due:
            written = self._host_write(due)
            self._n["tx_bytes"] += written
            self._n["tx_bytes_unread"] += len(due) - written
