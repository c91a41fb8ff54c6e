"""The robot-service Protocol the page talks to. ``server/`` implements it; ``web/`` never
imports FastAPI or the server. Every method is thread-safe (viser callbacks run in a pool).

``client`` arguments are lease secrets the service issued with
:meth:`RobotService.open_session` (one per browser tab or API client), never a name the client
chose; ownership (the control lease) is per secret. A secret is never shown: owners are shown
by their :class:`ClientInfo` label. Methods that change state raise :class:`ServiceError`
subclasses with a message fit for the operator.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.planner.plan import Plan, WaypointMode
from omniball.planner.state import Pose2D
from omniball.planner.waypoints import Waypoint

FloatArray = npt.NDArray[np.float64]


class ServiceError(Exception):
    """Base class; ``str(exc)`` is shown to the operator."""


class NotOwner(ServiceError):
    """The client does not hold the control lease."""


class UnknownLease(NotOwner):
    """The secret is no open session of this console (never issued, closed or expired)."""


class Busy(ServiceError):
    """A run is already in progress, or the robot is e-stopped/faulted."""


class Rejected(ServiceError):
    """Invalid input (the message names the field, the value and the rule)."""


class ClientKind(enum.Enum):
    """Who a control session belongs to: a browser tab of the page, an HTTP API client, or the
    ``omniball`` command line (``experiment``/``calibrate --live``)."""

    PAGE = "page"
    API = "api"
    CLI = "cli"


@dataclass(frozen=True, slots=True)
class ClientInfo:
    """The readable identity of a control session (shown to operators; never a credential).
    ``name`` is ``browser 2``, an API client's own name or its User-Agent; ``address`` the
    remote IP when known."""

    name: str
    kind: ClientKind
    address: str | None = None

    @property
    def label(self) -> str:
        """``browser 2 (127.0.0.1)``, ``API client curl/8.5 (127.0.0.1)``."""
        who = f"API client {self.name}" if self.kind is ClientKind.API else self.name
        return f"{who} ({self.address})" if self.address else who


@dataclass(frozen=True, slots=True)
class OwnerInfo:
    """The holder of the control lease and since when (UNIX time, s)."""

    client: ClientInfo
    since_s: float


@dataclass(frozen=True, slots=True)
class Takeover:
    """Why a session lost control: ``by`` took it over at ``at_s`` (UNIX time, s)."""

    by: ClientInfo
    at_s: float


@dataclass(frozen=True, slots=True)
class RunProgress:
    run_id: int
    kind: str
    elapsed_s: float
    planned_s: float
    planned_pose: Pose2D | None


@dataclass(frozen=True, slots=True)
class ConsoleStatus:
    """Everything the status bar shows. ``link`` is disconnected|connecting|connected|stale;
    ``controller`` is DISARMED|ARMED|FAULT|ESTOP or None; ``mode`` idle|run|jog|aborting."""

    link: str
    controller: str | None
    mode: str
    estopped: bool
    pose: Pose2D | None
    run: RunProgress | None
    owner: str | None
    rtt_ms: float | None
    crc_errors: int
    frames_sent: int
    frames_received: int
    duty: tuple[float, ...]
    last_run_id: int | None
    message: str
    #: UNIX time (s) the current owner took control; None when nobody holds it.
    owner_since_s: float | None = None


@dataclass(frozen=True, slots=True)
class RunSummary:
    run_id: int
    kind: str
    status: str
    started_at: float
    ended_at: float | None
    path_name: str | None
    param_set_id: int | None
    duration_s: float | None
    planned_s: float | None
    metrics: dict[str, float]


@dataclass(frozen=True, slots=True)
class RunTrace:
    """Stored samples of a run for replay: time (s), planned and measured pose (m, m, rad)."""

    run_id: int
    t: FloatArray
    planned_x: FloatArray
    planned_y: FloatArray
    planned_theta: FloatArray
    measured_x: FloatArray
    measured_y: FloatArray
    measured_theta: FloatArray


@dataclass(frozen=True, slots=True)
class ParamSetInfo:
    param_set_id: int
    name: str
    params: MotionParams
    provenance: str
    parent_id: int | None
    created_at: float
    active: bool


@dataclass(frozen=True, slots=True)
class PathInfo:
    path_id: int
    version: int
    name: str
    waypoints: tuple[Waypoint, ...]


class RobotService(Protocol):
    """What the page needs from the console.

    Implemented by ``omniball.server.console.service.ConsoleService``.
    """

    def status(self) -> ConsoleStatus: ...
    def geometry(self) -> DriveGeometry: ...
    def geometry_presets(self) -> Sequence[str]: ...
    def set_geometry(self, name: str, client: str) -> None: ...
    def arena_half_size_m(self) -> float: ...
    def plan(self, waypoints: Sequence[Waypoint], mode: WaypointMode) -> Plan: ...
    def start_run(
        self,
        waypoints: Sequence[Waypoint],
        mode: WaypointMode,
        client: str,
        path_id: int | None = None,
        closed_loop: bool = False,
    ) -> int: ...
    def abort_run(self, client: str) -> None: ...
    def estop(self, client: str) -> None: ...
    def clear_estop(self, client: str) -> None: ...
    def jog(self, vx: float, vy: float, wz: float, client: str) -> None: ...
    def jog_limits(self) -> MotionParams: ...
    def open_session(self, info: ClientInfo) -> str:
        """Open a control session for ``info``; returns its secret (the ``client`` argument
        of every other method). It holds no control until it takes it."""
        ...

    def close_session(self, client: str) -> None:
        """Forget the session (its secret is refused afterwards); releases its lease."""
        ...

    def owner(self) -> OwnerInfo | None:
        """The lease holder's readable identity and since when; None if free or lapsed."""
        ...

    def take_control(self, client: str) -> None:
        """Take the lease, from its holder if need be (logged). UnknownLease for a bad secret."""
        ...

    def renew_control(self, client: str) -> None:
        """Renew ``client``'s lease if it still holds it; never takes it from another."""
        ...
    def release_control(self, client: str) -> None: ...
    def is_owner(self, client: str) -> bool: ...
    def taken_from(self, client: str) -> Takeover | None:
        """Who took control from ``client`` and when, while that takeover is the reason it
        does not hold control; None otherwise."""
        ...

    def list_runs(self, limit: int = 50) -> Sequence[RunSummary]: ...
    def run_trace(self, run_id: int) -> RunTrace: ...
    def list_paths(self) -> Sequence[PathInfo]: ...
    def save_path(
        self, name: str, waypoints: Sequence[Waypoint], client: str, path_id: int | None = None
    ) -> PathInfo: ...
    def load_path(self, path_id: int) -> PathInfo: ...
    def active_params(self) -> ParamSetInfo: ...
    def list_param_sets(self) -> Sequence[ParamSetInfo]: ...
    def save_params(self, params: MotionParams, name: str, client: str) -> ParamSetInfo: ...
    def activate_params(self, param_set_id: int, client: str) -> None: ...
    def api_base_url(self) -> str: ...
    def jog_socket_url(self, client: str) -> str:
        """``ws://host:port/api/jog?lease=…``: the jog socket of this session."""
        ...

    def pad_url(self, client: str) -> str:
        """URL of the on-screen joystick page (served by the API) for this session."""
        ...

    def export_url(self, run_id: int, fmt: str) -> str: ...
    def calibration_executors(self) -> Sequence[str]:
        """The executors a calibration may run on, the default first: ``("virtual", "live")``
        with ``--robot sim`` (the simulator's virtual clock; the console's robot in real time),
        ``("live",)`` with ``--robot serial``."""
        ...

    def start_calibration(self, config: Mapping[str, Any], client: str) -> int:
        """Start the Table I loop (config keys: experiments, repeat, max_iterations,
        threshold_cm, threshold_deg, seed, executor: one of :meth:`calibration_executors`);
        returns the job id. Busy if one runs already or (``"live"``) there is no measured
        pose; Rejected for a bad key or an executor this console does not offer."""
        ...

    def calibration(self, job_id: int | None = None) -> dict[str, Any] | None:
        """A job as JSON (the newest if ``job_id`` is None): ``id``, ``status`` (running,
        converged, stable, max_iterations, aborted, failed), ``progress`` (iteration,
        max_iterations, stage, runs_done, runs_max, message, residual_m, residual_deg,
        params), ``history`` (one point per iteration: residual_m, residual_deg, params),
        ``result`` (with ``diff``: name, old, new, sigma, change_pct; ``new_param_set_id``),
        ``decision`` (None, accepted, rejected), ``error``."""
        ...

    def cancel_calibration(self, job_id: int, client: str) -> None: ...
    def decide_calibration(self, job_id: int, accept: bool, client: str) -> None:
        """Accept (activate the new parameter set) or reject it."""
        ...

    def camera_frame(self) -> npt.NDArray[np.uint8] | None:
        """The newest camera frame with detections (RGB, small), or None without a camera."""
        ...

    # -- faults and the event log (helper D; implemented in server/console/events.py) -------
    def fault(self) -> FaultInfo | None:
        """Why the robot cannot move now (controller FAULT or ESTOP, e-stop latched, link not
        connected), or None when nothing is wrong."""
        ...

    def clear_fault(self, client: str) -> None:
        """Clear a latched controller fault (owner only): the controller goes to DISARMED and
        the next run or jog arms it again. Busy if the link is down or the fault persists."""
        ...

    def events(self, limit: int = 50) -> Sequence[EventInfo]:
        """The newest ``limit`` link, fault, e-stop and ownership events, newest first."""
        ...


@dataclass(frozen=True, slots=True)
class FaultInfo:
    """Why the robot is stopped. ``flags`` are the controller's latched fault names (``LINK``,
    ``ESTOP``, ``OVERCURRENT``, ...); ``link`` and ``controller`` as in :class:`ConsoleStatus`;
    ``since_s`` is the UNIX time (s) the console first saw this fault; ``clearable`` says
    whether :meth:`RobotService.clear_fault` can clear it (a latched controller fault or
    e-stop on a live link)."""

    flags: tuple[str, ...]
    link: str
    controller: str | None
    estopped: bool
    since_s: float
    message: str
    clearable: bool


@dataclass(frozen=True, slots=True)
class EventInfo:
    """One entry of the event log: ``t_s`` UNIX time (s), ``kind`` one of ``link_up``,
    ``link_down``, ``fault``, ``estop``, ``estop_clear``, ``ownership``; ``text`` a one-line
    summary for the operator."""

    event_id: int
    t_s: float
    kind: str
    run_id: int | None
    text: str
