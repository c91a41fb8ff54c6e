"""What crosses the pipe between the server (``ProcessHost``) and the control process: frozen,
picklable messages, matched by class on both sides."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.drivers.motor_driver import DriverStatus
from omniball.server.control.commands import Call
from omniball.server.control.status import EndStatus, LoopSnapshot

# -- to the control process -------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Request:
    """Serve ``command``; the answer comes back under ``call_id``."""

    call_id: int
    command: Call[object]


@dataclass(frozen=True, slots=True)
class Shutdown:
    """Stop the loop (zero duty, disarm), close the hardware and exit."""


ToChild = Request | Shutdown

# -- to the server ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Ready:
    """The loop runs on ``device``; ``scheduling``: one line per process on its priority."""

    device: str
    scheduling: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class StartFailed:
    """The hardware did not open. ``user_error``: ``message`` is the user's one line (a bad
    --truth, --device or camera), else the exception's type and text."""

    message: str
    user_error: bool


@dataclass(frozen=True, slots=True)
class Answer:
    """Command ``call_id`` returned ``value``."""

    call_id: int
    value: object


@dataclass(frozen=True, slots=True)
class Refused:
    """Command ``call_id`` raised; ``busy``: it was ``LoopBusy`` (a run is active or the robot
    is e-stopped)."""

    call_id: int
    busy: bool
    message: str


@dataclass(frozen=True, slots=True)
class Status:
    """The loop's snapshot and the driver's status (50 Hz)."""

    snapshot: LoopSnapshot
    driver: DriverStatus


@dataclass(frozen=True, slots=True)
class Rows:
    """Recorded sample rows of run ``run_id``, in order."""

    run_id: int
    block: npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Finished:
    """Run ``run_id`` ended (every one of its rows was sent before)."""

    run_id: int
    status: EndStatus
    metrics: dict[str, float]
    reason: str | None


@dataclass(frozen=True, slots=True)
class Frame:
    """A camera preview (RGB), 2 Hz, when a camera is used."""

    rgb: npt.NDArray[np.uint8] | None


@dataclass(frozen=True, slots=True)
class Stopped:
    """The control process has stopped the robot and is exiting."""


ToServer = Ready | StartFailed | Answer | Refused | Status | Rows | Finished | Frame | Stopped
