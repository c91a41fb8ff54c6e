"""Runs a `FirmwareEmulator` in real time behind a real pseudo-terminal.

The host opens `device_path` with pyserial like a USB-serial adapter. One thread owns the
pty master: it reads host bytes, feeds them to the emulator with `time.monotonic()`, and
writes the emulator's output paced at the configured baud rate (8N1, 10 bits per byte),
because a pty itself moves bytes about 1000x faster than a real 115200 link. Host bytes are
paced the same way before the emulator sees them. A byte is released when its last bit
would have arrived.

`unplug()` closes the master (the host's fd then fails with EIO, like a USB unplug) and
removes the symlink; `replug()` opens a fresh pty, re-points the symlink and power-cycles
the emulator. When no host reads, the kernel buffer fills and further bytes are dropped,
as a UART would drop them.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import sys
import threading
import time
import tty
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType

from drivers.sim.faults import FaultConfig, InvalidFaultConfig
from drivers.sim.firmware import FirmwareEmulator, NullPlant, Plant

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


@dataclass(frozen=True, slots=True)
class LinkCounters:
    """Byte counts on the pty since construction."""

    rx_bytes: int
    tx_bytes: int
    tx_bytes_unread: int
    """Dropped because the kernel pty buffer was full (the host is not reading)."""
    tx_bytes_unplugged: int
    replugs: int


class PtyFirmware:
    """A firmware emulator served on a pty; use as a context manager or start()/stop().

    tx_fifo_bytes models the controller's UART TX FIFO: whole frames are pulled from the
    emulator only while it has room (at least one frame at a time), so at a low baud rate
    the emulator drops stale telemetry rather than delaying ACKs behind it.
    The thread sleeps until the emulator's next event (telemetry, watchdog deadline, delayed
    reply), the next byte's wire time or host input; poll_interval_s bounds the sleep, and
    so how long unplug()/replug()/stop() wait for the thread. on_step(now_s), if given, runs on
    the I/O thread after each emulator step (the simulator process publishes the plant's
    pose there, where nothing else moves the plant).
    """

    def __init__(
        self,
        emulator: FirmwareEmulator,
        *,
        baudrate: int = 115200,
        link_path: str | None = None,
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
        self.link_path = link_path
        self._tx_cap = tx_fifo_bytes
        self._poll_s = poll_interval_s
        self._on_step = on_step
        byte_s = BITS_PER_BYTE / baudrate
        self._tx = _WirePacer(byte_s)
        self._rx = _WirePacer(byte_s)
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name: str | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ops: list[tuple[Callable[[], None], threading.Event]] = []
        self._ops_lock = threading.Lock()
        self._error: BaseException | None = None
        self._n = dict.fromkeys(
            ("rx_bytes", "tx_bytes", "tx_bytes_unread",
             "tx_bytes_unplugged", "replugs"),
            0,
        )

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        """Create the pty (and symlink) and start the I/O thread."""
        if self._thread is not None:
            raise RuntimeError("PtyFirmware.start: already started")
        if self._master is None:  # replug() before start() already made one
            self._plug()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="pty-firmware", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread, close the pty and remove the symlink; idempotent."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(timeout=5.0)
        self._unplug()
        if self._error is not None:
            err, self._error = self._error, None
            raise RuntimeError("PtyFirmware I/O thread failed") from err

    def __enter__(self) -> PtyFirmware:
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
        """Close the master as a USB unplug would; the host's next read/write fails."""
        self._call(self._unplug)

    def replug(self) -> None:
        """Open a new pty, re-point the symlink and reboot the emulator to power-on state."""

        def op() -> None:
            self._unplug()
            self.emulator.power_on()
            self._plug()
            self._n["replugs"] += 1

        self._call(op)

    # --- observable state ----------------------------------------------------------------
    @property
    def device_path(self) -> str:
        """The symlink if one was requested, else the current slave device name."""
        if self.link_path is not None:
            return self.link_path
        if self._slave_name is None:
            raise RuntimeError("PtyFirmware.device_path: not started (no pty yet)")
        return self._slave_name

    @property
    def slave_path(self) -> str | None:
        """The current pty slave device, None while unplugged."""
        return self._slave_name

    @property
    def running(self) -> bool:
        """The I/O thread is alive (False before start(), after stop() or if it failed)."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def plugged(self) -> bool:
        return self._master is not None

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
            raise RuntimeError("PtyFirmware: I/O thread did not run the request within 5 s")

    def _run_ops(self) -> None:
        with self._ops_lock:
            ops, self._ops = self._ops, []
        for op, done in ops:
            try:
                op()
            finally:
                done.set()

    def _plug(self) -> None:
        master, slave = os.openpty()
        # Raw at once: cooked termios would translate CR/LF, echo, and act on 0x03 (ISIG)
        # before the host's pyserial open gets to set raw mode itself.
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        # Keeping our own slave fd open stops the master reading EIO whenever the host
        # has the port closed, so the host can close and reopen freely.
        self._master, self._slave = master, slave
        self._slave_name = os.ttyname(slave)
        self._tx.clear()
        self._rx.clear()
        if self.link_path is not None:
            tmp = f"{self.link_path}.tmp{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(self._slave_name, tmp)
            os.replace(tmp, self.link_path)

    def _unplug(self) -> None:
        master, slave = self._master, self._slave
        self._master = self._slave = None
        if self.link_path is not None and self._slave_name is not None:
            with contextlib.suppress(OSError):
                if os.readlink(self.link_path) == self._slave_name:
                    os.unlink(self.link_path)
        self._slave_name = None
        for fd in (master, slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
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
        master = self._master
        if master is None:
            time.sleep(wait)
        else:
            ready, _, _ = select.select([master], [], [], wait)
            if ready:
                try:
                    data = os.read(master, 4096)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    data = b""  # EIO: no slave open; keep serving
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
        if master is None:
            self._n["tx_bytes_unplugged"] += len(self.emulator.take_output())
        elif len(self._tx.buf) < self._tx_cap:
            # Pull whole frames only while the FIFO has room: backpressure lets the emulator
            # skip stale telemetry instead of queueing seconds of it ahead of an ACK.
            self._tx.push(self.emulator.take_output(self._tx_cap - len(self._tx.buf)), now)
        due = self._tx.pop_due(now)
        if due and master is not None:
            try:
                written = os.write(master, due)
            except (BlockingIOError, InterruptedError):
                written = 0
            except OSError:
                written = 0
            self._n["tx_bytes"] += written
            self._n["tx_bytes_unread"] += len(due) - written


def main(
    argv: Sequence[str] | None = None,
    *,
    plant_factory: Callable[[int], Plant] | None = None,
) -> int:
    """`omniball sim-firmware`: serve an emulated controller on a new pty until Ctrl-C."""
    ap = argparse.ArgumentParser(
        prog="omniball sim-firmware",
        description="Emulated omniball motor controller on a pseudo-terminal.",
    )
    ap.add_argument("--motors", type=int, default=4, help="motor count (default 4)")
    ap.add_argument("--baud", type=int, default=115200, help="paced baud rate, 8N1")
    ap.add_argument("--link", default=None, help="stable symlink to the pty slave")
    ap.add_argument("--telemetry-period-ms", type=float, default=10.0)
    ap.add_argument("--watchdog-ms", type=int, default=200)
    ap.add_argument("--garble", type=float, default=0.0, help="TX bit-flip rate per byte")
    ap.add_argument("--drop", type=float, default=0.0, help="TX drop rate per byte")
    ap.add_argument("--rx-garble", type=float, default=0.0, help="RX bit-flip rate per byte")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="reply delay")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(list(argv) if argv is not None else None)
    try:
        faults = FaultConfig(
            garble_rate=args.garble,
            drop_rate=args.drop,
            reply_delay_s=args.delay_ms / 1000.0,
            rx_garble_rate=args.rx_garble,
        )
        plant = (plant_factory or NullPlant)(args.motors)
        emulator = FirmwareEmulator(
            plant,
            telemetry_period_s=args.telemetry_period_ms / 1000.0,
            watchdog_ms=args.watchdog_ms,
            faults=faults,
            seed=args.seed,
        )
        link = PtyFirmware(emulator, baudrate=args.baud, link_path=args.link)
    except (ValueError, InvalidFaultConfig) as e:
        print(f"omniball sim-firmware: {e}", file=sys.stderr)
        return 2
    try:
        link.start()
        print(link.device_path, flush=True)
        while True:
            time.sleep(0.25)
    except KeyboardInterrupt:
        pass
    finally:
        link.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
