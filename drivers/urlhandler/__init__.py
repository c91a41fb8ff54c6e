"""pyserial URL handlers of our own, found by ``serial.serial_for_url`` once
:func:`register` has added this package to ``serial.protocol_handler_packages``."""

from __future__ import annotations

import serial


def register() -> None:
    """Let ``serial.serial_for_url`` open the ``unix://`` URLs of :mod:`.protocol_unix`. Idempotent."""
    if __name__ not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(__name__)
