"""Controller implementations under test, behind one small interface, for the conformance
suite (tests/test_conformance.py): the Python emulator (`PtyFirmware`) and the reference C
firmware on a simulated ATmega2560 (`AvrFirmware`). Both serve a real pty and drive a
`NullPlant`; the suite talks to them only over the wire, and reads the duty on the pins."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from omniball.drivers.protocol import Fault
from omniball.drivers.sim.avr_link import AvrFirmware, duty_on_pins, pin_step_counts
from omniball.drivers.sim.firmware import FirmwareEmulator, NullPlant
from omniball.drivers.sim.pty_link import PtyFirmware

from tests.firmware_build import build

IMPLEMENTATIONS = ("python", "avr")


class Controller:
    """One controller on a pty. ``trace`` lists (controller time s, pin duty) at every change
    of the duty on the pins, so timings are taken on the controller's own clock."""

    name: str
    device_path: str
    duty_tolerance: float
    """How far the pin duty may be from the commanded duty, in counts (one PWM step on AVR)."""

    def __init__(self) -> None:
        self.trace: list[tuple[float, tuple[int, ...]]] = []
        self._trace_lock = threading.Lock()

    def _record(self, t_s: float, duty: tuple[int, ...]) -> None:
        with self._trace_lock:
            if not self.trace or self.trace[-1][1] != duty:
                self.trace.append((t_s, duty))

    def trace_copy(self) -> list[tuple[float, tuple[int, ...]]]:
        with self._trace_lock:
            return list(self.trace)

    def pin_duty(self) -> tuple[int, ...]:
        raise NotImplementedError

    def expected_pins(self, counts: tuple[int, ...]) -> tuple[int, ...]:
        """The pin duty a commanded duty gives (exact for the emulator, the PWM step on AVR)."""
        raise NotImplementedError

    def wait_pins(self, want: tuple[int, ...], timeout_s: float = 0.5) -> tuple[int, ...]:
        """Wait until the pins show ``want`` (within the tolerance); return what they show."""
        deadline = time.monotonic() + timeout_s
        while True:
            got = self.pin_duty()
            if all(abs(g - w) <= self.duty_tolerance for g, w in zip(got, want, strict=True)):
                return got
            if time.monotonic() > deadline:
                return got
            time.sleep(0.001)

    def fault_input(self, faults: Fault) -> None:
        """Raise (Fault.OVERCURRENT / UNDERVOLTAGE) or release (Fault.NONE) a hardware fault."""
        raise NotImplementedError

    def reboot(self) -> None:
        """A reboot that is not a clean power-on (watchdog/brown-out/reset pin)."""
        raise NotImplementedError


class PythonController(Controller):
    name = "python"
    duty_tolerance = 0.0

    def __init__(self) -> None:
        super().__init__()
        self.emulator = FirmwareEmulator(NullPlant(4))
        self.link = PtyFirmware(self.emulator, on_step=self._step)

    def _step(self, now_s: float) -> None:
        self._record(now_s, self.emulator.applied_duty_counts)

    def pin_duty(self) -> tuple[int, ...]:
        return self.emulator.applied_duty_counts

    def expected_pins(self, counts: tuple[int, ...]) -> tuple[int, ...]:
        return counts

    def fault_input(self, faults: Fault) -> None:
        # The emulator latches an injected fault at once; releasing the input is a no-op.
        self.emulator.inject_fault(faults)

    def reboot(self) -> None:
        self.emulator.reset_mid_frame()


class AvrController(Controller):
    name = "avr"
    duty_tolerance = pin_step_counts()

    def __init__(self) -> None:
        super().__init__()
        self.avr = AvrFirmware(NullPlant(4), build=False, on_step=self._step)

    def _step(self, _now_s: float) -> None:
        self._record(self.avr.mcu_s, self.avr.pin_duty_counts)

    def pin_duty(self) -> tuple[int, ...]:
        return self.avr.pin_duty_counts

    def expected_pins(self, counts: tuple[int, ...]) -> tuple[int, ...]:
        return duty_on_pins(counts)

    def fault_input(self, faults: Fault) -> None:
        self.avr.set_fault_inputs(faults)

    def reboot(self) -> None:
        self.avr.reset()


@contextmanager
def controller(name: str) -> Iterator[Controller]:
    """Start the named implementation on a fresh pty; stop (and reap) it afterwards."""
    if name == "python":
        py = PythonController()
        with py.link:
            py.device_path = py.link.device_path
            yield py
    elif name == "avr":
        build("avr")
        build("sim")
        avr = AvrController()
        with avr.avr:
            avr.device_path = avr.avr.device_path
            yield avr
    else:
        raise ValueError(f"controller {name!r}: one of {IMPLEMENTATIONS}")
