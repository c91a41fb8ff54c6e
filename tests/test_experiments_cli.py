"""``omniball calibrate`` and ``omniball experiment`` end to end on the simulated atom robot:
calibration from the factory defaults, then the paper's experiments open and closed loop."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
from pathlib import Path
from typing import Any

import pytest
from omniball.drivers.sim.truth import truth_preset
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import DriveGeometry, preset
from omniball.planner.params import ATOM_GEN2, MotionParams
from omniball.planner.tracking import TrackingGains
from omniball.server.cli import main
from omniball.server.lab.executors import log_from_samples
from omniball.server.lab.experiments import EXPERIMENTS, PAPER
from omniball.server.lab.robot_model import RobotModel, model_from_json, model_to_json
from omniball.server.storage import Provenance, RunKind, open_database

ATOM = truth_preset("atom")


def cli_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert isinstance(out, dict)
    return out


def _rel_errors(params: MotionParams) -> dict[str, float]:
    got, want = params.to_json(), ATOM.limits.to_json()
    return {f"{d}.{k}": got[d][k] / v - 1.0 for d in want for k, v in want[d].items()}


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    db = tmp_path_factory.mktemp("cal") / "omniball.db"
    # A module fixture cannot use capsys: catch stdout directly.
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(
            ["calibrate", "--db", str(db), "--repeat", "2", "--probe-repeat", "3", "--accept", "--json"]
        )
    assert code == 0
    return db, json.loads(buf.getvalue())


def test_calibration_recovers_every_limit_within_5_percent_in_3_iterations(
    calibrated: tuple[Path, dict[str, Any]],
) -> None:
    db_path, result = calibrated
    assert result["outcome"] in ("converged", "stable") and len(result["iterations"]) <= 3
    errors = _rel_errors(MotionParams.from_json(result["new_params"]))
    assert max(abs(e) for e in errors.values()) <= 0.05, errors
    assert max(abs(e) for e in _rel_errors(ATOM_GEN2).values()) > 0.08  # the defaults were off
    assert result["decision"] == "accepted"
    with open_database(db_path) as db:
        active = db.active_param_set()
        assert active is not None and active.id == result["new_param_set_id"]
        assert active.provenance is Provenance.CALIBRATION and active.calibration_id == result["session_id"]
        assert db.get_calibration_session(result["session_id"]).report["decision"] == "accepted"
        assert "drive" in active.params and "tracking" in active.params
    diff = {c["name"]: c for c in result["diff"]}
    assert diff["linear.max_speed_m_s"]["old"] == ATOM_GEN2.linear.max_speed
    assert diff["linear.max_speed_m_s"]["sigma"] > 0.0


def test_calibration_separates_every_ball_gain(calibrated: tuple[Path, dict[str, Any]]) -> None:
    # The spin and heading drifts split front from rear and left from right (the per-DOF
    # gains alone give the side pair and the front/rear mean only).
    balls = {b["name"]: b["gain_duty_per_m_s"] for b in calibrated[1]["new_params"]["drive"]["balls"]}
    for b in ATOM.geometry.balls:
        assert balls[b.name] == pytest.approx(b.gain_duty_per_m_s, rel=0.01), (b.name, balls)


def _paper_checks(name: str, out: dict[str, Any]) -> None:
    mean_abs_heading = out["mean_abs_heading_error_deg"]
    if name == "rotate90":
        assert mean_abs_heading <= PAPER["rotate90"]["heading_deg"][0]
        # With the front/rear gains apart the spin was a 2.3 cm circle; calibrated, well under 1 cm.
        assert out["position_error_m"]["mean"] <= 0.01
    elif name == "line3m":
        assert out["position_error_m"]["mean"] * 100 <= PAPER["line3m"]["position_cm"][0]
    else:
        assert mean_abs_heading <= PAPER["lpath"]["heading_deg"][0]
        mean_abs_y = sum(abs(r["y_error_m"]) for r in out["runs"]) / len(out["runs"])
        assert mean_abs_y * 100 <= PAPER["lpath"]["y_error_cm"][0]


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_after_calibration_open_loop_errors_are_at_or_below_the_papers(
    calibrated: tuple[Path, dict[str, Any]], capsys: pytest.CaptureFixture[str], name: str
) -> None:
    db_path, result = calibrated
    out = cli_json(capsys, "experiment", name, "--db", str(db_path), "--repeat", "5", "--seed", "100")
    assert out["param_set_id"] == result["new_param_set_id"] and out["repeat"] == 5
    _paper_checks(name, out)
    with open_database(db_path) as db:
        run = db.get_run(out["runs"][0]["run_id"])
        assert run.kind is RunKind.EXPERIMENT and run.meta["experiment"] == name
        log = log_from_samples(db.load_samples(run.id)).run_log()
        assert log.t_meas_s.shape[0] > 50  # every camera frame of the run, once


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_after_calibration_closed_loop_ends_within_2_cm_and_1_degree(
    calibrated: tuple[Path, dict[str, Any]], capsys: pytest.CaptureFixture[str], name: str
) -> None:
    out = cli_json(capsys, "experiment", name, "--db", str(calibrated[0]), "--repeat", "2", "--closed-loop")
    assert out["closed_loop"] is True
    for run in out["runs"]:
        assert run["position_error_m"] <= 0.02 and abs(run["heading_error_deg"]) <= 1.0


def test_factory_defaults_miss_like_the_paper(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Uncalibrated, the rotation misses by the paper's 4° or so; the table reports it.
    out = cli_json(capsys, "experiment", "rotate90", "--db", str(tmp_path / "f.db"), "--repeat", "3")
    assert 3.0 < out["mean_abs_heading_error_deg"] < 6.0
    assert main(["experiment", "lpath", "--db", str(tmp_path / "f.db"), "--repeat", "2"]) == 0
    text = capsys.readouterr().out
    assert "mean ± sd" in text and "lpath" in text and "heading 4.5 ± 1.5" in text
    # The planned L path (stop mode) against the same legs turned while driving.
    assert "lpath: planned 10.672 s" in text and "at least 8.211 s" in text and "+30.0 %" in text


def test_any_path_file_or_stored_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    wp = {"waypoints": [{"x_m": 0, "y_m": 0, "heading_deg": 0}, {"x_m": 1, "y_m": 1, "heading_deg": 45}]}
    f = tmp_path / "diag.json"
    f.write_text(json.dumps(wp))
    db_path = tmp_path / "p.db"
    out = cli_json(capsys, "experiment", str(f), "--db", str(db_path), "--repeat", "1", "--preset", "ideal")
    assert out["experiment"] == "diag" and out["position_error_m"]["mean"] < 0.002
    with open_database(db_path) as db:
        stored = db.create_path("diagonal", wp["waypoints"])
    out = cli_json(capsys, "experiment", f"path:{stored.path_id}", "--db", str(db_path), "--repeat", "1")
    assert out["experiment"].startswith(f"path {stored.path_id} v1")
    assert math.isfinite(out["heading_error_deg"]["mean"])


def test_calibrate_without_accept_leaves_the_old_set_active(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db_path = tmp_path / "c.db"
    argv = [
        "calibrate",
        "--db",
        str(db_path),
        "--repeat",
        "1",
        "--max-iterations",
        "1",
        "--experiments",
        "rotate90",
    ]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "stored inactive" in text and "parameter set 1 → 2" in text and "linear.accel_m_s2" in text
    with open_database(db_path) as db:
        active = db.active_param_set()
        assert active is not None and active.provenance is Provenance.FACTORY
        new = db.get_param_set(2)
        assert new.provenance is Provenance.CALIBRATION and not new.active and new.parent_id == 1


def test_parameter_set_json_round_trip_and_errors() -> None:
    geo = preset("diamond-4")
    balls = tuple(
        dataclasses.replace(b, gain_duty_per_m_s=0.6 + 0.01 * i, deadband_duty=0.004)
        for i, b in enumerate(geo.balls)
    )
    model = RobotModel(ATOM.limits, DriveGeometry(geo.name, balls), TrackingGains(1.0, 0.1, 2.0, 0.2), 0.03)
    data = model_to_json(model)
    assert MotionParams.from_json(data) == ATOM.limits  # older readers see only the limits
    back = model_from_json(data, geo)
    assert back.geometry == model.geometry and back.tracking == model.tracking and back.latency_s == 0.03
    assert back.limits.linear.max_speed == pytest.approx(ATOM.limits.linear.max_speed)
    for bad, field in (
        ({**data, "drive": {"balls": [{"name": "middle", "gain_duty_per_m_s": 0.6}]}}, "drive.balls"),
        ({**data, "drive": {"geometry": "x-4"}}, "drive.geometry"),
        ({**data, "drive": {"balls": "front"}}, "drive.balls"),
        ({**data, "tracking": {"kp_lin_1_s": 1.0}}, "tracking.ki_lin_1_s2"),
    ):
        with pytest.raises(InvalidParameter) as info:
            model_from_json(bad, geo)
        assert info.value.field == field


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["experiment", "square"], "experiment = 'square'"),
        (["experiment", "line3m", "--repeat", "0"], "--repeat = 0"),
        (["experiment", "path:999"], "path:999"),
        (["calibrate", "--experiments", "rotate90,square"], "'square' is not one of"),
        (["calibrate", "--threshold-cm", "0"], "--threshold-cm = 0.0"),
        (["calibrate", "--max-iterations", "0"], "--max-iterations = 0"),
        (["experiment", "line3m", "--truth", "missing.json"], "--truth"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    assert main([*argv, "--db", str(tmp_path / "e.db")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
