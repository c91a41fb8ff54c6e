"""Request bodies and path ids of the HTTP API. Strict at the edge: a number is a JSON number
(``"1"`` and ``true`` are refused), a boolean a JSON boolean, every float finite and bounded,
every id in [1, 2^63), a name valid Unicode (no lone surrogate), a heading stored in
(-180°, 180°]. Errors are 422 with the field's location, FastAPI's standard shape."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import Path
from omniball.web.editing import normalize_heading_deg
from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, model_validator

#: Largest id + 1: SQLite's INTEGER is a signed 64-bit number.
ID_LIMIT = 2**63


def _valid_unicode(text: str) -> str:
    # A lone surrogate ("\ud800" in JSON) is no character: it cannot be stored or printed.
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise ValueError(f"character {exc.start} is a lone surrogate, not a character") from None
    return text


def _json_integer(value: object) -> object:
    # A JSON integer may be written 32.0 (JSON Schema counts it an integer); "32" and true are not.
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


#: Makes an ``int`` field take an integer as JSON Schema has it: 3 or 3.0, never "3", true or
#: 3.5. It goes after the Field of the bounds, so they stay in the OpenAPI document.
JSON_INT = BeforeValidator(_json_integer)

Coord = Annotated[float, Field(allow_inf_nan=False, ge=-1.0e4, le=1.0e4)]
#: Any finite heading within ±10^6 degrees, kept as the same direction in (-180°, 180°].
Heading = Annotated[
    float, Field(allow_inf_nan=False, ge=-1.0e6, le=1.0e6), AfterValidator(normalize_heading_deg)
]
Positive = Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=1.0e4)]
#: An angular limit: at least 1e-9 (degrees; a subnormal one would be 0 in radians).
PositiveDeg = Annotated[float, Field(allow_inf_nan=False, ge=1.0e-9, le=1.0e4)]
#: A record's name: at least one character that is not white space in Python's or the regex
#: engine's sense (the service refuses a blank name).
Name = Annotated[
    str, Field(min_length=1, max_length=200, pattern=r"[^\s\x1c-\x1f\x85]"), AfterValidator(_valid_unicode)
]
#: A stored record's id in a body.
IdField = Annotated[int, Field(ge=1, lt=ID_LIMIT), JSON_INT]
#: A stored record's id in the path: 422 naming it when not in [1, 2^63).
RecordId = Annotated[int, Path(ge=1, lt=ID_LIMIT, description="a stored record's id, in [1, 2^63)")]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class WaypointIn(_Strict):
    x_m: Coord
    y_m: Coord
    heading_deg: Heading


class LinearIn(_Strict):
    max_speed_m_s: Positive
    accel_m_s2: Positive
    decel_m_s2: Positive


class AngularIn(_Strict):
    max_speed_deg_s: PositiveDeg
    accel_deg_s2: PositiveDeg
    decel_deg_s2: PositiveDeg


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


_SOURCES = ("waypoints", "path_id")


def _one_source(schema: dict[str, Any]) -> None:
    # The document says what the validator does: exactly one of the two, and not null.
    props = schema["properties"]
    for key in _SOURCES:
        title = props[key].get("title")
        props[key] = next(s for s in props[key]["anyOf"] if s.get("type") != "null") | {"title": title}
    schema["oneOf"] = [{"required": [key]} for key in _SOURCES]


class RunRequest(_Strict):
    """Exactly one of ``waypoints`` (the path itself) or ``path_id`` (a stored path)."""

    model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra=_one_source)

    waypoints: Waypoints | None = None
    path_id: IdField | None = None
    mode: Literal["stop", "blend"] = "stop"
    closed_loop: bool = False

    @model_validator(mode="before")
    @classmethod
    def _exactly_one_source(cls, data: Any) -> Any:
        if isinstance(data, dict):
            given = [key for key in _SOURCES if key in data]
            if len(given) != 1:
                raise ValueError("give exactly one of waypoints or path_id")
            if data[given[0]] is None:
                raise ValueError(f"{given[0]} must not be null")
        return data


class PathIn(_Strict):
    name: Name
    waypoints: Waypoints


class ParamSetIn(_Strict):
    name: Name
    params: ParamsIn
    activate: bool = False


class TakeControl(_Strict):
    """``takeover``: take control from its holder (the API's confirmation); ``name``: how
    status and the event log show this client (default: its User-Agent)."""

    takeover: bool = False
    name: (
        Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9 ._/()+:,@-]+$")] | None
    ) = None


Count = Annotated[int, Field(ge=1, le=100), JSON_INT]
#: ``omniball.server.lab.experiments.EXPERIMENTS`` and ``omniball.planner.geometry.PRESETS``
#: (tests/test_api_strict.py checks they agree).
Experiment = Literal["rotate90", "line3m", "lpath"]
GeometryPreset = Literal["diamond-4", "triangle-3", "x-4"]


class CalibrationIn(_Strict):
    """Every key optional (the defaults of ``omniball calibrate``): ``executor`` (``virtual``:
    the simulator's clock, the default with ``--robot sim``; ``live``: the console's robot),
    the experiments to validate with, repeats per experiment and per probe, the iteration
    limit, the residual thresholds (cm, degrees), the seed, the drive geometry preset and a
    name for the new parameter set."""

    executor: Literal["virtual", "live"] | None = None
    experiments: Annotated[list[Experiment], Field(min_length=1, max_length=10)] | None = None
    repeat: Count | None = None
    probe_repeat: Count | None = None
    max_iterations: Annotated[int, Field(ge=1, le=50), JSON_INT] | None = None
    threshold_cm: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=1000.0)] | None = None
    threshold_deg: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=180.0)] | None = None
    seed: Annotated[int, Field(ge=0, lt=2**31), JSON_INT] | None = None
    geometry: GeometryPreset | None = None
    name: Name | None = None
