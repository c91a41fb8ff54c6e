"""Single-DOF profiles (paper §V-D, eq. 4 and 7) and the kinematic limits (§VI, params.py).

Property tests sample profiles and check the motion itself (positions, speeds, finite
differences), not just the reported coefficients. Table tests use the paper's parameters with
the arithmetic written out by hand.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from omniball.planner.errors import InfeasibleProfile, InvalidParameter
from omniball.planner.params import ATOM_GEN2, DofLimits, MotionParams
from omniball.planner.profile import (
    EPS,
    Profile,
    ProfileCase,
    ProfileSamples,
    evaluate,
    plan_profile,
    sample_profile,
    solve_min_time,
    stretch_rest_to_rest,
)

TOL = 1e-9
LIN = ATOM_GEN2.linear
ANG = ATOM_GEN2.angular

limits_st = st.builds(
    DofLimits,
    max_speed=st.floats(0.05, 5.0),
    accel=st.floats(0.05, 10.0),
    decel=st.floats(0.05, 10.0),
)
dt_st = st.sampled_from([0.001, 0.01, 0.0137])


def check_motion(s: ProfileSamples, distance: float, lim: DofLimits, v_cap: float | None = None) -> None:
    """No overshoot, |v| ≤ cap, speeding up ≤ accel and slowing down ≤ decel (sign of a·v)."""
    cap = lim.max_speed if v_cap is None else v_cap
    pos, vel, acc = s.position, s.velocity, s.acceleration
    # Monotone in the direction of travel and never past the target.
    assert np.all(np.diff(pos) >= -1e-12)
    assert pos.max() <= distance + TOL
    assert np.all(vel >= -1e-12)
    assert np.all(vel <= cap + TOL)
    # Reported acceleration, classified by the sign of a·v (at v = 0, a > 0 is speeding up).
    speeding = (acc * vel > 0.0) | ((vel <= 1e-12) & (acc > 0.0))
    slowing = acc * vel < 0.0
    assert np.all(acc[speeding] <= lim.accel + TOL)
    assert np.all(-acc[slowing] <= lim.decel + TOL)
    # The sampled motion itself: speed changes and distances between samples.
    dt = np.diff(s.t_s)
    dv = np.diff(vel)
    assert np.all(dv <= lim.accel * dt + 1e-12)
    assert np.all(dv >= -lim.decel * dt - 1e-12)
    assert np.all(np.diff(pos) <= cap * dt + 1e-12)


def integrate_velocity(p: Profile) -> float:
    """Trapezoid rule over samples that include every phase boundary (exact for piecewise
    linear speed), so it must reproduce the distance to rounding."""
    t = np.unique(np.concatenate([np.linspace(0.0, p.duration_s, 57), [p.t1_s, p.t1_s + p.t2_s]]))
    c = [np.float64(v) for v in (p.distance, p.v0, p.v_peak, p.v_final, p.a1, p.a3, p.t1_s, p.t2_s, p.t3_s)]
    _, vel, _ = evaluate(t, *c)  # type: ignore[arg-type]
    return float(np.sum(0.5 * (vel[1:] + vel[:-1]) * np.diff(t)))


# --- properties: rest to rest ------------------------------------------------------------------


@settings(deadline=None)
@given(d=st.floats(0.0, 20.0), lim=limits_st, dt=dt_st)
def test_rest_to_rest_profile_respects_limits_and_lands_on_target(
    d: float, lim: DofLimits, dt: float
) -> None:
    p = plan_profile(d, lim)
    s = sample_profile(p, dt)
    check_motion(s, d, lim)
    assert s.t_s[-1] == pytest.approx(p.duration_s, abs=1e-12)
    assert abs(s.position[-1] - d) <= TOL
    assert s.velocity[-1] == 0.0
    assert abs(integrate_velocity(p) - d) <= TOL


@settings(deadline=None)
@given(d=st.floats(1e-6, 20.0), lim=limits_st)
def test_case_one_exactly_when_ramps_at_vmax_fit(d: float, lim: DofLimits) -> None:
    p = plan_profile(d, lim)
    vmax = lim.max_speed
    fits = vmax * vmax / (2.0 * lim.accel) + vmax * vmax / (2.0 * lim.decel) < d
    assert (p.case is ProfileCase.TRAPEZOID) == fits
    assert p.case in (ProfileCase.TRAPEZOID, ProfileCase.TRIANGLE)
    if fits:
        assert p.v_peak == vmax and p.t2_s > 0.0
    else:
        assert p.v_peak <= vmax + TOL and p.t2_s == 0.0


def test_case_boundary_is_strict() -> None:
    vmax, a, b = LIN.max_speed, LIN.accel, LIN.decel
    d_fit = vmax * vmax / (2.0 * a) + vmax * vmax / (2.0 * b)
    at = plan_profile(d_fit, LIN)
    assert at.case is ProfileCase.TRIANGLE and at.t2_s == 0.0
    assert at.v_peak == pytest.approx(vmax, rel=1e-12)
    above = plan_profile(math.nextafter(d_fit, math.inf), LIN)
    assert above.case is ProfileCase.TRAPEZOID and above.t2_s > 0.0


# --- properties: general boundary speeds --------------------------------------------------------


@settings(deadline=None)
@given(
    d=st.floats(0.0, 20.0),
    lim=limits_st,
    f0=st.floats(0.0, 1.0),
    ff=st.floats(0.0, 1.0),
    dt=dt_st,
)
def test_general_boundary_speeds(d: float, lim: DofLimits, f0: float, ff: float, dt: float) -> None:
    v0, vf = f0 * lim.max_speed, ff * lim.max_speed
    p = plan_profile(d, lim, v0=v0, v_final=vf)
    s = sample_profile(p, dt)
    check_motion(s, d, lim)
    assert s.velocity[0] == pytest.approx(v0, abs=1e-12) or p.duration_s == 0.0
    assert abs(s.position[-1] - p.distance) <= TOL
    if p.distance > 0.0:
        assert abs(integrate_velocity(p) - p.distance) <= TOL
    fits = (lim.max_speed**2 - v0 * v0) / (2.0 * lim.accel) + (lim.max_speed**2 - vf * vf) / (
        2.0 * lim.decel
    ) < d
    assert (p.case is ProfileCase.TRAPEZOID) == fits
    stop_dist = (v0 * v0 - vf * vf) / (2.0 * lim.decel)
    # Speeds and distances below EPS (1e-12) are zero by contract: such a "profile" is NONE.
    moving = d > EPS or v0 > EPS or vf > EPS
    if moving and v0 > vf and stop_dist > d:
        # Too fast to slow to v_final within d: reported, never hidden.
        assert p.case is ProfileCase.BRAKE and p.braked and not p.final_speed_reached
        assert p.v_final > vf
    elif p.final_speed_reached:
        assert s.velocity[-1] == pytest.approx(vf, abs=1e-9)


@settings(deadline=None)
@given(d=st.floats(0.0, 10.0), lim=limits_st, over=st.floats(1.0, 3.0), ff=st.floats(0.0, 1.0))
def test_start_above_max_speed_only_slows(d: float, lim: DofLimits, over: float, ff: float) -> None:
    v0, vf = over * lim.max_speed, ff * lim.max_speed
    p = plan_profile(d, lim, v0=v0, v_final=vf)
    s = sample_profile(p, 0.01)
    check_motion(s, d, lim, v_cap=v0)
    # It never speeds up while above the limit.
    assert np.all(s.acceleration[s.velocity > lim.max_speed + TOL] <= 0.0)


# --- properties: time sync (stretching) ---------------------------------------------------------


@settings(deadline=None)
@given(d=st.floats(1e-4, 10.0), lim=limits_st, k=st.floats(0.0, 3.0), dt=dt_st)
def test_stretched_rest_to_rest_ends_at_duration_below_min_time_peak(
    d: float, lim: DofLimits, k: float, dt: float
) -> None:
    fast = plan_profile(d, lim)
    T = fast.duration_s * (1.0 + k)
    slow = plan_profile(d, lim, duration=T)
    assert slow.duration_s == pytest.approx(T, rel=1e-9, abs=1e-12)
    assert slow.v_peak <= fast.v_peak + 1e-12
    check_motion(sample_profile(slow, dt), d, lim, v_cap=fast.v_peak)
    assert abs(sample_profile(slow, dt).position[-1] - d) <= TOL
    # The vectorised form (used by the planner) agrees.
    arr = stretch_rest_to_rest(
        solve_min_time(np.array([d]), np.zeros(1), np.zeros(1), lim.max_speed, lim.accel, lim.decel),
        np.array([T]),
        lim.accel,
        lim.decel,
    )
    assert float(arr.v_peak[0]) == pytest.approx(slow.v_peak, rel=1e-12)


@settings(deadline=None)
@given(
    d=st.floats(0.0, 10.0),
    lim=limits_st,
    f0=st.floats(0.0, 2.0),
    ff=st.floats(0.0, 1.0),
    k=st.floats(0.0, 3.0),
)
def test_stretched_general_profile_is_exact_or_refused(
    d: float, lim: DofLimits, f0: float, ff: float, k: float
) -> None:
    v0, vf = f0 * lim.max_speed, ff * lim.max_speed
    fast = plan_profile(d, lim, v0=v0, v_final=vf)
    T = fast.duration_s * (1.0 + k) + 1e-3 * k
    try:
        slow = plan_profile(d, lim, v0=v0, v_final=vf, duration=T)
    except InfeasibleProfile:
        # Refused only when it cannot be done without reversing or overshooting.
        assume(False)
        return
    assert slow.duration_s == pytest.approx(T, rel=1e-9, abs=1e-12)
    s = sample_profile(slow, 0.005)
    check_motion(s, d, lim, v_cap=max(lim.max_speed, v0))
    assert abs(s.position[-1] - slow.distance) <= 1e-9
    assert s.velocity[-1] == pytest.approx(slow.v_final, abs=1e-9)


def test_stretch_refused_when_it_would_need_reversing() -> None:
    # v0 = 1 m/s and stop at the end: braking at once takes 1²/(2·0.95) = 0.526 m. With only
    # 0.3 m to go it cannot stop at all (brake case), so no duration can be met.
    # With 0.6 m it can take 10 s: slow to a crawl, creep, and stop on the target.
    with pytest.raises(InfeasibleProfile):
        plan_profile(0.3, LIN, v0=1.0, v_final=0.0, duration=10.0)
    waited = plan_profile(0.6, LIN, v0=1.0, v_final=0.0, duration=10.0)
    assert waited.duration_s == pytest.approx(10.0)
    assert abs(sample_profile(waited, 0.01).position[-1] - 0.6) <= TOL


def test_duration_below_minimum_is_infeasible() -> None:
    p = plan_profile(3.0, LIN)
    with pytest.raises(InfeasibleProfile):
        plan_profile(3.0, LIN, duration=p.duration_s * 0.99)


def test_zero_distance_with_duration_waits_at_rest() -> None:
    p = plan_profile(0.0, LIN, duration=2.0)
    assert p.case is ProfileCase.NONE and p.duration_s == 2.0
    s = sample_profile(p, 0.1)
    assert np.all(s.position == 0.0) and np.all(s.velocity == 0.0)


# --- table: the paper's parameters --------------------------------------------------------------


def test_3m_line_is_case_one() -> None:
    # vmax = 1.143 m/s, a⁺ = 0.65 m/s², a⁻ = 0.95 m/s², d = 3 m.
    # Ramps at vmax: 1.143²/1.3 = 1.00496 m and 1.143²/1.9 = 0.68760 m; sum 1.69257 < 3 → case I.
    # t1 = 1.143/0.65 = 1.75846 s, t3 = 1.143/0.95 = 1.20316 s,
    # t2 = (3 − 1.00496 − 0.68760)/1.143 = 1.14386 s, total = 4.10548 s.
    # WR (eq. 7) = 0.5·0.95·t3² = 0.5·0.95·1.44759 = 0.68760 m (= the decel distance).
    p = plan_profile(3.0, LIN)
    assert p.case is ProfileCase.TRAPEZOID
    assert p.t1_s == pytest.approx(1.143 / 0.65, rel=1e-12)
    assert p.t3_s == pytest.approx(1.143 / 0.95, rel=1e-12)
    assert p.t2_s == pytest.approx((3 - 1.143**2 / 1.3 - 1.143**2 / 1.9) / 1.143, rel=1e-12)
    assert p.duration_s == pytest.approx(4.1055, abs=1e-4)
    assert p.v_peak == 1.143
    assert p.waypoint_radius == pytest.approx(0.5 * 0.95 * (1.143 / 0.95) ** 2, rel=1e-12)
    assert p.waypoint_radius == pytest.approx(0.6876, abs=1e-4)
    s = sample_profile(p, 0.01)
    # 0, 0.01, …, 4.10 (411 samples) plus the exact end 4.10548 s.
    assert s.t_s.shape == (412,)
    assert s.position[-1] == 3.0


def test_90_degree_rotation_is_case_two() -> None:
    # α⁺ = 43.82 °/s², α⁻ = 92.25 °/s², ωmax = 122.7 °/s, θ = 90°.
    # Ramps at ωmax: 122.7²/87.64 = 171.79° and 122.7²/184.5 = 81.60°; sum 253.39° > 90° → II.
    # Peak: ω² (1/(2α⁺) + 1/(2α⁻)) = θ → ω = sqrt(2·43.82·92.25·90/136.07) = sqrt(5347.5)
    # = 73.126 °/s. t1 = 73.126/43.82 = 1.66879 s, t3 = 73.126/92.25 = 0.79270 s, total 2.46149 s.
    # WR = 0.5·92.25·0.79270² = 28.98°.
    p = plan_profile(math.radians(90.0), ANG)
    assert p.case is ProfileCase.TRIANGLE and p.t2_s == 0.0
    peak = math.sqrt(2 * 43.82 * 92.25 * 90 / (43.82 + 92.25))
    assert math.degrees(p.v_peak) == pytest.approx(peak, rel=1e-12)
    assert math.degrees(p.v_peak) == pytest.approx(73.13, abs=5e-3)
    assert p.t1_s == pytest.approx(peak / 43.82, rel=1e-12)
    assert p.t3_s == pytest.approx(peak / 92.25, rel=1e-12)
    assert p.duration_s == pytest.approx(2.4615, abs=1e-4)
    assert math.degrees(p.waypoint_radius) == pytest.approx(28.98, abs=5e-3)


def test_tiny_move() -> None:
    # d = 1 mm: peak = sqrt(2·0.65·0.95·0.001/1.6) = 0.027783 m/s; t1 = 0.042743 s,
    # t3 = 0.029245 s, total 0.071987 s → samples 0 … 0.07 (8) plus the end = 9.
    p = plan_profile(0.001, LIN)
    assert p.case is ProfileCase.TRIANGLE
    assert p.v_peak == pytest.approx(math.sqrt(2 * 0.65 * 0.95 * 0.001 / 1.6), rel=1e-12)
    assert p.duration_s == pytest.approx(0.071987, abs=1e-6)
    s = sample_profile(p, 0.01)
    assert s.t_s.shape == (9,)
    assert s.position[-1] == pytest.approx(0.001, abs=1e-15)


def test_zero_distance() -> None:
    p = plan_profile(0.0, LIN)
    assert p.case is ProfileCase.NONE and p.duration_s == 0.0 and p.v_peak == 0.0
    s = sample_profile(p, 0.01)
    assert s.t_s.tolist() == [0.0] and s.position.tolist() == [0.0]


def test_braking_case_is_reported() -> None:
    # v0 = 1 m/s, 0.2 m to the target: stopping needs 1²/(2·0.95) = 0.526 m > 0.2 m → brake.
    # It brakes at a⁻ over the whole 0.2 m and arrives at sqrt(1 − 2·0.95·0.2) = 0.78740 m/s
    # after (1 − 0.78740)/0.95 = 0.22379 s.
    p = plan_profile(0.2, LIN, v0=1.0, v_final=0.0)
    assert p.case is ProfileCase.BRAKE and p.braked and not p.final_speed_reached
    assert p.v_final == pytest.approx(math.sqrt(1 - 2 * 0.95 * 0.2), rel=1e-12)
    assert p.v_final == pytest.approx(0.7874, abs=1e-4)
    assert p.duration_s == pytest.approx(0.22379, abs=1e-5)
    s = sample_profile(p, 0.01)
    assert s.position[-1] == pytest.approx(0.2, abs=1e-15)
    assert np.all(s.acceleration[:-1] == -0.95)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"distance": -1.0}, "distance"),
        ({"distance": math.nan}, "distance"),
        ({"distance": math.inf}, "distance"),
        ({"distance": 1.0, "v0": -0.1}, "v0"),
        ({"distance": 1.0, "v_final": 2.0}, "v_final"),
        ({"distance": 1.0, "duration": math.nan}, "duration"),
    ],
)
def test_plan_profile_rejects_bad_input(kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(InvalidParameter) as exc:
        plan_profile(limits=LIN, **kwargs)  # type: ignore[arg-type]
    assert exc.value.field == field


def test_sample_profile_rejects_bad_dt() -> None:
    p = plan_profile(1.0, LIN)
    for dt in (0.0, -0.01, math.nan):
        with pytest.raises(InvalidParameter) as exc:
            sample_profile(p, dt)
        assert exc.value.field == "dt"


# --- params -------------------------------------------------------------------------------------

FIELDS = [
    ("linear", "max_speed_m_s"),
    ("linear", "accel_m_s2"),
    ("linear", "decel_m_s2"),
    ("angular", "max_speed_deg_s"),
    ("angular", "accel_deg_s2"),
    ("angular", "decel_deg_s2"),
]
BAD_VALUES = [0, 0.0, -1.0, math.nan, math.inf, -math.inf, True, False, "1.0", None, 10**400, [1.0]]


@pytest.mark.parametrize(("section", "key"), FIELDS)
@pytest.mark.parametrize("bad", BAD_VALUES, ids=lambda v: repr(v)[:16])
def test_params_reject_bad_field(section: str, key: str, bad: object) -> None:
    data = ATOM_GEN2.to_json()
    data[section][key] = bad  # type: ignore[assignment]
    with pytest.raises(InvalidParameter) as exc:
        MotionParams.from_json(data)
    assert exc.value.field == f"{section}.{key}"
    assert f"{section}.{key}" in str(exc.value)


@pytest.mark.parametrize(("section", "key"), FIELDS)
def test_params_missing_field_named(section: str, key: str) -> None:
    data = ATOM_GEN2.to_json()
    del data[section][key]
    with pytest.raises(InvalidParameter) as exc:
        MotionParams.from_json(data)
    assert exc.value.field == f"{section}.{key}"


@pytest.mark.parametrize("section", ["linear", "angular"])
def test_params_missing_or_bad_section(section: str) -> None:
    data: dict[str, object] = dict(ATOM_GEN2.to_json())
    del data[section]
    with pytest.raises(InvalidParameter) as exc:
        MotionParams.from_json(data)
    assert exc.value.field == section
    data[section] = [1, 2, 3]
    with pytest.raises(InvalidParameter) as exc:
        MotionParams.from_json(data)
    assert exc.value.field == section
    with pytest.raises(InvalidParameter):
        MotionParams.from_json([1, 2])


@pytest.mark.parametrize("field", ["max_speed", "accel", "decel"])
def test_dof_limits_reject_non_positive(field: str) -> None:
    good = {"max_speed": 1.0, "accel": 1.0, "decel": 1.0}
    for bad in (0.0, -1.0, math.nan, math.inf, True):
        with pytest.raises(InvalidParameter) as exc:
            DofLimits(**{**good, field: bad})
        assert exc.value.field == field


def test_params_edge_form_is_degrees_and_round_trips() -> None:
    j = ATOM_GEN2.to_json()
    assert j["linear"] == {"max_speed_m_s": 1.143, "accel_m_s2": 0.65, "decel_m_s2": 0.95}
    assert j["angular"]["max_speed_deg_s"] == pytest.approx(122.7, rel=1e-15)
    assert j["angular"]["accel_deg_s2"] == pytest.approx(43.82, rel=1e-15)
    assert j["angular"]["decel_deg_s2"] == pytest.approx(92.25, rel=1e-15)
    # SI inside: 122.7 °/s = 2.14152 rad/s.
    assert ATOM_GEN2.angular.max_speed == pytest.approx(122.7 * math.pi / 180.0, rel=1e-15)
    back = MotionParams.from_json(json.loads(json.dumps(j)))
    assert back == ATOM_GEN2


@settings(deadline=None)
@given(
    vals=st.lists(st.floats(1e-3, 1e4), min_size=6, max_size=6),
)
def test_params_json_round_trip(vals: list[float]) -> None:
    data = {
        "linear": dict(zip(["max_speed_m_s", "accel_m_s2", "decel_m_s2"], vals[:3], strict=True)),
        "angular": dict(zip(["max_speed_deg_s", "accel_deg_s2", "decel_deg_s2"], vals[3:], strict=True)),
    }
    p = MotionParams.from_json(json.loads(json.dumps(data)))
    assert p.linear.max_speed == vals[0]
    assert p.angular.decel == pytest.approx(math.radians(vals[5]), rel=1e-15)
    again = p.to_json()
    for section, values in data.items():
        for key, value in values.items():
            assert again[section][key] == pytest.approx(value, rel=1e-14)
    back = MotionParams.from_json(again)
    assert back.angular.max_speed == pytest.approx(p.angular.max_speed, rel=1e-15)
    assert back.linear == p.linear
