"""The simulated true robot, its camera and the virtual-clock lockstep link."""

from __future__ import annotations

import itertools
import json
import math
import statistics
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.drivers.errors import CommandRejected, LinkError
from omniball.drivers.protocol import ControllerState
from omniball.drivers.sim.camera import SimulatedCamera
from omniball.drivers.sim.faults import FaultConfig
from omniball.drivers.sim.lockstep import LockstepLink
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.truth import TruthParams, truth_preset
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import preset
from omniball.planner.params import ATOM_GEN2
from omniball.planner.plan import Plan, plan_path
from omniball.planner.state import Pose2D, Twist2D
from omniball.planner.waypoints import waypoints_from_json
from omniball.server.lab.virtual_clock import ExecutionResult, execute_open_loop

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
ATOM = truth_preset("atom")
IDEAL = truth_preset("ideal")
QUIET_ATOM = replace(ATOM, slip_sigma=0.0)


def example_plan(name: str, dt_s: float = 0.01) -> Plan:
    wps = waypoints_from_json(json.loads((EXAMPLES / f"{name}.json").read_text()))
    return plan_path(wps, ATOM_GEN2, preset("diamond-4"), dt_s)


def hold(robot: SimulatedRobot, duty: tuple[float, ...], seconds: float, dt_s: float = 0.001) -> None:
    for _ in range(round(seconds / dt_s)):
        robot.step(duty, dt_s)


# --- ideal robot through the real protocol ------------------------------------------------------
@pytest.mark.parametrize("name", ["line_3m", "rotate_90", "l_path_3x3"])
def test_ideal_robot_follows_plan_within_1mm_through_protocol(name: str) -> None:
    plan = example_plan(name)
    link = LockstepLink(IDEAL)
    result = execute_open_loop(plan, link)
    assert result.final_position_error_m < 1e-3
    assert abs(result.final_heading_error_deg) < 0.05
    assert result.max_position_error_m < 1e-3
    assert float(abs(result.heading_error_rad).max()) < math.radians(0.05)
    assert result.true_final_position_error_m < 1e-3
    # The camera saw the whole run at 30 Hz, and every setpoint went through the emulator.
    assert len(result.t_s) >= int((plan.duration_s + 0.9) * 30)
    assert result.t_s[-1] > plan.duration_s + 0.9
    counters = link.emulator.counters
    assert counters.setpoints_accepted == result.setpoints_sent
    assert counters.frames_rx_bad == 0
    assert result.telemetry_frames >= int((plan.duration_s + 1.0) / 0.01) - 1


def test_lockstep_host_waits_for_late_replies_and_gives_up_on_a_silent_controller() -> None:
    link = LockstepLink(IDEAL, faults=FaultConfig(reply_delay_s=0.05))
    assert link.hello().motor_count == 4
    assert link.now_s == pytest.approx(0.05, abs=2e-3)  # the virtual clock ran while waiting
    assert link.arm().state is ControllerState.ARMED
    silent = LockstepLink(IDEAL, faults=FaultConfig(silent=True))
    with pytest.raises(LinkError):
        silent.hello()
    armed_twice = LockstepLink(IDEAL)
    armed_twice.hello()
    armed_twice.arm()
    with pytest.raises(CommandRejected):
        armed_twice.arm()


def test_ideal_robot_at_a_coarser_setpoint_rate_still_arrives() -> None:
    plan = example_plan("line_3m", dt_s=0.01)
    result = execute_open_loop(plan, LockstepLink(IDEAL), dt_s=0.05)
    assert result.true_final_position_error_m < 5e-3


def test_encoders_in_telemetry_match_distance_travelled() -> None:
    plan = example_plan("line_3m")
    link = LockstepLink(IDEAL)
    execute_open_loop(plan, link)
    tel = link.telemetry()
    assert tel is not None
    counts = IDEAL.encoder_counts_per_m * 3.0
    # diamond-4: left drives along -x, right along +x, front and rear sideways.
    assert tel.encoders[1] == pytest.approx(-counts, abs=2)
    assert tel.encoders[3] == pytest.approx(counts, abs=2)
    assert tel.encoders[0] == 0 and tel.encoders[2] == 0


