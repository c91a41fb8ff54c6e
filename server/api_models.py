"""Request bodies of the HTTP API. Every float is finite and bounded; errors are 422 with
the field's location, FastAPI's standard shape."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

Coord = Annotated[float, Field(allow_inf_nan=False, ge=-1.0e4, le=1.0e4)]
Heading = Annotated[float, Field(allow_inf_nan=False, ge=-1.0e6, le=1.0e6)]
Positive = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=1.0e4)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class WaypointIn(_Strict):
    x_m: Coord
    y_m: Coord
    heading_deg: Heading


class LinearIn(_Strict):
    max_speed_m_s: Positive
    accel_m_s2: Positive
    decel_m_s2: Positive


class AngularIn(_Strict):
    max_speed_deg_s: Positive
    accel_deg_s2: Positive
    decel_deg_s2: Positive


class ParamsIn(_Strict):
    linear: LinearIn
    angular: AngularIn


Waypoints = Annotated[list[WaypointIn], Field(min_length=2, max_length=10_000)]


class PlanRequest(_Strict):
    waypoints: Waypoints
    params: ParamsIn | None = None
    mode: Literal["stop", "blend"] = "stop"
    dt_ms: Annotated[float, Field(allow_inf_nan=False, ge=1.0, le=1000.0)] = 10.0
    samples: bool = True


class RunRequest(_Strict):
    waypoints: Waypoints | None = None
    path_id: Annotated[int, Field(ge=1)] | None = None
    mode: Literal["stop", "blend"] = "stop"
    closed_loop: bool = False


class PathIn(_Strict):
    name: Annotated[str, Field(min_length=1, max_length=200)]
    waypoints: Waypoints


class ParamSetIn(_Strict):
    name: Annotated[str, Field(min_length=1, max_length=200)]
    params: ParamsIn
    activate: bool = False


class TakeControl(_Strict):
    """``takeover``: take control from its holder (the API's confirmation); ``name``: how
    status and the event log show this client (default: its User-Agent)."""

    takeover: bool = False
    name: (
        Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9 ._/()+:,@-]+$")] | None
    ) = None
