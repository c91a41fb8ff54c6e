"""The RoboClaw bus under RoboClawDriver: basicmicro over any pyserial URL, and what the
controllers' answers mean (the serial-timeout step, the error word)."""

from __future__ import annotations

import math
from contextlib import suppress

import serial
from basicmicro import Basicmicro
from omniball.drivers.errors import InvalidField
from omniball.drivers.protocol import Fault
from omniball.drivers.urlhandler import register as register_url_handlers

register_url_handlers()  # unix:// (the simulated bus's socket) beside pyserial's own URLs

# ReadError bits (low 16: errors) → the seam's Fault bits; the rest are named in detail.
_FAULT_BITS = ((0x0001, Fault.ESTOP), (0x1000, Fault.OVERCURRENT), (0x2000, Fault.OVERCURRENT),
               (0x4000, Fault.UNDERVOLTAGE))  # fmt: skip
_DETAIL_BITS = ((0x0002, "OVERTEMP"), (0x0004, "OVERTEMP2"), (0x0008, "MAIN_BATTERY_HIGH"),
                (0x0010, "LOGIC_BATTERY_HIGH"), (0x0020, "LOGIC_BATTERY_LOW"), (0x0100, "SPEED_M1"),
                (0x0200, "SPEED_M2"), (0x0400, "POSITION_M1"), (0x0800, "POSITION_M2"),
                (0x8000, "MAIN_BATTERY_HIGH"))  # fmt: skip


def timeout_steps(watchdog_s: float) -> int:
    """The smallest RoboClaw serial-timeout step count (100 ms each, 1..255) >= watchdog_s."""
    if not (math.isfinite(watchdog_s) and 0 < watchdog_s <= 25.5):
        raise InvalidField("watchdog_s", watchdog_s, "must be > 0 and <= 25.5 s")
    return max(1, math.ceil(watchdog_s * 10 - 1e-9))


def map_errors(bits: int) -> tuple[Fault, tuple[str, ...]]:
    """ReadError's word → (Fault bits, names of the errors without a Fault bit)."""
    faults = Fault.NONE
    for bit, fault in _FAULT_BITS:
        if bits & bit:
            faults |= fault
    names = tuple(dict.fromkeys(name for bit, name in _DETAIL_BITS if bits & bit))
    return faults, names


class Bus(Basicmicro):  # type: ignore[misc]  # basicmicro is untyped
    """basicmicro over any pyserial URL (its own Open takes device paths only) with a short
    reply timeout (its own waits 1 s for a missing answer)."""

    def __init__(self, url: str, baudrate: int, reply_timeout_s: float, retries: int) -> None:
        super().__init__(url, baudrate, timeout=reply_timeout_s, retries=retries)
        self.open_error = ""

    def Open(self) -> bool:  # basicmicro's name
        self.close()
        try:
            self._port = serial.serial_for_url(
                self.comport, baudrate=self.rate, timeout=self.timeout, write_timeout=0.1
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            self.open_error = str(exc)
            return False
        with suppress(serial.SerialException, OSError):
            self._port.reset_input_buffer()
        self._connected = True
        return True
