"""Drive geometry and mixing: s_i = d_i · (v + ω × p_i), gain, deadband, desaturation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import (
    PRESETS,
    Ball,
    DriveGeometry,
    forward_kinematics,
    mix,
    preset,
    surface_speeds,
    unmix,
)

twist_component = st.floats(-3.0, 3.0)
preset_st = st.sampled_from(sorted(PRESETS))


def deadband_geometry() -> DriveGeometry:
    base = preset("diamond-4")
    balls = tuple(
        Ball(b.name, b.px_m, b.py_m, b.dir_x, b.dir_y, gain_duty_per_m_s=g, sign=s, deadband_duty=db)
        for b, g, s, db in zip(
            base.balls, (0.6, 0.7, 0.65, 0.5), (1, -1, 1, -1), (0.02, 0.0, 0.05, 0.1), strict=True
        )
    )
    return DriveGeometry("diamond-4 with deadband", balls)


def geometries() -> list[DriveGeometry]:
    return [*PRESETS.values(), deadband_geometry()]


# --- Fig. 4 and the kinematic matrix -------------------------------------------------------------


def test_diamond_matches_fig4() -> None:
    g = preset("diamond-4")
    names = [b.name for b in g.balls]
    assert names == ["front", "left", "rear", "right"]
    m = g.kinematic_matrix()
    forward = m @ np.array([1.0, 0.0, 0.0])
    lateral = m @ np.array([0.0, 1.0, 0.0])
    yaw = m @ np.array([0.0, 0.0, 1.0])
    # Forward motion: only the side balls (left, right) turn; they roll opposite ways
    # because they face opposite directions around the body.
    assert forward.tolist() == [0.0, -1.0, 0.0, 1.0]
    # Lateral motion: only the front and rear balls.
    assert lateral.tolist() == [1.0, 0.0, -1.0, 0.0]
    # Heading change: every ball, by ω·r with r = 0.25 m.
    assert yaw.tolist() == [0.25, 0.25, 0.25, 0.25]


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_have_rank_3_and_unit_directions(name: str) -> None:
    g = preset(name)
    assert np.linalg.matrix_rank(g.kinematic_matrix()) == 3
    for b in g.balls:
        assert math.hypot(b.dir_x, b.dir_y) == pytest.approx(1.0)
    assert g.motor_count == len(g.balls) == g.kinematic_matrix().shape[0]


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_ball_names_match_rep103_positions(name: str) -> None:
    # x forward, y left: a "front" ball is ahead of the centre, a "left" one on +y, and so on.
    for b in preset(name).balls:
        words = b.name.split("-")
        assert ("front" in words) == (b.px_m > 1e-9), b
        assert ("rear" in words) == (b.px_m < -1e-9), b
        assert ("left" in words) == (b.py_m > 1e-9), b
        assert ("right" in words) == (b.py_m < -1e-9), b


def test_surface_speed_is_projection_of_contact_velocity() -> None:
    # s_i = d_i · (v + ω × p_i) computed by hand for one ball of the x-4 preset.
    g = preset("x-4")
    vx, vy, w = 0.3, -0.2, 0.7
    s = surface_speeds(g, np.array([vx]), np.array([vy]), np.array([w]))[0]
    for b, si in zip(g.balls, s, strict=True):
        cx, cy = vx - w * b.py_m, vy + w * b.px_m
        assert si == pytest.approx(b.dir_x * cx + b.dir_y * cy, abs=1e-15)


def test_unknown_preset_lists_names() -> None:
    with pytest.raises(InvalidParameter) as exc:
        preset("hexagon")
    assert exc.value.field == "geometry" and "diamond-4" in exc.value.rule


# --- mixing properties ---------------------------------------------------------------------------


@settings(deadline=None)
@given(
    idx=st.integers(0, len(PRESETS)),
    vx=twist_component,
    vy=twist_component,
    w=twist_component,
)
def test_mix_unmix_round_trip_when_not_saturated(idx: int, vx: float, vy: float, w: float) -> None:
    g = geometries()[idx]
    twist = np.array([vx, vy, w])
    # Shrink into the unsaturated range, keeping the direction.
    lin = np.abs(g.kinematic_matrix() @ twist * np.array([b.gain_duty_per_m_s for b in g.balls]))
    need = float(np.max(lin / (1.0 - np.array([b.deadband_duty for b in g.balls]))))
    if need > 0.999:
        twist = twist * 0.999 / need
    m = mix(g, twist[:1], twist[1:2], twist[2:])
    assert not m.saturated[0] and m.scale[0] == 1.0
    back = unmix(g, m.duty)[0]
    # A motor whose duty is within 1e-9 of 0 is left at rest (no deadband kick).
    assert np.allclose(back, twist, rtol=0.0, atol=1e-8)
    if all(b.deadband_duty == 0.0 for b in g.balls):
        assert np.allclose(back, twist, rtol=0.0, atol=1e-12)


@settings(deadline=None)
@given(
    idx=st.integers(0, len(PRESETS)),
    vx=twist_component,
    vy=twist_component,
    w=st.floats(-20.0, 20.0),
    boost=st.floats(1.0, 10.0),
)
def test_desaturation_keeps_direction(idx: int, vx: float, vy: float, w: float, boost: float) -> None:
    g = geometries()[idx]
    twist = np.array([vx, vy, w]) * boost
    m = mix(g, twist[:1], twist[1:2], twist[2:])
    assert float(np.abs(m.duty).max()) <= 1.0
    back = unmix(g, m.duty)[0]
    scale = float(m.scale[0])
    assert 0.0 < scale <= 1.0
    assert m.saturated[0] == (scale < 1.0 - 1e-12)
    # Parallel to the request: back = k·twist with k = the reported scale (≤ 1).
    norm = float(np.linalg.norm(twist))
    if norm > 1e-6:
        k = float(back @ twist) / (norm * norm)
        assert k == pytest.approx(scale, rel=1e-7, abs=1e-9)
        assert np.allclose(back, k * twist, rtol=0.0, atol=1e-8 * max(1.0, norm))
        if m.saturated[0]:
            # Exactly one motor (or several) ends at full duty.
            assert float(np.abs(m.duty).max()) == pytest.approx(1.0, abs=1e-12)


def test_mix_gain_sign_and_deadband() -> None:
    g = deadband_geometry()
    # Pure forward 0.5 m/s: left ball surface −0.5 m/s (gain 0.7, sign −1) → +0.35 duty;
    # right ball +0.5 m/s (gain 0.5, sign −1, deadband 0.1) → −0.25 − 0.1 = −0.35 duty.
    m = mix(g, np.array([0.5]), np.array([0.0]), np.array([0.0]))
    assert m.duty[0].tolist() == pytest.approx([0.0, 0.35, 0.0, -0.35], abs=1e-15)


def test_mix_accepts_scalars_and_vectors() -> None:
    g = preset("triangle-3")
    m1 = mix(g, 0.1, 0.2, 0.3)  # type: ignore[arg-type]
    mv = mix(g, np.array([0.1, 0.0]), np.array([0.2, 0.0]), np.array([0.3, 0.0]))
    assert m1.duty.shape == (1, 3) and mv.duty.shape == (2, 3)
    assert np.allclose(m1.duty[0], mv.duty[0]) and np.all(mv.duty[1] == 0.0)


def test_forward_kinematics_is_least_squares_inverse() -> None:
    g = preset("diamond-4")
    twist = np.array([[0.4, -0.1, 0.6]])
    s = surface_speeds(g, twist[:, 0], twist[:, 1], twist[:, 2])
    assert np.allclose(forward_kinematics(g, s), twist, atol=1e-15)


# --- validation ----------------------------------------------------------------------------------

GOOD = {"name": "a", "px_m": 0.1, "py_m": 0.0, "dir_x": 0.0, "dir_y": 1.0}


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"px_m": math.nan}, "a.px_m"),
        ({"py_m": math.inf}, "a.py_m"),
        ({"dir_x": True}, "a.dir_x"),
        ({"dir_x": 1.0}, "a.dir"),
        ({"dir_y": 0.5}, "a.dir"),
        ({"gain_duty_per_m_s": 0.0}, "a.gain_duty_per_m_s"),
        ({"gain_duty_per_m_s": -1.0}, "a.gain_duty_per_m_s"),
        ({"sign": 0}, "a.sign"),
        ({"sign": True}, "a.sign"),
        ({"sign": 1.0}, "a.sign"),
        ({"deadband_duty": 1.0}, "a.deadband_duty"),
        ({"deadband_duty": -0.1}, "a.deadband_duty"),
        ({"name": ""}, "name"),
    ],
)
def test_bad_ball_rejected_with_field(change: dict[str, object], field: str) -> None:
    with pytest.raises(InvalidParameter) as exc:
        Ball(**{**GOOD, **change})  # type: ignore[arg-type]
    assert exc.value.field == field


def test_bad_geometry_rejected() -> None:
    a = Ball("a", 0.2, 0.0, 0.0, 1.0)
    b = Ball("b", -0.2, 0.0, 0.0, 1.0)
    c = Ball("c", 0.0, 0.2, 1.0, 0.0)
    with pytest.raises(InvalidParameter) as exc:
        DriveGeometry("two", (a, b))
    assert exc.value.field == "balls" and "3" in exc.value.rule
    # All three drive along x from points on the x axis: no lateral motion, no yaw.
    collinear = (Ball("a", 0.0, 0.0, 1.0, 0.0), Ball("b", 0.5, 0.0, 1.0, 0.0), Ball("c", -0.5, 0.0, 1.0, 0.0))
    with pytest.raises(InvalidParameter) as exc:
        DriveGeometry("rank2", collinear)
    assert "rank" in exc.value.rule
    with pytest.raises(InvalidParameter) as exc:
        DriveGeometry("dup", (a, Ball("a", -0.2, 0.0, 0.0, 1.0), c))
    assert "unique" in exc.value.rule
    assert DriveGeometry("ok", (a, b, c)).motor_count == 3


def test_geometry_json_round_trip_and_errors_name_the_ball() -> None:
    for g in geometries():
        assert DriveGeometry.from_json(g.to_json()) == g
    data = preset("diamond-4").to_json()
    bad = {**data, "balls": [dict(b) for b in data["balls"]]}  # type: ignore[attr-defined]
    bad["balls"][2]["dir_x"] = 0.7  # type: ignore[index]
    with pytest.raises(InvalidParameter) as exc:
        DriveGeometry.from_json(bad)
    assert exc.value.field == "geometry.balls[2].dir"
    bad["balls"][2] = {**bad["balls"][2], "dir_x": 0.0, "wheel": 1}  # type: ignore[index]
    with pytest.raises(InvalidParameter) as exc:
        DriveGeometry.from_json(bad)
    assert exc.value.field == "geometry.balls[2].wheel"
    del bad["balls"][2]["wheel"]  # type: ignore[attr-defined]
    del bad["balls"][1]["px_m"]  # type: ignore[attr-defined]
    with pytest.raises(InvalidParameter) as exc:
        DriveGeometry.from_json(bad)
    assert exc.value.field == "geometry.balls[1].px_m"
    with pytest.raises(InvalidParameter) as exc:
        DriveGeometry.from_json({"balls": "xyz"})
    assert exc.value.field == "geometry.balls"
    with pytest.raises(InvalidParameter) as exc:
        DriveGeometry.from_json({"balls": data["balls"][:2]})  # type: ignore[index]
    assert exc.value.field == "geometry.balls"
