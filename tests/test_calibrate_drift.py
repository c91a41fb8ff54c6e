"""Spin and heading drift (planner.calibrate_drift): what separates the balls' gains beyond
the per-DOF gains. Known values from noise-free probes of the atom truth, refusals, and the
exact per-ball solve of corrected_geometry as a property."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.drivers.sim.lockstep import LockstepLink
from omniball.drivers.sim.truth import PERFECT_CAMERA, truth_preset
from omniball.planner.calibrate import Dof, Estimate, NotIdentifiable
from omniball.planner.calibrate_drift import (
    HeadingDrift,
    SpinDrift,
    drift_rows,
    estimate_heading_drift,
    estimate_spin_drift,
    heading_row,
    pool_drift,
)
from omniball.planner.calibrate_fit import RunLog
from omniball.planner.calibrate_update import PooledDof, corrected_geometry, probe_schedule
from omniball.planner.geometry import DriveGeometry, MixTable, preset
from omniball.planner.params import ATOM_GEN2
from omniball.server.lab.stream_log import StreamLog
from omniball.server.lab.virtual_clock import stream_schedule

GEO = preset("diamond-4")
ATOM = truth_preset("atom")
NOISELESS = dataclasses.replace(ATOM, slip_sigma=0.0, camera=PERFECT_CAMERA)
#: Per-ball gain ratios c (true surface speed per commanded) of the atom truth.
C_TRUE = np.array(
    [g.gain_duty_per_m_s / t.gain_duty_per_m_s for g, t in zip(GEO.balls, ATOM.geometry.balls, strict=True)]
)


@pytest.fixture(scope="module")
def probes() -> dict[Dof, StreamLog]:
    return {dof: stream_schedule(probe_schedule(dof, ATOM_GEN2, GEO), LockstepLink(NOISELESS)) for dof in Dof}


def test_spin_drift_of_a_noise_free_probe_matches_the_truth(probes: dict[Dof, StreamLog]) -> None:
    rho = drift_rows(GEO) @ C_TRUE  # about (−0.24, 17.6) mm/rad: the front ball 15 % faster than the rear
    assert rho[1] == pytest.approx(0.25 * (C_TRUE[0] - C_TRUE[2]) / 2, rel=1e-9)
    d = estimate_spin_drift(probes[Dof.ANGULAR].run_log(), GEO)
    assert d.rho_y.value == pytest.approx(rho[1], rel=0.02)
    assert d.rho_x.value == pytest.approx(rho[0], abs=1e-4)
    assert d.turn_rad > 4 * np.pi and d.frames > 500


def test_heading_drift_of_a_noise_free_probe_matches_the_truth(probes: dict[Dof, StreamLog]) -> None:
    kappa = heading_row(GEO, (1.0, 0.0)) @ C_TRUE  # (c_right − c_left) / (4 r): −1.9 mrad/m
    assert kappa == pytest.approx((C_TRUE[3] - C_TRUE[1]) / (4 * 0.25), rel=1e-9)
    d = estimate_heading_drift(probes[Dof.LINEAR].run_log(), GEO)
    assert d.kappa.value == pytest.approx(kappa, rel=0.05)
    assert d.direction == pytest.approx((1.0, 0.0), abs=1e-12) and d.travel_m > 5.0


def test_drifts_refuse_the_wrong_kind_of_run(probes: dict[Dof, StreamLog]) -> None:
    with pytest.raises(NotIdentifiable, match=r"drive\.spin_drift.*not a turn in place"):
        estimate_spin_drift(probes[Dof.LINEAR].run_log(), GEO)
    with pytest.raises(NotIdentifiable, match=r"drive\.heading_drift.*not a straight run"):
        estimate_heading_drift(probes[Dof.ANGULAR].run_log(), GEO)
    log = probes[Dof.ANGULAR].run_log()
    keep = log.t_cmd_s < 2.5  # the first level only: well under one turn
    short = RunLog(log.t_cmd_s[keep], log.duty[keep], log.t_meas_s, log.x_m, log.y_m, log.heading_rad)
    with pytest.raises(NotIdentifiable, match="at least one full turn"):
        estimate_spin_drift(short, GEO)


def test_pooled_drift_weights_by_sigma() -> None:
    a = SpinDrift(Estimate(0.0, 0.001), Estimate(0.01, 0.001), 10, 7.0)
    b = SpinDrift(Estimate(0.003, 0.002), Estimate(0.01, 0.002), 10, 7.0)
    p = pool_drift([a, b])
    assert p is not None and p.rho_x.value == pytest.approx(0.0006) and p.frames == 20
    assert pool_drift([]) is None


def _pooled(geometry: DriveGeometry, c: np.ndarray, dof: Dof) -> PooledDof:  # type: ignore[type-arg]
    m = geometry.kinematic_matrix()
    u = np.array([1.0, 0.0, 0.0]) if dof is Dof.LINEAR else np.array([0.0, 0.0, 1.0])
    k = float(((u @ np.linalg.pinv(m)) * (m @ u)) @ c)
    g_model = float(np.abs(MixTable.of(geometry).duty_matrix @ u).max())
    gain = Estimate(g_model / k, 1e-4 * g_model / k)
    return PooledDof(dof, 1, None, None, None, gain, None, None, (1.0, 0.0), ())


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["diamond-4", "triangle-3"]), st.data())
def test_gains_and_drifts_determine_every_ball(name: str, data: st.DataObject) -> None:
    # (x-4 is left out: its four conditions have rank 3, one gain combination stays unseen.)
    geometry = preset(name)
    n = geometry.motor_count
    c = np.array(data.draw(st.lists(st.floats(0.8, 1.25), min_size=n, max_size=n)))
    rho = drift_rows(geometry) @ c
    spin = SpinDrift(Estimate(float(rho[0]), 1e-6), Estimate(float(rho[1]), 1e-6), 100, 20.0)
    kappa = float(heading_row(geometry, (1.0, 0.0)) @ c)
    heading = HeadingDrift(Estimate(kappa, 1e-6), (1.0, 0.0), 100, 10.0)
    lin, ang = _pooled(geometry, c, Dof.LINEAR), _pooled(geometry, c, Dof.ANGULAR)
    fixed = corrected_geometry(geometry, lin, ang, spin, heading)
    for b, f, ci in zip(geometry.balls, fixed.balls, c, strict=True):
        assert f.gain_duty_per_m_s == pytest.approx(b.gain_duty_per_m_s / ci, rel=1e-6)
    # Without the drifts only the per-DOF gains are matched: the front/rear split is lost.
    plain = corrected_geometry(geometry, lin, ang)
    if name == "diamond-4" and abs(c[0] - c[2]) > 0.05:
        assert plain.balls[0].gain_duty_per_m_s != pytest.approx(fixed.balls[0].gain_duty_per_m_s, rel=1e-3)
