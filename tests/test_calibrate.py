"""Estimation (``omniball.planner.calibrate``), the update (``omniball.planner.calibrate_update``) and
the iterative loop (``omniball.server.calibration.procedure``) against simulated robots
whose truth the planner never sees."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.drivers.sim.lockstep import LockstepLink
from omniball.drivers.sim.truth import PERFECT_CAMERA, TruthParams, truth_preset
from omniball.planner.calibrate import (
    Dof,
    DofEstimate,
    Estimate,
    NotIdentifiable,
    Phase,
    RunLog,
    estimate_dof,
)
from omniball.planner.calibrate_update import (
    PooledDof,
    ProbeSettings,
    corrected_geometry,
    pool,
    probe_schedule,
)
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import DriveGeometry, mix, preset
from omniball.planner.params import ATOM_GEN2, DofLimits, MotionParams
from omniball.planner.plan import plan_path
from omniball.planner.waypoints import Waypoint
from omniball.server.calibration.config import (
    CalibrationConfig,
    CalibrationProgress,
    Outcome,
    Stage,
    config_from_json,
)
from omniball.server.calibration.procedure import run_calibration
from omniball.server.lab.experiments import EXPERIMENTS
from omniball.server.lab.stream_log import StreamLog
from omniball.server.lab.virtual_clock import execute_open_loop, open_loop_log, stream_schedule
from omniball.server.storage import CalibrationStatus, Provenance, RunKind, open_database

GEO = preset("diamond-4")
ATOM = truth_preset("atom")
NOISELESS = dataclasses.replace(ATOM, slip_sigma=0.0, camera=PERFECT_CAMERA)
HEAVY = TruthParams.from_json(json.loads((Path(__file__).parent / "data" / "truth_heavy.json").read_text()))


def _true_ratio(truth: TruthParams, dof: Dof) -> tuple[float, float]:
    """k and b of the truth for diamond-4, from the plant's physics: forward motion is the
    mean of the side balls' surface speeds, yaw the mean of all four over r."""
    g = {b.name: b.gain_duty_per_m_s for b in truth.geometry.balls}
    db = {b.name: b.deadband_duty for b in truth.geometry.balls}
    names = ("left", "right") if dof is Dof.LINEAR else ("front", "left", "rear", "right")
    k = float(np.mean([0.625 / g[n] for n in names]))
    b = float(np.mean([db[n] / g[n] for n in names])) / (1.0 if dof is Dof.LINEAR else 0.25)
    return k, b


def _probe(truth: TruthParams, dof: Dof, seed: int = 0) -> StreamLog:
    return stream_schedule(probe_schedule(dof, ATOM_GEN2, GEO), LockstepLink(truth, seed=seed))


@pytest.fixture(scope="module")
def noiseless_probes() -> dict[Dof, StreamLog]:
    return {dof: _probe(NOISELESS, dof) for dof in Dof}


@pytest.mark.parametrize("dof", list(Dof))
def test_noise_free_probe_recovers_every_parameter(noiseless_probes: dict[Dof, StreamLog], dof: Dof) -> None:
    e = estimate_dof(noiseless_probes[dof].run_log(), GEO, dof)
    true = NOISELESS.limits.linear if dof is Dof.LINEAR else NOISELESS.limits.angular
    for est, ref in ((e.max_speed, true.max_speed), (e.accel, true.accel), (e.decel, true.decel)):
        assert est is not None
        assert est.value == pytest.approx(ref, rel=0.005)
    k, b = _true_ratio(NOISELESS, dof)
    assert e.speed_ratio is not None and e.speed_ratio.value == pytest.approx(k, rel=0.005)
    assert e.offset is not None and e.offset.value == pytest.approx(b, abs=0.1 * b)
    assert e.gain is not None and e.gain.value == pytest.approx(
        0.625 / k * (1 if dof is Dof.LINEAR else 0.25), rel=0.01
    )
    assert e.latency_s is not None and abs(e.latency_s.value) < 0.015
    assert e.refusals == ()
    assert {p.phase for p in e.phases} == set(Phase)


