"""The control channel: one frozen dataclass per command to the control loop, and the
:class:`Channel` that carries them (a direct call in thread mode, the pipe to the control
process otherwise). ``Call[R]`` types the answer: ``channel.call(Abort())`` is a ``bool``.

Every command is picklable (it crosses the pipe as is); the loop's side dispatches on the
class with ``match`` (``omniball.server.control.core.LoopCore.call``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from numpy import uint8
from numpy.typing import NDArray
from omniball.drivers.motor_driver import DriverStatus
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.server.control.sources import RunSpec
from omniball.server.control.status import LoopSnapshot

R = TypeVar("R", covariant=True)
T = TypeVar("T")


class Call(Generic[R]):
    """A command to the control loop whose answer is an ``R``."""

    __slots__ = ()


@dataclass(frozen=True, slots=True)
class GetSnapshot(Call[LoopSnapshot]):
    """What the loop is doing now."""


@dataclass(frozen=True, slots=True)
class GetDriverStatus(Call[DriverStatus]):
    """The driver's link, controller state and newest telemetry."""


@dataclass(frozen=True, slots=True)
class GetCameraFrame(Call[NDArray[uint8] | None]):
    """A small RGB preview of the newest camera frame, if a camera is used."""


@dataclass(frozen=True, slots=True)
class GetPeriodErrors(Call[list[float]]):
    """Absolute period errors of the recent ticks (s)."""


@dataclass(frozen=True, slots=True)
class GetJogWriteTimes(Call[list[float]]):
    """Clock times (s) at which a jog from rest first wrote a non-zero setpoint."""


@dataclass(frozen=True, slots=True)
class Arm(Call[None]):
    """Clear a latched fault if any and arm, unless already armed on this connection."""


@dataclass(frozen=True, slots=True)
class StartRun(Call[None]):
    """Stream ``spec`` as run ``run_id`` of kind ``kind`` (``plan``, ``experiment``, ...)."""

    spec: RunSpec
    run_id: int
    kind: str


@dataclass(frozen=True, slots=True)
class StartJog(Call[None]):
    """Begin jog session ``run_id`` under ``params`` (accel and decel; max speeds are the
    loop's jog limits)."""

    run_id: int
    params: MotionParams


@dataclass(frozen=True, slots=True)
class Jog(Call[bool]):
    """The normalised jog input (each in [-1, 1]) received at ``received_s``
    (``time.monotonic()``; None: now). Answers False when no jog session is active."""

    vx: float
    vy: float
    wz: float
    received_s: float | None = None


@dataclass(frozen=True, slots=True)
class JogRelease(Call[None]):
    """The jog socket closed: stop now, as the dead-man does."""


@dataclass(frozen=True, slots=True)
class Abort(Call[bool]):
    """Ramp the active run or jog down; answers False when there is none."""


@dataclass(frozen=True, slots=True)
class Estop(Call[None]):
    """Latch the e-stop (zero duty) and have the controller confirm its ESTOP."""


@dataclass(frozen=True, slots=True)
class ClearEstop(Call[None]):
    """Clear the controller's latched fault or e-stop."""


@dataclass(frozen=True, slots=True)
class SetGeometry(Call[None]):
    """Drive with ``geometry`` from now on (only while idle)."""

    geometry: DriveGeometry


Command = (
    GetSnapshot
    | GetDriverStatus
    | GetCameraFrame
    | GetPeriodErrors
    | GetJogWriteTimes
    | Arm
    | StartRun
    | StartJog
    | Jog
    | JogRelease
    | Abort
    | Estop
    | ClearEstop
    | SetGeometry
)
"""Every command the loop serves."""

#: The commands that change what the loop or the controller does (a cached status is stale
#: after one of them).
MUTATING: tuple[type[Call[object]], ...] = (Arm, StartRun, StartJog, Abort, Estop, ClearEstop, SetGeometry)


class Channel(Protocol):
    """Carries a command to the control loop and brings its answer back (or raises)."""

    def call(self, command: Call[T]) -> T: ...
