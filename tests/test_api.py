"""The HTTP API end to end: real uvicorn on 127.0.0.1, a real SQLite file, the simulated robot
behind the firmware emulator on a pty, through the real serial driver."""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.foxglove_util import decoder
from tests.serverproc import ServerProc, start_server, wait_for

ROOT = Path(__file__).resolve().parent.parent


def _example(name: str) -> list[dict[str, float]]:
    data: list[dict[str, float]] = json.loads((ROOT / "examples" / name).read_text())["waypoints"]
    return data


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    srv = start_server(tmp_path_factory.mktemp("api"))
    yield srv
    assert srv.stop() == 0, srv.output()


def _wait_run(srv: ServerProc, run_id: int, timeout_s: float) -> dict[str, object]:
    with srv.client() as c:
        result: dict[str, object] = {}

        def done() -> bool:
            nonlocal result
            result = c.get(f"/api/runs/{run_id}").json()
            return result["status"] != "running"

        assert wait_for(done, timeout_s, 0.1), f"run {run_id} still running"
        return result


def test_status_shape(server: ServerProc) -> None:
    with server.client() as c:
        st = c.get("/api/status").json()
    assert st["link"] == "connected"
    assert st["mode"] == "idle"
    assert st["estopped"] is False
    assert set(st) >= {"controller_state", "pose", "active_run", "owner", "link_stats"}


def test_plan_matches_cli_table(server: ServerProc) -> None:
    with server.client() as c:
        r = c.post("/api/plan", json={"waypoints": _example("line_3m.json")})
    assert r.status_code == 200
    body = r.json()
    seg = body["segments"][0]["linear"]
    assert seg["case"] == "I"
    assert math.isclose(
        body["duration_s"], 1.143 / 0.65 + 1.143 / 0.95 + (3 - 1.143**2 / 1.3 - 1.143**2 / 1.9) / 1.143
    )
    assert len(body["arrays"]["t_s"]) == body["samples"]
    assert len(body["arrays"]["duty"][0]) == 4


def test_l_path_run_end_to_end(server: ServerProc, tmp_path: Path) -> None:
    with server.client(lease=True) as c:
        r = c.post("/api/runs", json={"waypoints": _example("l_path_3x3.json")})
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]
        assert r.json()["status"] == "running"
        # A second run while one is running is refused.
        again = c.post("/api/runs", json={"waypoints": _example("line_3m.json")})
        assert again.status_code == 409
    run = _wait_run(server, run_id, 30.0)
    assert run["status"] == "completed", run
    metrics = run["metrics"]
    assert isinstance(metrics, dict)
    for key in (
        "final_position_error_m",
        "final_heading_error_deg",
        "rms_position_error_m",
        "max_position_error_m",
        "duration_s",
        "planned_duration_s",
    ):
        assert key in metrics
    # Open loop: the duty stream lasts as long as the plan (to a loop period or two).
    assert abs(metrics["duration_s"] - metrics["planned_duration_s"]) < 0.05
    assert metrics["recorded_s"] > metrics["duration_s"]  # the settling tail is recorded too
    # The simulated atom robot is open loop: the error is real but bounded.
    assert 0.0 < metrics["final_position_error_m"] < 1.0
    with server.client() as c:
        samples = c.get(f"/api/runs/{run_id}/samples").json()
        n = samples["count"]
        # 100 Hz for ~10.7 s plus settling.
        assert n >= int(metrics["planned_duration_s"] * 100 * 0.95)
        meas = [v for v in samples["data"]["meas_x_m"] if v is not None]
        assert len(meas) > n * 0.8
        assert max(samples["data"]["plan_y_m"][i] or 0.0 for i in range(n)) == pytest.approx(3.0, abs=1e-6)
        csv_text = c.get(f"/api/runs/{run_id}/export", params={"format": "csv"}).text
        lines = csv_text.strip().splitlines()
        assert lines[0].split(",")[0] == "t_s"
        assert len(lines) == n + 1
        blob = c.get(f"/api/runs/{run_id}/export", params={"format": "mcap"}).content
    reader = make_reader(io.BytesIO(blob))
    topics: dict[str, int] = {}
    for schema, channel, message in reader.iter_messages():
        topics[channel.topic] = topics.get(channel.topic, 0) + 1
        if channel.topic == "/pose/planned":
            assert schema is not None and schema.name == "foxglove.PoseInFrame"
            pose = decoder(channel.message_encoding, schema.name, schema.data)(message.data)
            assert pose.frame_id == "world"
    assert set(topics) == {
        "/tf", "/pose/planned", "/pose/measured", "/scene",
        "/cmd/twist", "/cmd/duty", "/telemetry", "/run/events",
    }  # fmt: skip
    assert topics["/cmd/duty"] == n and topics["/cmd/twist"] == n and topics["/telemetry"] == n
    assert topics["/tf"] == topics["/pose/planned"] + topics["/pose/measured"]
    meta = {m.name: m.metadata for m in make_reader(io.BytesIO(blob)).iter_metadata()}
    assert "parameters" in meta["omniball.run"] and "waypoints" in meta["omniball.run"]


