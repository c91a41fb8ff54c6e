"""The MCAP export on Foxglove's well-known schemas, read back with the ``mcap`` reader: schema
names, every message decoding, continuous transforms, monotonic timestamps, the scene's
contents at the drive geometry's positions, the run's metadata; and ``runs export --mcap``."""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from omniball.planner.geometry import preset
from omniball.server.foxglove.channels import JSON_CHANNELS
from omniball.server.foxglove.export import run_mcap
from omniball.server.storage import Database, Run, open_database

from tests.foxglove_util import decoder, synthetic_run

ROOT = Path(__file__).resolve().parent.parent
WELL_KNOWN = {
    "/tf": "foxglove.FrameTransform",
    "/pose/measured": "foxglove.PoseInFrame",
    "/pose/planned": "foxglove.PoseInFrame",
    "/scene": "foxglove.SceneUpdate",
}
#: Field names that are not quantities (names, codes, structure); every other one ends in a unit.
UNITLESS = {"link", "controller", "kind", "run_id", "detail"}
UNITS = ("_m", "_s", "_m_s", "_rad_s", "_deg_s", "_ms", "_frac", "_unix_s")
DURATION_S = 30.0


@pytest.fixture(scope="module")
def stored(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Database, Run, Path]]:
    path = tmp_path_factory.mktemp("fxexport") / "runs.db"
    db = open_database(path)
    run = synthetic_run(db, DURATION_S)
    yield db, run, path
    db.close()


def _read(blob: bytes) -> list[tuple[str, str, str, int, Any]]:
    """(topic, schema name, encoding, log time ns, decoded message) in file order."""
    out = []
    decoders: dict[int, Any] = {}
    for schema, channel, message in make_reader(io.BytesIO(blob)).iter_messages(log_time_order=False):
        assert schema is not None, channel.topic
        if channel.id not in decoders:
            decoders[channel.id] = decoder(channel.message_encoding, schema.name, schema.data)
        out.append(
            (
                channel.topic,
                schema.name,
                channel.message_encoding,
                message.log_time,
                decoders[channel.id](message.data),
            )
        )
    return out


@pytest.fixture(scope="module")
def exported(stored: tuple[Database, Run, Path]) -> tuple[bytes, list[tuple[str, str, str, int, Any]]]:
    db, run, _ = stored
    blob = run_mcap(db, run, db.load_samples(run.id), arena_half_size_m=4.0)
    return blob, _read(blob)


def test_schemas_are_foxglove_where_one_fits_and_json_ones_name_units(exported: Any) -> None:
    blob, msgs = exported
    seen = {(topic, name, enc) for topic, name, enc, _, _ in msgs}
    for topic, name in WELL_KNOWN.items():
        assert (topic, name, "protobuf") in seen
    json_topics = {t for t, _, enc, _, _ in msgs if enc == "json"}
    assert json_topics == set(JSON_CHANNELS)
    summary = make_reader(io.BytesIO(blob)).get_summary()
    assert summary is not None
    for schema in summary.schemas.values():
        if schema.encoding == "jsonschema":
            props = json.loads(schema.data)["properties"]
            for field in props:
                assert field in UNITLESS or field.endswith(UNITS), f"{schema.name}.{field} has no unit"
        else:
            assert schema.name.startswith("foxglove."), schema.name


def test_every_message_decodes_and_json_has_its_required_fields(exported: Any) -> None:
    _, msgs = exported
    required = {t: set(s["required"]) for t, s in JSON_CHANNELS.items()}
    counts: dict[str, int] = defaultdict(int)
    for topic, _, enc, _, m in msgs:
        counts[topic] += 1
        if enc == "json":
            assert required[topic] <= set(m), (topic, m)
    rows = int(DURATION_S * 100) + 1
    assert counts["/cmd/duty"] == counts["/cmd/twist"] == counts["/telemetry"] == rows
    assert counts["/pose/planned"] == rows
    assert counts["/pose/measured"] == rows - rows // 10  # every tenth row has no measured pose
    assert counts["/tf"] == counts["/pose/planned"] + counts["/pose/measured"]
    assert counts["/run/events"] == 2
    assert counts["/scene"] == math.ceil(DURATION_S / 10.0 + 1e-9)


def test_timestamps_are_monotonic_and_the_file_is_in_log_time_order(exported: Any, stored: Any) -> None:
    _, msgs = exported
    _, run, _ = stored
    times = [ns for _, _, _, ns, _ in msgs]
    assert times == sorted(times)
    assert times[0] == int(run.started_at * 1e9)
    for topic, _, _, ns, m in msgs:
        if topic in ("/tf", "/pose/planned", "/pose/measured"):
            assert m.timestamp.seconds * 10**9 + m.timestamp.nanos == ns