@pytest.mark.parametrize("dof", list(Dof))
def test_latency_in_the_stamps_is_estimated_and_changes_nothing_else(
    noiseless_probes: dict[Dof, StreamLog], dof: Dof
) -> None:
    log = noiseless_probes[dof].run_log()
    late = RunLog(log.t_cmd_s, log.duty, log.t_meas_s + 0.05, log.x_m, log.y_m, log.heading_rad)
    a, b = estimate_dof(log, GEO, dof), estimate_dof(late, GEO, dof)
    assert a.latency_s is not None and b.latency_s is not None
    assert b.latency_s.value - a.latency_s.value == pytest.approx(0.05, abs=0.002)
    for q in ("max_speed", "accel", "decel", "speed_ratio"):
        assert getattr(b, q).value == pytest.approx(getattr(a, q).value, rel=2e-3)


def _open_loop(truth: TruthParams, waypoints: tuple[Waypoint, ...], params: MotionParams) -> RunLog:
    plan = plan_path(waypoints, params, GEO, 0.01)
    ex = execute_open_loop(plan, LockstepLink(truth, seed=1))
    return open_loop_log(plan, ex).run_log()


def test_a_move_too_short_to_reach_vmax_cannot_identify_it() -> None:
    inflated = MotionParams(DofLimits(1.7, 2.0, 2.9), DofLimits(3.2, 2.3, 4.8))
    short = (Waypoint(0.0, 0.0, 0.0), Waypoint(0.5, 0.0, 0.0))
    e = estimate_dof(_open_loop(NOISELESS, short, inflated), GEO, Dof.LINEAR)
    assert e.max_speed is None
    with pytest.raises(NotIdentifiable) as info:
        e.require("max_speed")
    assert info.value.parameter == "linear.max_speed_m_s"
    assert "too short" in str(info.value)
    # On a long line the robot does cruise at its limit, below the command; with one level
    # the gain is unknown, so vmax stays refused, but the ramps (far slower than commanded) count.
    long = (Waypoint(0.0, 0.0, 0.0), Waypoint(6.0, 0.0, 0.0))
    e_long = estimate_dof(_open_loop(NOISELESS, long, inflated), GEO, Dof.LINEAR)
    assert e_long.max_speed is None
    assert "slower level" in {r.parameter: r.reason for r in e_long.refusals}["linear.max_speed_m_s"]
    assert e_long.accel is not None and e_long.decel is not None
    assert e_long.accel.value == pytest.approx(NOISELESS.limits.linear.accel, rel=0.01)
    assert e_long.decel.value == pytest.approx(NOISELESS.limits.linear.decel, rel=0.01)


def test_a_robot_that_follows_its_plan_shows_no_limits() -> None:
    # The planner's limits are the ideal robot's: nothing it commands is beyond them.
    line = _open_loop(truth_preset("ideal"), (Waypoint(0.0, 0.0, 0.0), Waypoint(6.0, 0.0, 0.0)), ATOM_GEN2)
    e = estimate_dof(line, GEO, Dof.LINEAR)
    assert e.max_speed is None and e.accel is None and e.decel is None
    reasons = {r.parameter: r.reason for r in e.refusals}
    assert "kept up" in reasons["linear.accel_m_s2"]
    assert "kept up" in reasons["linear.decel_m_s2"]
    assert "two steady speed levels" in reasons["linear.deadband_duty"]
    assert e.gain is not None and e.gain.value == pytest.approx(0.625, rel=0.01)
    angular = estimate_dof(
        _open_loop(truth_preset("ideal"), EXPERIMENTS["line3m"], ATOM_GEN2), GEO, Dof.ANGULAR
    )
    assert {r.reason for r in angular.refusals} == {"did not move"}
    with pytest.raises(NotIdentifiable, match=r"angular\.accel_deg_s2: not identifiable: did not move"):
        angular.require("accel")


def test_run_log_is_validated() -> None:
    t = np.arange(30, dtype=np.float64) * 0.033
    duty = np.zeros((30, 4))
    with pytest.raises(InvalidParameter, match=r"log\.x_m"):
        RunLog(t, duty, t, np.full(30, np.nan), t, t)
    with pytest.raises(InvalidParameter, match=r"log\.t_meas_s"):
        RunLog(t, duty, t[::-1].copy(), t, t, t)
    with pytest.raises(InvalidParameter, match=r"log\.t_meas_s"):
        RunLog(t, duty, t[:10], t[:10], t[:10], t[:10])
    with pytest.raises(InvalidParameter, match=r"log\.duty"):
        RunLog(t, duty[:5], t, t, t, t)