def test_estop_mid_run_latches(server: ServerProc) -> None:
    with server.client(lease=True) as c, server.client() as someone_else:
        run_id = c.post("/api/runs", json={"waypoints": _example("line_3m.json")}).json()["id"]
        # Mid-run: the robot is being driven.
        assert wait_for(lambda: any(abs(d) > 0.05 for d in c.get("/api/status").json()["duty"]), 5.0)
        # E-stop needs no lease: a client that does not hold control stops the robot.
        assert someone_else.post("/api/estop", json={}).status_code == 200
        st = c.get("/api/status").json()
        assert st["estopped"] is True
        assert all(d == 0.0 for d in st["duty"])
        run = _wait_run(server, run_id, 5.0)
        assert run["status"] == "estopped"
        # Latched: a new run is refused until the e-stop is cleared.
        assert c.post("/api/runs", json={"waypoints": _example("line_3m.json")}).status_code == 409
        assert wait_for(lambda: c.get("/api/status").json()["controller_state"] == "ESTOP", 2.0)
        assert c.post("/api/estop/clear").status_code == 200
        assert c.get("/api/status").json()["estopped"] is False
        events = [e["kind"] for e in c.get("/api/events").json()]
        assert "estop" in events and "estop_clear" in events


BAD_INPUTS = [
    ("/api/plan", {"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}]}, "waypoints"),
    (
        "/api/plan",
        {"waypoints": [{"x_m": 0, "y_m": 0}, {"x_m": 1, "y_m": 0, "heading_deg": 0}]},
        "heading_deg",
    ),
    (
        "/api/plan",
        {"waypoints": [{"x_m": 1e9, "y_m": 0, "heading_deg": 0}, {"x_m": 1, "y_m": 0, "heading_deg": 0}]},
        "x_m",
    ),
    (
        "/api/plan",
        {"waypoints": [{"x_m": "a", "y_m": 0, "heading_deg": 0}, {"x_m": 1, "y_m": 0, "heading_deg": 0}]},
        "x_m",
    ),
    ("/api/plan", {"waypoints": _example("line_3m.json"), "mode": "zigzag"}, "mode"),
    (
        "/api/plan",
        {
            "waypoints": _example("line_3m.json"),
            "params": {
                "linear": {"max_speed_m_s": -1, "accel_m_s2": 1, "decel_m_s2": 1},
                "angular": {"max_speed_deg_s": 1, "accel_deg_s2": 1, "decel_deg_s2": 1},
            },
        },
        "max_speed_m_s",
    ),
    ("/api/runs", {}, "waypoints"),
    ("/api/paths", {"name": "", "waypoints": _example("line_3m.json")}, "name"),
    ("/api/params", {"name": "x", "params": {"linear": {}}}, "linear"),
]


@pytest.mark.parametrize(("url", "body", "field"), BAD_INPUTS)
def test_bad_input_names_the_field(server: ServerProc, url: str, body: object, field: str) -> None:
    with server.client(lease=True) as c:
        before = (
            len(c.get("/api/runs").json()),
            len(c.get("/api/paths").json()),
            len(c.get("/api/params").json()),
        )
        r = c.post(url, json=body)
        after = (
            len(c.get("/api/runs").json()),
            len(c.get("/api/paths").json()),
            len(c.get("/api/params").json()),
        )
    assert r.status_code == 422, r.text
    assert field in r.text
    assert before == after  # nothing written


def test_nan_and_malformed_json_rejected(server: ServerProc) -> None:
    with server.client(lease=True) as c:
        nan = (
            '{"waypoints": [{"x_m": NaN, "y_m": 0, "heading_deg": 0},'
            ' {"x_m": 1, "y_m": 0, "heading_deg": 0}]}'
        )
        r = c.post("/api/plan", content=nan, headers={"content-type": "application/json"})
        assert r.status_code == 422 and "x_m" in r.text
        r = c.post("/api/plan", content="{not json", headers={"content-type": "application/json"})
        assert r.status_code == 422
        assert c.get("/api/runs/999999").status_code == 404
        assert c.get("/api/runs/999999/export?format=csv").status_code == 404
        assert c.get("/api/runs/1/export?format=pdf").status_code == 422
        assert c.post("/api/runs", json={"path_id": 424242}).status_code == 404
        assert c.post("/api/params/424242/activate").status_code == 404


def test_paths_and_params_versioning(server: ServerProc) -> None:
    with server.client(lease=True) as c:
        p = c.post("/api/paths", json={"name": "line", "waypoints": _example("line_3m.json")}).json()
        assert p["version"] == 1
        q = c.put(
            f"/api/paths/{p['id']}", json={"name": "line", "waypoints": _example("l_path_3x3.json")}
        ).json()
        assert q["id"] == p["id"] and q["version"] == 2
        assert c.get(f"/api/paths/{p['id']}").json()["version"] == 2
        active = [ps for ps in c.get("/api/params").json() if ps["active"]]
        assert len(active) == 1
        new = c.post(
            "/api/params",
            json={
                "name": "slower",
                "params": {
                    "linear": {"max_speed_m_s": 0.8, "accel_m_s2": 0.5, "decel_m_s2": 0.7},
                    "angular": {"max_speed_deg_s": 90, "accel_deg_s2": 40, "decel_deg_s2": 80},
                },
            },
        ).json()
        assert new["provenance"] == "manual" and new["parent_id"] == active[0]["id"] and not new["active"]
        c.post(f"/api/params/{new['id']}/activate")
        sets = c.get("/api/params").json()
        assert [ps["id"] for ps in sets if ps["active"]] == [new["id"]]
        # The original is unchanged (immutable versions).
        orig = next(ps for ps in sets if ps["id"] == active[0]["id"])
        assert orig["params"] == active[0]["params"]
        c.post(f"/api/params/{active[0]['id']}/activate")
        assert c.delete(f"/api/paths/{p['id']}").status_code == 204
        assert c.get(f"/api/paths/{p['id']}").status_code in (200, 404)


def test_ownership_lease(server: ServerProc) -> None:
    with server.client(lease=True, name="bob") as bob, server.client() as c:
        r = c.post("/api/control", json={"takeover": True, "name": "alice"})
        assert r.json()["owner"]["label"] == "API client alice (127.0.0.1)"
        r = bob.post("/api/paths", json={"name": "x", "waypoints": _example("line_3m.json")})
        assert r.status_code == 409 and "alice" in r.text
        # E-stop is always allowed; take back control for the other tests.
        back = bob.post("/api/control", json={"takeover": True}).json()
        assert back["owner"]["label"] == "API client bob (127.0.0.1)"
        kinds = [e for e in c.get("/api/events").json() if e["kind"] == "ownership"]
        assert any(e["detail"].get("why") == "takeover" for e in kinds)
