"""The reference C firmware on a simulated ATmega2560 (simavr), with a plant in the loop.

`AvrFirmware` starts `firmware/build/omniball_sim` (firmware/sim/harness.c) on the firmware
ELF. The harness runs the MCU in real time, bridges UART0 to a pty of its own (the host opens
`device_path` with pyserial, as for `PtyFirmware`) and reports the duty it reads from the PWM
compare registers and DIR pins every millisecond of MCU time. A thread here steps the plant
with that pin-level duty over the same MCU time and sends the plant's encoder counts back,
which the harness plays as quadrature edges on the encoder pins. So the robot moves because
the simulated chip's pins said so, and the firmware counts what the wheels did.

Stop it with `stop()`: SIGTERM to the harness, then reap it (simavr's own pty part can hang
on stop, so the harness never uses it). The harness exits on its own when our pipe closes.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from omniball.drivers.protocol import DUTY_FULL_SCALE, Fault
from omniball.drivers.sim.firmware import Plant

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE_DIR = ROOT / "firmware"
BUILD_DIR = FIRMWARE_DIR / "build"
HARNESS = BUILD_DIR / "omniball_sim"
AVR_BAUDS = (115200, 1_000_000)
AVR_MOTORS = 4
PWM_STEPS = 800
"""PWM resolution of the firmware (timers 1 and 4, TOP = 799): one step = 32767 / 800 counts."""
_MAX_PLANT_STEP_S = 0.001
_START_TIMEOUT_S = 10.0
_BOOT_S = 0.02  # MCU time by which the firmware has set up its UART (it does in microseconds)


class AvrFirmwareError(RuntimeError):
    """The firmware could not be built or the harness failed to start or died."""


def firmware_elf(baudrate: int) -> Path:
    """The ELF built for ``baudrate`` (UART0's rate is fixed at build time)."""
    if baudrate not in AVR_BAUDS:
        raise ValueError(f"baudrate={baudrate!r}: the AVR firmware is built for {AVR_BAUDS}")
    return BUILD_DIR / f"omniball_fw_{baudrate}.elf"


def ensure_built() -> None:
    """`make -C firmware avr sim` (incremental; needs gcc-avr, avr-libc, libsimavr-dev)."""
    try:
        proc = subprocess.run(
            ["make", "--no-print-directory", "-s", "-C", str(FIRMWARE_DIR), "avr", "sim"],
            capture_output=True,
            text=True,
            timeout=300,
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        raise AvrFirmwareError(f"make -C firmware avr sim: {e}") from None
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise AvrFirmwareError(
            f"make -C firmware avr sim failed ({last}); the AVR toolchain is installed by "
            "`bash .ci/ensure-avr` (gcc-avr avr-libc simavr libsimavr-dev libelf-dev pkg-config)"
        )


@dataclass(frozen=True, slots=True)
class HarnessStats:
    """The harness's counters: MCU cycles run, receive-to-apply latency (the D13 probe, from
    a frame delimiter arriving in the RX interrupt to the main loop having applied every byte
    received), UART bytes, the worst lag behind the wall clock, resets."""

    cycles: int
    lat_max_cycles: int
    lat_mean_cycles: int
    frames_probed: int
    rx_bytes: int
    tx_bytes: int
    tx_dropped: int
    pace_late_us_max: int
    resets: int

    @staticmethod
    def parse(line: str) -> HarnessStats:
        kv = dict(item.split("=", 1) for item in line.split()[1:] if "=" in item)
        return HarnessStats(**{f: int(kv[f]) for f in HarnessStats.__dataclass_fields__})


class AvrFirmware:
    """The AVR firmware under simavr behind a pty, driving ``plant``; start()/stop() or `with`.

    on_step(now_s), if given, runs on the plant thread after each plant step (the simulator
    process publishes the true pose there). Times are MCU seconds since the harness started,
    which the harness keeps on the wall clock.
    """

    def __init__(
        self,
        plant: Plant,
        *,
        baudrate: int = 115200,
        build: bool = True,
        on_step: Callable[[float], None] | None = None,
    ) -> None:
        if plant.motor_count != AVR_MOTORS:
            raise ValueError(f"plant.motor_count={plant.motor_count}: the AVR firmware drives {AVR_MOTORS}")
        self.elf = firmware_elf(baudrate)
        self.baudrate = baudrate
        self.plant = plant
        self._build = build
        self._on_step = on_step
        self._proc: subprocess.Popen[bytes] | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._duty: tuple[int, ...] = (0,) * AVR_MOTORS
        self._mcu_s = 0.0
        self._stats_lines: list[str] = []
        self._stats_event = threading.Event()
        self._error: BaseException | None = None
        self._booted = threading.Event()
        self.device_path = ""

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        if self._proc is not None:
            raise RuntimeError("AvrFirmware.start: already started")
        if self._build:
            ensure_built()
        for path in (HARNESS, self.elf):
            if not path.exists():
                raise AvrFirmwareError(f"{path} is missing: run `make -C firmware avr sim`")
        self._proc = subprocess.Popen(
            [str(HARNESS), str(self.elf)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,  # a Ctrl-C to the console's group does not kill the chip first
        )
        assert self._proc.stdout is not None  # noqa: S101 (PIPE above)
        ready, _, _ = select.select([self._proc.stdout], [], [], _START_TIMEOUT_S)
        line = self._proc.stdout.readline().decode().strip() if ready else ""
        if not line.startswith("/dev/"):
            err = self._stop_proc()
            raise AvrFirmwareError(f"omniball_sim did not start: {line or err or 'no output'}")
        self.device_path = line
        self._thread = threading.Thread(target=self._run, name="avr-plant", daemon=True)
        self._thread.start()
        # Return once the firmware has booted (its UART is up), so the host's first HELLO
        # does not race simavr's start on a loaded machine.
        if not self._booted.wait(_START_TIMEOUT_S):
            err = self._stop_proc()
            raise AvrFirmwareError(f"omniball_sim started but the MCU did not run: {err or 'no report'}")

    def stop(self) -> None:
        """SIGTERM the harness and reap it; idempotent. Raises if the plant thread failed."""
        self._stop_proc()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        if self._error is not None:
            err, self._error = self._error, None
            raise AvrFirmwareError("the plant thread failed") from err

    def __enter__(self) -> AvrFirmware:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # --- pins and statistics ---------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def pin_duty_counts(self) -> tuple[int, ...]:
        """Duty on the pins at the last report (PWM compare / TOP, sign from DIR), in counts."""
        with self._lock:
            return self._duty

    @property
    def mcu_s(self) -> float:
        """MCU time of the last report, seconds since the harness started."""
        with self._lock:
            return self._mcu_s

    def set_fault_inputs(self, faults: Fault) -> None:
        """Drive the over-current (D40) / under-voltage (D41) inputs active for these bits."""
        self._send(f"F {int(faults) & int(Fault.OVERCURRENT | Fault.UNDERVOLTAGE)}")

    def reset(self) -> None:
        """Pulse the MCU's reset line (a reboot that is not a power-on: Fault.RESET)."""
        self._send("R")

    def stats(self, timeout_s: float = 2.0) -> HarnessStats:
        self._stats_event.clear()
        self._send("Q")
        if not self._stats_event.wait(timeout_s):
            raise AvrFirmwareError("omniball_sim did not answer Q")
        with self._lock:
            return HarnessStats.parse(self._stats_lines[-1])

    # --- internals -----------------------------------------------------------------------
    def _send(self, line: str) -> None:
        proc = self._proc
        if proc is None or proc.stdin is None:
            raise AvrFirmwareError("omniball_sim is not running")
        try:
            proc.stdin.write(line.encode() + b"\n")
            proc.stdin.flush()
        except (BrokenPipeError, ValueError) as e:
            raise AvrFirmwareError(f"omniball_sim is gone: {e}") from None

    def _stop_proc(self) -> str:
        proc, self._proc = self._proc, None
        if proc is None:
            return ""
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        try:
            _, err = proc.communicate(timeout=5.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            _, err = proc.communicate()
        for pipe in (proc.stdin, proc.stdout, proc.stderr):
            if pipe is not None:
                with contextlib.suppress(OSError, ValueError):
                    pipe.close()
        return (err or b"").decode(errors="replace").strip()

    def _run(self) -> None:
        proc = self._proc
        assert proc is not None and proc.stdout is not None  # noqa: S101
        try:
            for raw in proc.stdout:
                line = raw.decode()
                if line.startswith("D "):
                    self._on_report(line)
                elif line.startswith("S "):
                    with self._lock:
                        self._stats_lines.append(line)
                    self._stats_event.set()
        except (OSError, ValueError) as e:
            if self._proc is not None:  # not a read interrupted by stop()
                self._error = e
        except BaseException as e:
            self._error = e

    def _on_report(self, line: str) -> None:
        parts = line.split()
        mcu_s = int(parts[1]) / 1e6
        duty = tuple(int(p) for p in parts[2 : 2 + AVR_MOTORS])
        with self._lock:
            prev_s, prev_duty = self._mcu_s, self._duty
            self._mcu_s, self._duty = mcu_s, duty
        if mcu_s >= _BOOT_S:
            self._booted.set()
        span = mcu_s - prev_s
        if span > 0:
            # The duty reported now was on the pins since about the previous report.
            steps = max(1, round(span / _MAX_PLANT_STEP_S))
            d = [c / DUTY_FULL_SCALE for c in prev_duty]
            for _ in range(steps):
                self.plant.step(d, span / steps)
        counts = self.plant.encoder_counts()
        with contextlib.suppress(AvrFirmwareError):
            self._send("E " + " ".join(str(c) for c in counts))
        if self._on_step is not None:
            self._on_step(time.monotonic())


def pin_step_counts() -> float:
    """One PWM step in duty counts (the tolerance of pin duty vs commanded duty)."""
    return DUTY_FULL_SCALE / PWM_STEPS


def duty_on_pins(counts: Sequence[int]) -> tuple[int, ...]:
    """The duty the firmware puts on its pins for commanded ``counts``: the nearest PWM step,
    as firmware/avr/hal_avr.c rounds it, read back as the harness reports it."""
    out = []
    for c in counts:
        steps = (abs(c) * PWM_STEPS + 16384) >> 15
        v = (steps * DUTY_FULL_SCALE + PWM_STEPS // 2) // PWM_STEPS
        out.append(-v if c < 0 else v)
    return tuple(out)


def serve(plant: Plant, *, baudrate: int = 115200, link_path: str | None = None) -> int:
    """`omniball sim-firmware --mcu avr`: print the pty (or the ``link_path`` symlink to it)
    and serve the firmware with ``plant`` until Ctrl-C or SIGTERM; returns 0."""
    avr = AvrFirmware(plant, baudrate=baudrate)
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        avr.start()
        path = avr.device_path
        if link_path is not None:
            tmp = f"{link_path}.tmp{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            os.symlink(avr.device_path, tmp)
            os.replace(tmp, link_path)
            path = link_path
        print(path, flush=True)
        while not stop.is_set() and avr.running:
            stop.wait(0.25)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        if link_path is not None:
            with contextlib.suppress(OSError):
                if os.readlink(link_path) == avr.device_path:
                    os.unlink(link_path)
        avr.stop()
    return 0
