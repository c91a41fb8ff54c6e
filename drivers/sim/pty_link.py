"""Runs a `FirmwareEmulator` in real time behind a real pseudo-terminal.

The host opens `device_path` with pyserial like a USB-serial adapter. The paced I/O thread
is :class:`omniball.drivers.sim.wire_link.WireFirmware`; this module supplies the pty as its host end.

Linux moves pty bytes (as it moves a USB-serial adapter's) through a kernel worker at normal
priority, so on a CPU-saturated host a pty read can wait 100 ms or more whatever the
reader's own priority. The console's simulated robot therefore talks to its emulator over a
Unix socket (:mod:`omniball.drivers.sim.socket_link`); the pty serves `omniball sim-firmware` and the
tests that exercise the tty path.

`unplug()` closes the master (the host's fd then fails with EIO, like a USB unplug) and
removes the symlink; `replug()` opens a fresh pty, re-points the symlink and power-cycles
the emulator. When no host reads, the kernel buffer fills and further bytes are dropped,
as a UART would drop them.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
import tty
from collections.abc import Callable, Sequence
from typing import Unpack

from omniball.drivers.sim.faults import FaultConfig, InvalidFaultConfig
from omniball.drivers.sim.firmware import FirmwareEmulator, NullPlant, Plant
from omniball.drivers.sim.wire_link import (
    BITS_PER_BYTE,
    LinkCounters,
    WireEmulator,
    WireFirmware,
    WireOptions,
)

__all__ = ["BITS_PER_BYTE", "LinkCounters", "PtyFirmware", "main"]


class PtyFirmware(WireFirmware):
    """A firmware emulator served on a pty; use as a context manager or start()/stop().

    The host opens `device_path` (the symlink ``link_path`` if one was asked for, else the
    slave device). See :class:`WireFirmware` for the pacing options (``baudrate``,
    ``tx_fifo_bytes``, ``poll_interval_s``, ``on_step``) and their defaults.
    """

    def __init__(
        self, emulator: WireEmulator, *, link_path: str | None = None, **wire: Unpack[WireOptions]
    ) -> None:
        super().__init__(emulator, **wire)
        self.link_path = link_path
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name: str | None = None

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
    def plugged(self) -> bool:
        return self._master is not None

    def serve_until_interrupted(self) -> int:
        """Start, print the device path for the user, serve until Ctrl-C, stop; exit code 0."""
        try:
            self.start()
            print(self.device_path, flush=True)
            while True:
                time.sleep(0.25)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()
        return 0

    # --- the host end --------------------------------------------------------------------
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
        self._clear_wire()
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
        self._clear_wire()

    def _host_fd(self) -> int | None:
        return self._master

    def _host_read(self) -> bytes:
        if self._master is None:
            return b""
        try:
            return os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return b""  # EIO: no slave open; keep serving

    def _host_write(self, data: bytes) -> int:
        if self._master is None:
            return 0
        try:
            return os.write(self._master, data)
        except OSError:  # full buffer (EAGAIN) or gone: dropped, as a UART would drop them
            return 0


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
    return link.serve_until_interrupted()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