def test_pool_weights_by_uncertainty_and_inflates_for_scatter() -> None:
    def est(v: float, s: float) -> DofEstimate:
        return DofEstimate(Dof.LINEAR, accel=Estimate(v, s))

    agree = pool(Dof.LINEAR, [est(1.0, 0.1), est(1.0, 0.1), est(1.0, 0.2)])
    assert agree.accel is not None and agree.accel.value == pytest.approx(1.0)
    assert agree.accel.sigma == pytest.approx(1.0 / math.sqrt(100 + 100 + 25))
    spread = pool(Dof.LINEAR, [est(1.0, 0.01), est(1.2, 0.01)])
    assert spread.accel is not None and spread.accel.value == pytest.approx(1.1)
    assert spread.accel.sigma > 0.05  # the scatter, not the claimed 0.007
    assert spread.max_speed is None
    assert any(r.parameter == "linear.max_speed_m_s" for r in spread.refusals)
    assert pool(Dof.ANGULAR, [est(1.0, 0.1)]).runs == 0


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.7, 1.3), min_size=4, max_size=4), st.floats(0.0, 0.02))
def test_corrected_geometry_makes_the_model_match_the_measured_gains(
    factors: list[float], dead: float
) -> None:
    # A true robot with these ball gains and deadbands; what a probe of each DOF measures.
    truth = DriveGeometry(
        "t",
        tuple(
            dataclasses.replace(b, gain_duty_per_m_s=0.625 * f, deadband_duty=dead)
            for b, f in zip(GEO.balls, factors, strict=True)
        ),
    )
    pooled = []
    for dof in Dof:
        k, b = _true_ratio(TruthParams(ATOM_GEN2, truth), dof)
        g_model = 0.625 if dof is Dof.LINEAR else 0.625 * 0.25
        gain = Estimate(g_model / k, 0.0)
        pooled.append(
            PooledDof(dof, 1, None, None, None, gain, Estimate(b * gain.value, 0.0), None, (1.0, 0.0), ())
        )
    fixed = corrected_geometry(GEO, pooled[0], pooled[1])
    m = np.linalg.pinv(truth.kinematic_matrix())
    for twist, axis in (((0.8, 0.0, 0.0), 0), ((0.0, 0.0, 1.5), 2)):
        duty = mix(fixed, *(np.array([v]) for v in twist)).duty[0]
        # The true plant: surface speed (|duty| − deadband)/gain, then the least-squares twist.
        s = np.array(
            [
                np.sign(d) * max(abs(d) - b.deadband_duty, 0.0) / b.gain_duty_per_m_s
                for d, b in zip(duty, truth.balls, strict=True)
            ]
        )
        assert (m @ s)[axis] == pytest.approx(twist[axis], rel=1e-9, abs=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.floats(0.3, 3.0), st.floats(0.2, 3.0), st.floats(0.2, 3.0), st.floats(1.5, 6.0))
def test_probes_command_more_than_the_assumed_limits(vmax: float, acc: float, dec: float, exc: float) -> None:
    params = MotionParams(DofLimits(vmax, acc, dec), ATOM_GEN2.angular)
    sched = probe_schedule(Dof.LINEAR, params, GEO, 0.02, ProbeSettings(excitation=exc))
    v = sched.vx_m_s
    assert v[0] == 0.0 and v[-1] == 0.0 and v.max() == pytest.approx(1.5 * vmax)
    rate = np.diff(v) / 0.02
    # At least as fast as the excitation asks (a ramp shorter than a setpoint is one step).
    assert rate.max() >= exc * acc * (1 - 1e-9) and -rate.min() >= exc * dec * (1 - 1e-9)
    assert (np.abs(sched.duty) <= 1.0).all() and np.all(sched.wz_rad_s == 0.0)