# --- rate limits --------------------------------------------------------------------------------
def world_velocity(robot: SimulatedRobot) -> Twist2D:
    """The pre-slip velocity in the world frame (where the linear limits apply) and ω."""
    tw, th = robot.drive_twist(), robot.true_pose().heading_rad
    c, s = math.cos(th), math.sin(th)
    return Twist2D(c * tw.vx_m_s - s * tw.vy_m_s, s * tw.vx_m_s + c * tw.vy_m_s, tw.wz_rad_s)


duty_vectors = st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False) for _ in range(4)])
programs = st.lists(st.tuples(duty_vectors, st.integers(1, 400)), min_size=1, max_size=8)


@settings(max_examples=60, deadline=None)
@given(programs)
def test_drive_twist_respects_true_accel_decel_and_speed_limits(
    program: list[tuple[tuple[float, ...], int]],
) -> None:
    robot = SimulatedRobot(ATOM)
    lin, ang = ATOM.limits.linear, ATOM.limits.angular
    dt = 0.001
    eps = 1e-9
    prev = world_velocity(robot)
    for duty, ms in program:
        for _ in range(ms):
            robot.step(duty, dt)
            now = world_velocity(robot)
            for v0, v1, dv, lim in (
                (
                    math.hypot(prev.vx_m_s, prev.vy_m_s),
                    math.hypot(now.vx_m_s, now.vy_m_s),
                    math.hypot(now.vx_m_s - prev.vx_m_s, now.vy_m_s - prev.vy_m_s),
                    lin,
                ),
                (abs(prev.wz_rad_s), abs(now.wz_rad_s), abs(now.wz_rad_s - prev.wz_rad_s), ang),
            ):
                # Speed grows at most at accel, shrinks at most at decel; it turns no faster.
                assert v1 - v0 <= lim.accel * dt + eps
                assert v0 - v1 <= lim.decel * dt + eps
                assert dv <= max(lim.accel, lim.decel) * dt + eps
                assert v1 <= lim.max_speed + eps
            prev = now


def test_ramps_run_at_exactly_the_true_limits() -> None:
    # Atom limits on matched motors, so that driving forward does not yaw.
    truth = replace(QUIET_ATOM, geometry=preset("diamond-4"))
    robot = SimulatedRobot(truth)
    lim = truth.limits
    forward = (0.0, -0.97, 0.0, 0.97)  # left and right flat out: asks for more than max speed
    hold(robot, forward, 0.5)
    assert robot.drive_twist().vx_m_s == pytest.approx(lim.linear.accel * 0.5, rel=1e-9)
    hold(robot, forward, 3.0)
    assert robot.drive_twist().vx_m_s == pytest.approx(lim.linear.max_speed, rel=1e-9)
    hold(robot, (0.0, 0.0, 0.0, 0.0), 0.5)
    expected = lim.linear.max_speed - lim.linear.decel * 0.5
    assert robot.drive_twist().vx_m_s == pytest.approx(expected, rel=1e-9)

    spin = (0.3, 0.3, 0.3, 0.3)
    robot = SimulatedRobot(truth)
    hold(robot, spin, 0.4)
    assert robot.drive_twist().wz_rad_s == pytest.approx(lim.angular.accel * 0.4, rel=1e-9)
    w_top = robot.drive_twist().wz_rad_s
    # Reversing the command brakes at decel down to zero, then speeds up at accel.
    reverse = tuple(-d for d in spin)
    t_stop = w_top / lim.angular.decel
    hold(robot, reverse, round(t_stop + 0.1, 3))
    expected_w = -lim.angular.accel * (round(t_stop + 0.1, 3) - t_stop)
    assert robot.drive_twist().wz_rad_s == pytest.approx(expected_w, abs=1e-9)