def _transforms(msgs: list[Any], child: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = [(ns, m) for topic, _, _, ns, m in msgs if topic == "/tf" and m.child_frame_id == child]
    assert rows and all(m.parent_frame_id == "world" for _, m in rows)
    t = np.array([ns for ns, _ in rows]) * 1e-9
    xyz = np.array([(m.translation.x, m.translation.y, m.translation.z) for _, m in rows])
    q = np.array([(m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w) for _, m in rows])
    return t, xyz, q


@pytest.mark.parametrize("child", ["base_link", "planned"])
def test_transforms_are_continuous_unit_quaternions_about_z(exported: Any, child: str) -> None:
    _, msgs = exported
    t, xyz, q = _transforms(msgs, child)
    assert np.all(xyz[:, 2] == 0.0) and np.all(q[:, :2] == 0.0)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    # The synthetic robot moves at 0.21 m/s and turns at 18 °/s; the heading passes ±180°.
    step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    assert step.max() <= 0.21 * np.diff(t).max() * 1.01
    dots = np.sum(q[1:] * q[:-1], axis=1)
    assert dots.min() > math.cos(math.radians(18.0) * np.diff(t).max())  # no sign flip at ±180°
    yaw = 2 * np.arctan2(q[:, 2], q[:, 3])
    assert np.ptp(yaw) > 2 * math.pi  # it did turn past ±180° (unwrapped, not flipped)


def test_planned_transform_is_the_stored_plan(exported: Any, stored: Any) -> None:
    _, msgs = exported
    db, run, _ = stored
    table = db.load_samples(run.id)
    _, xyz, q = _transforms(msgs, "planned")
    assert np.allclose(xyz[:, 0], table.column("plan_x_m")) and np.allclose(
        xyz[:, 1], table.column("plan_y_m")
    )
    yaw = 2 * np.arctan2(q[:, 2], q[:, 3])
    err = np.remainder(yaw - table.column("plan_heading_rad") + math.pi, 2 * math.pi) - math.pi
    assert np.abs(err).max() < 1e-9


def test_scene_has_footprint_balls_path_waypoints_and_arena(exported: Any) -> None:
    _, msgs = exported
    scene = next(m for topic, _, _, _, m in msgs if topic == "/scene")
    ents = {e.id: e for e in scene.entities}
    assert set(ents) == {"robot", "planned_robot", "arena", "waypoints", "path"}
    robot = ents["robot"]
    assert robot.frame_id == "base_link" and robot.frame_locked
    balls = sorted((round(s.pose.position.x, 9), round(s.pose.position.y, 9)) for s in robot.spheres)
    assert balls == sorted((round(b.px_m, 9), round(b.py_m, 9)) for b in preset("diamond-4").balls)
    assert len(robot.cylinders) == 1 and robot.cylinders[0].size.x > 2 * max(abs(x) for x, _ in balls)
    assert ents["planned_robot"].frame_id == "planned"
    arena = ents["arena"].lines[0]
    assert sorted((p.x, p.y) for p in arena.points) == sorted([(-4, -4), (4, -4), (4, 4), (-4, 4)])
    wps = ents["waypoints"]
    assert [t.text for t in wps.texts] == ["0", "1", "2"] and len(wps.arrows) == 3
    assert wps.arrows[1].pose.position.x == pytest.approx(2 * math.cos(2))
    path = ents["path"].lines[0]
    assert 100 < len(path.points) <= 2000
    assert all(math.hypot(p.x, p.y) == pytest.approx(2.0) for p in path.points)


def test_run_records_and_versions_are_mcap_metadata(exported: Any, stored: Any) -> None:
    blob, _ = exported
    _, run, _ = stored
    meta = {m.name: m.metadata for m in make_reader(io.BytesIO(blob)).iter_metadata()}
    r = meta["omniball.run"]
    assert r["run_id"] == str(run.id) and r["kind"] == "experiment" and r["status"] == "completed"
    assert json.loads(r["geometry"])["name"] == "diamond-4"
    assert len(json.loads(r["waypoints"])) == 3
    assert json.loads(r["metrics"]) == {"duration_s": DURATION_S}
    assert float(r["sample_rate_hz"]) == pytest.approx(100.0)
    assert "parameters" in r
    assert set(meta["omniball.versions"]) == {"omniball", "foxglove_sdk", "python"}
    assert meta["omniball.versions"]["foxglove_sdk"].startswith("0.30")


def test_cli_runs_export_mcap_writes_the_same_channels(stored: Any, tmp_path: Path) -> None:
    _, run, db_path = stored
    out = tmp_path / "run.mcap"
    cmd = [sys.executable, "-m", "omniball.server.cli", "runs", "--db", str(db_path), "export", str(run.id)]
    proc = subprocess.run(
        [*cmd, "--mcap", "-o", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {out}" in proc.stdout
    msgs = _read(out.read_bytes())
    assert {t for t, *_ in msgs} == {*WELL_KNOWN, *JSON_CHANNELS}
    assert sum(1 for t, *_ in msgs if t == "/cmd/duty") == int(DURATION_S * 100) + 1


def test_an_export_leaves_no_channel_behind(stored: tuple[Database, Run, Path]) -> None:
    """The SDK keeps every JSON channel in a module registry; an export removes its own (a
    console that exports often would grow by about 60 kB per export otherwise)."""
    import foxglove.channel

    db, run, _ = stored
    table = db.load_samples(run.id)
    run_mcap(db, run, table, arena_half_size_m=4.0)
    before = len(foxglove.channel._channels_by_id)
    for _ in range(3):
        run_mcap(db, run, table, arena_half_size_m=4.0)
    assert len(foxglove.channel._channels_by_id) == before
