"""The robot-service Protocol the page talks to. ``server/`` implements it; ``web/`` never
imports FastAPI or the server. Every method is thread-safe (viser callbacks run in a pool).

``client`` arguments are opaque client keys such as ``"viser-3"``; ownership (the control
lease) is per key. Methods that change state raise :class:`ServiceError` subclasses with a
message fit for the operator.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from planner.geometry import DriveGeometry
from planner.params import MotionParams
from planner.plan import Plan, WaypointMode
from planner.state import Pose2D
from planner.waypoints import Waypoint

FloatArray = npt.NDArray[np.float64]


class ServiceError(Exception):
    """Base class; ``str(exc)`` is shown to the operator."""


class NotOwner(ServiceError):
    """The client does not hold the control lease."""


class Busy(ServiceError):
    """A run is already in progress, or the robot is e-stopped/faulted."""


class Rejected(ServiceError):
    """Invalid input (the message names the field, the value and the rule)."""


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
    """What the page needs from the console. Implemented by ``server.service.ConsoleService``."""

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
    def owner(self) -> str | None: ...
    def take_control(self, client: str) -> None: ...
    def renew_control(self, client: str) -> None:
        """Renew ``client``'s lease if it still holds it; never takes it from another."""
        ...
    def release_control(self, client: str) -> None: ...
    def is_owner(self, client: str) -> bool: ...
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
        """``ws://host:port/api/jog?client=…&key=…``: a socket URL bound to this client key."""
        ...

    def pad_url(self, client: str) -> str:
        """URL of the on-screen joystick page (served by the API) bound to this client key."""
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