def test_deadband_duty_below_it_does_not_move_the_robot() -> None:
    deadbands = [b.deadband_duty for b in ATOM.geometry.balls]
    below = tuple(0.99 * d for d in deadbands)
    robot = SimulatedRobot(QUIET_ATOM)
    hold(robot, below, 1.0)
    assert robot.true_pose() == Pose2D(0.0, 0.0, 0.0)
    assert robot.encoder_counts() == (0, 0, 0, 0)
    above = tuple(d + 0.01 for d in deadbands)
    hold(robot, above, 1.0)
    assert abs(robot.true_pose().heading_rad) > 0.01


def test_encoder_counts_follow_ball_surface_travel() -> None:
    robot = SimulatedRobot(IDEAL)
    hold(robot, (0.0, -0.4, 0.0, 0.4), 2.0)
    hold(robot, (0.0, 0.0, 0.0, 0.0), 2.0)
    x = robot.true_pose().x_m
    assert x > 0.5
    k = IDEAL.encoder_counts_per_m
    left, right = robot.encoder_counts()[1], robot.encoder_counts()[3]
    assert left == pytest.approx(-k * x, abs=1) and right == pytest.approx(k * x, abs=1)
    # A spin: every ball's surface travels r·Δθ, whatever the heading.
    robot = SimulatedRobot(IDEAL)
    hold(robot, (0.2, 0.2, 0.2, 0.2), 1.0)
    hold(robot, (0.0, 0.0, 0.0, 0.0), 1.0)
    arc = 0.25 * robot.true_pose().heading_rad
    for c in robot.encoder_counts():
        assert c == pytest.approx(k * arc, abs=1)


def test_slip_moves_the_body_but_not_the_encoders() -> None:
    duty = (0.0, -0.4, 0.0, 0.4)
    clean, slippy = SimulatedRobot(QUIET_ATOM), SimulatedRobot(replace(ATOM, slip_sigma=0.1))
    hold(clean, duty, 2.0)
    hold(slippy, duty, 2.0)
    # The balls turn as commanded (within a count or two: slip turns the heading a little,
    # and with it the direction the robot has to accelerate in); the body goes elsewhere.
    for c, s in zip(clean.encoder_counts(), slippy.encoder_counts(), strict=True):
        assert abs(c - s) <= 2
    a, b = clean.true_pose(), slippy.true_pose()
    assert math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) > 5e-3


def test_long_pieces_agree_with_fine_observation_and_a_brute_force_reference() -> None:
    # Spin and drive at once from rest (0.53 m/s, 1.07 rad/s), the hardest case for the
    # piecewise integration: the target velocity turns with the heading.
    duty = (0.35, -0.05, -0.1, 0.45)
    coarse, fine = SimulatedRobot(QUIET_ATOM), SimulatedRobot(QUIET_ATOM)
    coarse.step(duty, 3.0)
    for _ in range(30_000):
        fine.step(duty, 1e-4)
        fine.true_pose()  # forces pieces of at most 0.1 ms
    a, b = coarse.true_pose(), fine.true_pose()
    assert math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < 1e-6
    assert a.heading_rad == pytest.approx(b.heading_rad, abs=1e-9)
    assert math.hypot(a.x_m, a.y_m) > 0.5
    # Independent reference, brute force at 10 µs: ω ramps to its command; the world velocity
    # chases the commanded body velocity turned to the current heading, at the accel limit.
    cmd = coarse.commanded_twist()
    lim = QUIET_ATOM.limits
    px = py = th = vx = vy = w = 0.0
    h = 1e-5
    for _ in range(300_000):
        w = math.copysign(min(abs(w) + lim.angular.accel * h, abs(cmd.wz_rad_s)), cmd.wz_rad_s)
        c, s = math.cos(th + w * h), math.sin(th + w * h)
        tx, ty = c * cmd.vx_m_s - s * cmd.vy_m_s, s * cmd.vx_m_s + c * cmd.vy_m_s
        gap = math.hypot(tx - vx, ty - vy)
        rate = lim.linear.accel if vx * (tx - vx) + vy * (ty - vy) >= 0.0 else lim.linear.decel
        step = min(1.0, rate * h / gap) if gap > 0.0 else 0.0
        nvx, nvy = vx + (tx - vx) * step, vy + (ty - vy) * step
        px, py, th = px + 0.5 * (vx + nvx) * h, py + 0.5 * (vy + nvy) * h, th + w * h
        vx, vy = nvx, nvy
    assert math.hypot(a.x_m - px, a.y_m - py) < 3e-5
    assert a.heading_rad == pytest.approx(th, abs=1e-4)


