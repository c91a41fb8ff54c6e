"""Response bodies of the HTTP API: the OpenAPI document states their shape and FastAPI checks
every answer against it. Units are in the field names; times are UNIX seconds (``*_at``,
``t``) or seconds since the event (``*_s``)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel


class PoseOut(BaseModel):
    x_m: float
    y_m: float
    heading_deg: float


class ActiveRunOut(BaseModel):
    id: int
    kind: str
    elapsed_s: float
    planned_s: float
    planned_pose: PoseOut | None


class LinkStatsOut(BaseModel):
    rtt_ms: float | None
    crc_errors: int
    frames_sent: int
    frames_received: int


class StatusOut(BaseModel):
    """``link``: disconnected | connecting | connected | stale; ``controller_state``: DISARMED |
    ARMED | FAULT | ESTOP or null; ``mode``: idle | run | jog | aborting; duties in [-1, 1]."""

    applied_duty: list[float] | None
    link: str
    controller_state: str | None
    mode: str
    estopped: bool
    pose: PoseOut | None
    duty: list[float]
    active_run: ActiveRunOut | None
    owner: str | None
    owner_since_s: float | None
    link_stats: LinkStatsOut
    last_run_id: int | None
    message: str


class WaypointOut(BaseModel):
    x_m: float
    y_m: float
    heading_deg: float


class PathOut(BaseModel):
    id: int
    version: int
    name: str
    waypoints: list[WaypointOut]
    created_at: float


class ParamSetOut(BaseModel):
    """``params``: the limits as ``omniball`` JSON (``linear``, ``angular`` and the model's extras)."""

    id: int
    name: str
    params: dict[str, Any]
    provenance: str
    calibration_id: int | None
    parent_id: int | None
    created_at: float
    active: bool


class RunOut(BaseModel):
    """``status``: running, or how it ended (completed, completed_with_gaps, aborted, estopped,
    faulted, interrupted). A run with gaps has ``lost_samples`` and ``sample_gaps`` in ``metrics``."""

    id: int
    kind: str
    status: str
    started_at: float
    ended_at: float | None
    path_id: int | None
    path_version: int | None
    param_set_id: int | None
    geometry_id: int | None
    metrics: dict[str, Any]
    meta: dict[str, Any]


class RunStarted(BaseModel):
    id: int
    status: str


class EventOut(BaseModel):
    id: int
    t: float
    kind: str
    run_id: int | None
    detail: dict[str, Any]


class EstopOut(BaseModel):
    estopped: bool
    answered_ms: float | None = None


class ClearedOut(BaseModel):
    estopped: bool


class OwnerOut(BaseModel):
    label: str
    name: str
    kind: str
    address: str | None
    since_s: float


class LeaseOut(BaseModel):
    """``lease``: the session secret to send as header ``X-Control-Lease``."""

    lease: str
    owner: OwnerOut | None


#: The 200 of ``GET /api/runs/{id}/export``: CSV or MCAP, as an attachment.
EXPORT_CONTENT: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "the run's samples: CSV (``format=csv``) or MCAP (``format=mcap``)",
        "content": {
            "text/csv": {"schema": {"type": "string"}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}
class SamplesOut(BaseModel):
    """Stored samples, column-major: ``data`` maps each of ``columns`` to ``count`` values
    (null: NaN, no measurement)."""

    columns: list[str]
    count: int
    data: dict[str, list[float | None]]


class PlanOut(BaseModel):
    """The segment table of ``omniball plan --json``; ``arrays`` (with ``samples: true``): one
    array per quantity over time (``t_s``, ``x_m``, ``y_m``, ``heading_deg``, ``vx_m_s``,
    ``vy_m_s``, ``wz_deg_s``, ``duty`` per motor, ``saturated``)."""

    duration_s: float
    samples: int
    max_abs_pwm: float
    saturated_samples: int
    mode: str
    dt_s: float
    segments: list[dict[str, Any]]
    arrays: dict[str, list[Any]] | None = None