def _within(new: MotionParams, truth: MotionParams, rel: float) -> list[str]:
    bad = []
    nj, tj = new.to_json(), truth.to_json()
    for dof in ("linear", "angular"):
        for key, value in tj[dof].items():
            if abs(nj[dof][key] / value - 1.0) > rel:
                bad.append(f"{dof}.{key}: {nj[dof][key]:.4g} vs truth {value:.4g}")
    return bad


def test_calibration_recovers_another_robot_within_5_percent(tmp_path: Path) -> None:
    db = open_database(tmp_path / "cal.db")
    seen: list[CalibrationProgress] = []
    config = CalibrationConfig(repeat=2, probe_repeat=3, truth=HEAVY)
    result = run_calibration(db, config, seen.append)
    assert result.outcome in (Outcome.CONVERGED, Outcome.STABLE)
    assert len(result.iterations) <= 3
    assert result.new_params is not None
    assert _within(MotionParams.from_json(result.new_params), HEAVY.limits, 0.05) == []
    # The factory limits were far off (vmax 20 % high, accel 19 % low): the calibration moved them.
    assert _within(ATOM_GEN2, HEAVY.limits, 0.05) != []
    session = db.get_calibration_session(result.session_id)
    assert (
        session.status is CalibrationStatus.COMPLETED
        and session.result_param_set_id == result.new_param_set_id
    )
    new = db.get_param_set(result.new_param_set_id or 0)
    assert new.provenance is Provenance.CALIBRATION and new.calibration_id == result.session_id
    assert new.parent_id == result.old_param_set_id and not new.active
    runs = [r for r in db.list_runs(limit=1000) if r.calibration_session_id == result.session_id]
    per_iteration = len(config.experiments) * 2 + 2 * 3
    assert len(runs) == per_iteration * len(result.iterations) and {r.kind for r in runs} == {
        RunKind.CALIBRATION
    }
    assert all(db.sample_count(r.id) > 100 for r in runs[:3])
    assert [p.runs_done for p in seen] == sorted(p.runs_done for p in seen) and seen[-1].stage is Stage.DONE
    names = {c.name for c in result.diff}
    assert {"linear.max_speed_m_s", "angular.decel_deg_s2", "drive.left.gain_duty_per_m_s"} <= names
    db.close()


def test_calibration_can_be_cancelled(tmp_path: Path) -> None:
    db = open_database(tmp_path / "cal.db")
    count = [0]

    def stop() -> bool:
        count[0] += 1
        return count[0] > 2

    result = run_calibration(db, CalibrationConfig(repeat=1, probe_repeat=1, truth=ATOM), cancelled=stop)
    assert result.outcome is Outcome.ABORTED and result.new_param_set_id is None
    assert db.get_calibration_session(result.session_id).status is CalibrationStatus.ABORTED
    assert [p.provenance for p in db.list_param_sets()] == [Provenance.FACTORY]
    db.close()


def test_calibration_config_from_an_api_body() -> None:
    cfg = config_from_json({"experiments": ["rotate90"], "repeat": 3, "threshold_cm": 1.5}, ATOM)
    assert cfg.experiments == ("rotate90",) and cfg.repeat == 3 and cfg.probes == 3
    assert cfg.threshold_m == pytest.approx(0.015) and cfg.truth is ATOM
    assert config_from_json({}, ATOM).experiments == tuple(EXPERIMENTS)
    for body, field in (
        ({"repeats": 3}, "repeats"), ({"repeat": "3"}, "repeat"), ({"probe_repeat": True}, "probe_repeat"),
        ({"experiments": "rotate90"}, "experiments"), ({"threshold_deg": float("nan")}, "threshold_deg"),
        ({"geometry": "hexagon"}, "geometry"), ({"seed": -1}, "seed"), ({"name": ""}, "name"),
    ):  # fmt: skip
        with pytest.raises(InvalidParameter) as info:
            config_from_json(body, ATOM)
        assert info.value.field == field


def test_calibration_config_is_validated() -> None:
    with pytest.raises(InvalidParameter, match="experiments"):
        CalibrationConfig(experiments=("square",))
    with pytest.raises(InvalidParameter, match="repeat"):
        CalibrationConfig(repeat=0)
    with pytest.raises(InvalidParameter, match="threshold_m"):
        CalibrationConfig(threshold_m=0.0)