def test_robot_rejects_bad_input() -> None:
    with pytest.raises(InvalidParameter, match="motor_count"):
        SimulatedRobot(ATOM, motor_count=3)
    robot = SimulatedRobot(ATOM)
    with pytest.raises(InvalidParameter, match="duty"):
        robot.step((0.1, 0.2), 0.001)
    bad = (0.1, 0.2, math.nan, 0.0)
    for _ in range(2):  # a rejected tuple stays rejected
        with pytest.raises(InvalidParameter, match=r"duty\[2\]"):
            robot.step(bad, 0.001)
    with pytest.raises(InvalidParameter, match="dt_s"):
        robot.step((0.0, 0.0, 0.0, 0.0), -1.0)


# --- truth parameters ---------------------------------------------------------------------------
def test_truth_json_round_trip_and_errors() -> None:
    for truth in (ATOM, IDEAL):
        again = TruthParams.from_json(json.loads(json.dumps(truth.to_json())))
        assert again == truth
    with pytest.raises(InvalidParameter, match=r"truth\.limits\.linear\.accel_m_s2"):
        data = ATOM.to_json()
        data["limits"]["linear"]["accel_m_s2"] = -1.0
        TruthParams.from_json(data)
    with pytest.raises(InvalidParameter, match=r"truth\.slip_sigma_fraction"):
        TruthParams.from_json(dict(ATOM.to_json(), slip_sigma_fraction=2.0))
    with pytest.raises(InvalidParameter, match=r"truth\.colour"):
        TruthParams.from_json(dict(ATOM.to_json(), colour="red"))
    with pytest.raises(InvalidParameter, match="preset"):
        truth_preset("perfect")
    minimal = TruthParams.from_json({"limits": ATOM_GEN2.to_json(), "geometry": "diamond-4"})
    assert minimal.geometry == preset("diamond-4") and minimal.limits == ATOM_GEN2


# --- camera -------------------------------------------------------------------------------------
def test_camera_rate_latency_and_first_frame() -> None:
    robot = SimulatedRobot(IDEAL)
    cam = SimulatedCamera(robot, rate_hz=30.0, latency_s=0.05, sigma_m=0.0, sigma_deg=0.0)
    seen = []
    for ms in range(10_001):
        now = ms / 1000.0
        robot.step((0.0, -0.3, 0.0, 0.3), 0.001 if ms else 0.0)
        cam.update(now)
        sample = cam.latest()
        if now < 0.05:
            assert sample is None
        else:
            assert sample is not None
            age = now - sample.t_s
            assert 0.05 - 1e-9 <= age <= 0.05 + 1 / 30 + 1e-3
        seen += cam.drain()
    assert 299 <= len(seen) <= 301
    gaps = [b.t_s - a.t_s for a, b in itertools.pairwise(seen)]
    # Updates every 1 ms: each frame is taken at the first update at or after its slot.
    assert all(abs(g - 1 / 30) <= 1e-3 + 1e-9 for g in gaps)
    assert statistics.mean(gaps) == pytest.approx(1 / 30, rel=1e-3)
    cam.close()
    assert cam.latest() is None


