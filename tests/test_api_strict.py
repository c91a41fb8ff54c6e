"""Strict input at the API edge, through the real server: what schemathesis and the adversarial
trial found (issue 12). Ids outside [1, 2^63) are a 422 naming the field, never a 500; numbers
and booleans must be JSON numbers and booleans; headings are stored in (-180°, 180°]; a lone
surrogate is a 422; a refused request writes nothing; a 405 lists every method of the path."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from omniball.planner.geometry import PRESETS
from omniball.server.http.models import Experiment, GeometryPreset
from omniball.server.lab.experiments import EXPERIMENTS
from omniball.web.editing import EditRefused, normalize_heading_deg, parse_number, validate_waypoint

from tests.serverproc import ServerProc, start_server

BIG = 2**63
#: (entered, stored) headings in degrees.
HEADINGS = [(1e6, -80.0), (540.0, 180.0), (-180.0, 180.0), (190.0, -170.0), (-190.0, 170.0), (720.5, 0.5)]
WP = [{"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}, {"x_m": 1.0, "y_m": 0.0, "heading_deg": 0.0}]
PARAMS = {
    "linear": {"max_speed_m_s": 0.5, "accel_m_s2": 0.5, "decel_m_s2": 0.5},
    "angular": {"max_speed_deg_s": 90.0, "accel_deg_s2": 90.0, "decel_deg_s2": 90.0},
}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    srv = start_server(tmp_path_factory.mktemp("strict"), timeout_s=120.0)
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def op(server: ServerProc) -> Iterator[httpx.Client]:
    with server.client(lease=True, name="strict") as c:
        yield c


def _loc(r: httpx.Response) -> list[Any]:
    assert r.status_code == 422, (r.status_code, r.text)
    loc: list[Any] = r.json()["detail"][0]["loc"]
    return loc


@pytest.mark.parametrize("bad", ["0", "-1", str(BIG), str(2**64)])
@pytest.mark.parametrize(
    ("method", "url", "field"),
    [
        ("GET", "/api/paths/{}", "path_id"),
        ("PUT", "/api/paths/{}", "path_id"),
        ("DELETE", "/api/paths/{}", "path_id"),
        ("POST", "/api/params/{}/activate", "param_set_id"),
        ("GET", "/api/runs/{}", "run_id"),
        ("GET", "/api/runs/{}/samples", "run_id"),
        ("GET", "/api/runs/{}/export", "run_id"),
        ("POST", "/api/runs/{}/abort", "run_id"),
        ("GET", "/api/calibrations/{}", "job_id"),
    ],
)
def test_ids_out_of_range_are_422_naming_the_field(
    op: httpx.Client, method: str, url: str, field: str, bad: str
) -> None:
    body = {"name": "p", "waypoints": WP} if method == "PUT" else None
    r = op.request(method, url.format(bad), json=body)
    assert _loc(r) == ["path", field]


@pytest.mark.parametrize("path_id", [0, -5, BIG, 2**64])
def test_body_id_out_of_range_is_422(op: httpx.Client, path_id: int) -> None:
    assert _loc(op.post("/api/runs", json={"path_id": path_id})) == ["body", "path_id"]


@pytest.mark.parametrize(
    ("field", "value"),
    [("x_m", "1"), ("x_m", True), ("y_m", "0"), ("heading_deg", False), ("heading_deg", "90")],
)
def test_numbers_must_be_json_numbers(op: httpx.Client, field: str, value: object) -> None:
    wp = [dict(WP[0], **{field: value}), WP[1]]
    before = len(op.get("/api/paths").json())
    loc = ["body", "waypoints", 0, field]
    assert _loc(op.post("/api/paths", json={"name": "lax", "waypoints": wp})) == loc
    assert _loc(op.post("/api/plan", json={"waypoints": wp})) == loc
    assert len(op.get("/api/paths").json()) == before


@pytest.mark.parametrize("value", ["yes", "true", 1, 0])
def test_booleans_must_be_json_booleans(op: httpx.Client, value: object) -> None:
    before = op.get("/api/params").json()
    r = op.post("/api/params", json={"name": "lax", "params": PARAMS, "activate": value})
    assert _loc(r) == ["body", "activate"]
    assert op.get("/api/params").json() == before  # nothing stored, nothing activated
    assert _loc(op.post("/api/plan", json={"waypoints": WP, "samples": value})) == ["body", "samples"]


def test_integral_float_is_an_integer_but_text_is_not(op: httpx.Client) -> None:
    assert _loc(op.post("/api/runs", json={"path_id": "1"})) == ["body", "path_id"]
    assert _loc(op.post("/api/runs", json={"path_id": 1.5})) == ["body", "path_id"]
    assert op.post("/api/runs", json={"path_id": 987654.0}).status_code == 404  # JSON integer: no such path


@pytest.mark.parametrize(
    ("entered", "stored"),
    HEADINGS,
)
def test_headings_are_stored_normalised(op: httpx.Client, entered: float, stored: float) -> None:
    wp = [WP[0], dict(WP[1], heading_deg=entered)]
    path = op.post("/api/paths", json={"name": f"h{entered}", "waypoints": wp})
    assert path.status_code == 201, path.text
    for got in (path.json(), op.get(f"/api/paths/{path.json()['id']}").json()):
        assert got["waypoints"][1]["heading_deg"] == pytest.approx(stored, abs=1e-9)
        assert -180.0 < got["waypoints"][1]["heading_deg"] <= 180.0 + 1e-9


def test_a_lone_surrogate_is_a_422_not_a_500(op: httpx.Client) -> None:
    wp = '[{"x_m": 0, "y_m": 0, "heading_deg": 0}, {"x_m": 1, "y_m": 0, "heading_deg": 0}]'
    headers = {"Content-Type": "application/json"}
    for body, loc, shown in (
        ('{"name": "a\\ud800b", "waypoints": ' + wp + "}", ["body", "name"], "a\\ud800b"),
        # pydantic refuses the key itself (the body is no valid string mapping)
        ('{"name": "ok", "waypoints": ' + wp + ', "\\udfff": 1}', ["body"], "\\udfff"),
    ):
        r = op.post("/api/paths", content=body.encode(), headers=headers)
        assert _loc(r) == loc
        assert r.json()["detail"][0]["input"] == shown
    params = str(PARAMS).replace("'", '"')
    r = op.post("/api/params", content='{"name": "\\ud800", "params": ' + params + "}", headers=headers)
    assert _loc(r) == ["body", "name"]


@pytest.mark.parametrize("name", [" ", "\x0c", "\x1c\t"])
def test_blank_names_are_refused_by_the_schema(op: httpx.Client, name: str) -> None:
    assert _loc(op.post("/api/paths", json={"name": name, "waypoints": WP})) == ["body", "name"]


def test_run_needs_exactly_one_source(op: httpx.Client) -> None:
    for body in ({}, {"waypoints": WP, "path_id": 1}, {"waypoints": None}, {"path_id": None}):
        assert _loc(op.post("/api/runs", json=body)) == ["body"]


def test_deleted_path_is_gone(op: httpx.Client) -> None:
    pid = op.post("/api/paths", json={"name": "gone", "waypoints": WP}).json()["id"]
    assert op.delete(f"/api/paths/{pid}").status_code == 204
    for r in (
        op.get(f"/api/paths/{pid}"),
        op.put(f"/api/paths/{pid}", json={"name": "back", "waypoints": WP}),
        op.delete(f"/api/paths/{pid}"),
        op.post("/api/runs", json={"path_id": pid}),
    ):
        assert r.status_code == 404, (r.request.method, r.text)


@pytest.mark.parametrize(
    ("url", "allow"),
    [
        ("/api/paths", "GET, POST"),
        ("/api/paths/1", "GET, PUT, DELETE"),
        ("/api/control", "POST, DELETE"),
        ("/api/runs", "GET, POST"),
        ("/api/status", "GET"),
    ],
)
def test_405_allows_every_method_of_the_path(server: ServerProc, url: str, allow: str) -> None:
    with server.client() as c:
        for method in ("OPTIONS", "TRACE", "PATCH"):
            r = c.request(method, url)
            assert r.status_code == 405
            assert r.headers["allow"] == allow
            assert r.headers["content-type"] == "application/json"


def test_calibration_body_and_decision_are_typed(op: httpx.Client) -> None:
    assert _loc(op.post("/api/calibrations", json={"repeat": "2"})) == ["body", "repeat"]
    assert _loc(op.post("/api/calibrations", json={"geometry": "hexagon"})) == ["body", "geometry"]
    assert _loc(op.post("/api/calibrations/1/maybe")) == ["path", "decision"]


def test_export_declares_its_content_types(server: ServerProc) -> None:
    doc = httpx.get(server.base + "/openapi.json", timeout=120.0).json()
    content = doc["paths"]["/api/runs/{run_id}/export"]["get"]["responses"]["200"]["content"]
    assert set(content) == {"text/csv", "application/octet-stream"}
    assert doc["components"]["securitySchemes"]["ControlLease"]["name"] == "X-Control-Lease"


def test_literals_match_the_experiments_and_presets() -> None:
    assert set(Experiment.__args__) == set(EXPERIMENTS)
    assert set(GeometryPreset.__args__) == set(PRESETS)


@pytest.mark.parametrize(
    ("entered", "shown"),
    [(0.0, 0.0), (180.0, 180.0), (-180.0, 180.0), (360.0, 0.0), (-540.0, 180.0), (1e4, 280.0 - 360.0)],
)
def test_page_heading_normalised_where_it_enters(entered: float, shown: float) -> None:
    assert normalize_heading_deg(entered) == pytest.approx(shown, abs=1e-12)
    wp = validate_waypoint(0.0, 0.0, entered, 10.0)
    assert math.degrees(wp.heading_rad) == pytest.approx(shown, abs=1e-9)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, "1", True, None])
def test_page_refuses_non_numbers(bad: object) -> None:
    with pytest.raises(EditRefused, match="heading_deg"):
        validate_waypoint(0.0, 0.0, bad, 10.0)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("typed", "why"),
    [
        ("1e400", "a finite number"), ("nan", "a finite number"), ("-inf", "a finite number"),
        ("abc", "a number"), ("", "a number"), ("1,5", "a number"),
    ],
)  # fmt: skip
def test_page_number_fields_refuse_what_is_no_finite_number(typed: str, why: str) -> None:
    with pytest.raises(EditRefused, match=f"waypoints\\[0\\].heading_deg = {typed!r}: must be {why}"):
        parse_number(typed, "waypoints[0].heading_deg")


@pytest.mark.parametrize(("typed", "value"), [("1.5", 1.5), (" -2e-1 ", -0.2), ("540", 540.0), ("0", 0.0)])
def test_page_number_fields_read_numbers(typed: str, value: float) -> None:
    assert parse_number(typed, "x_m") == value