def test_camera_reports_true_pose_at_capture_time() -> None:
    link = LockstepLink(IDEAL)
    link.hello()
    link.arm()
    truth_at: dict[float, Pose2D] = {0.0: Pose2D(0.0, 0.0, 0.0)}
    for _ in range(200):
        link.send_duty([0.1, -0.3, 0.1, 0.3])
        nxt = link.camera.next_capture_s
        assert nxt is not None
        link.advance(nxt - link.now_s)  # stop exactly at the capture: read the truth there
        truth_at[link.now_s] = link.robot.true_pose()
    samples = link.camera.drain()
    assert len(samples) > 100
    for s in samples:
        true = truth_at[s.t_s]
        assert (s.pose.x_m, s.pose.y_m) == (true.x_m, true.y_m)
        assert s.pose.heading_rad == pytest.approx(math.remainder(true.heading_rad, math.tau), abs=1e-12)


def test_camera_noise_has_the_configured_sigma() -> None:
    robot = SimulatedRobot(IDEAL, pose=Pose2D(1.0, 2.0, 0.5))
    cam = SimulatedCamera(robot, rate_hz=100.0, latency_s=0.0, sigma_m=0.005, sigma_deg=0.5, seed=3)
    for k in range(3000):
        robot.step((0.0, 0.0, 0.0, 0.0), 0.01)
        cam.update(k * 0.01)
    samples = cam.drain()
    assert len(samples) == 3000
    xs = [s.pose.x_m for s in samples]
    ys = [s.pose.y_m for s in samples]
    hs = [math.degrees(s.pose.heading_rad - 0.5) for s in samples]
    for values, centre, sigma in ((xs, 1.0, 0.005), (ys, 2.0, 0.005), (hs, 0.0, 0.5)):
        assert statistics.pstdev(values) == pytest.approx(sigma, rel=0.08)
        assert abs(statistics.mean(values) - centre) < 4 * sigma / math.sqrt(len(values))


# --- the atom robot open loop: the paper's three experiments -------------------------------------
SEEDS = (0, 1, 2)


def atom_runs(name: str) -> list[ExecutionResult]:
    plan = example_plan(name)
    return [execute_open_loop(plan, LockstepLink(ATOM, seed=s)) for s in SEEDS]


def test_atom_rotation_90_is_a_few_degrees_short() -> None:
    runs = atom_runs("rotate_90")
    heading = [r.final_heading_error_deg for r in runs]
    # Paper §VII: 4° ± 1.2° over five runs. Tuned: -4.4° mean over seeds 0..4.
    assert all(-7.0 < h < -2.0 for h in heading)
    assert -5.5 < statistics.mean(heading) < -3.3
    assert all(r.final_position_error_m < 0.05 for r in runs)


def test_atom_line_3m_ends_about_12cm_off() -> None:
    runs = atom_runs("line_3m")
    pos = [r.final_position_error_m for r in runs]
    # Paper §VII: 12 cm ± 3 cm. Tuned: 13 cm mean over seeds 0..4.
    assert all(0.07 < p < 0.20 for p in pos)
    assert 0.09 < statistics.mean(pos) < 0.17
    assert all(r.final_pose.x_m < 3.0 for r in runs)  # short, not long
    assert len({round(p, 6) for p in pos}) == len(pos)  # the seeds do change the outcome


def test_atom_l_path_errors_are_of_the_papers_order() -> None:
    runs = atom_runs("l_path_3x3")
    pos = [r.final_position_error_m for r in runs]
    heading = [r.final_heading_error_deg for r in runs]
    # Paper §VII: 4.5° ± 1.5° after the turn, ~15 cm ± 6 cm. Tuned: 18 cm, -5.4° (seeds 0..4).
    assert all(0.06 < p < 0.32 for p in pos)
    assert 0.10 < statistics.mean(pos) < 0.26
    assert all(-8.5 < h < -2.5 for h in heading)
