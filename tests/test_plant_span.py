"""SimulatedRobot held at a duty for a whole span in one ``step`` (what the emulators now do,
``steps_any_span``) against the 1 ms sub-steps they used before: same pose, twist and encoders
to round-off, with and without slip noise, for random duty programs and spans."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.drivers.sim.firmware import MAX_SUBSTEP_S, FirmwareEmulator, step_plant
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.truth import truth_preset

POSE_TOL_M = 1e-9
HEADING_TOL_RAD = 1e-9

_duty = st.floats(-1.0, 1.0, allow_nan=False)
_program = st.lists(
    st.tuples(st.lists(_duty, min_size=4, max_size=4), st.floats(0.0, 0.05), st.booleans()),
    min_size=1,
    max_size=25,
)


def _sub_stepped(robot: SimulatedRobot, duty: tuple[float, ...], span_s: float) -> None:
    steps = max(1, math.ceil(span_s / MAX_SUBSTEP_S - 1e-9))
    for _ in range(steps):
        robot.step(duty, span_s / steps)


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["ideal", "atom"]), st.integers(0, 1000), _program)
def test_one_step_per_span_equals_1ms_sub_steps(
    preset_name: str, seed: int, program: list[tuple[list[float], float, bool]]
) -> None:
    truth = truth_preset(preset_name)
    whole, sub = SimulatedRobot(truth, seed=seed), SimulatedRobot(truth, seed=seed)
    for duty_list, span_s, observe in program:
        duty = tuple(duty_list)
        step_plant(whole, duty, span_s)
        _sub_stepped(sub, duty, span_s)
        if observe:  # an observation flushes: compare there, as telemetry and camera do
            a, b = whole.true_pose(), sub.true_pose()
            assert abs(a.x_m - b.x_m) <= POSE_TOL_M and abs(a.y_m - b.y_m) <= POSE_TOL_M
            assert abs(a.heading_rad - b.heading_rad) <= HEADING_TOL_RAD
            assert all(
                abs(p - q) <= 1 for p, q in zip(whole.encoder_counts(), sub.encoder_counts(), strict=True)
            )
    assert math.isclose(whole.elapsed_s, sub.elapsed_s, rel_tol=0.0, abs_tol=1e-12)
    a, b = whole.true_pose(), sub.true_pose()
    assert abs(a.x_m - b.x_m) <= POSE_TOL_M and abs(a.y_m - b.y_m) <= POSE_TOL_M
    ta, tb = whole.true_twist(), sub.true_twist()
    assert abs(ta.vx_m_s - tb.vx_m_s) <= 1e-9 and abs(ta.vy_m_s - tb.vy_m_s) <= 1e-9
    assert abs(ta.wz_rad_s - tb.wz_rad_s) <= 1e-9


def test_the_emulator_hands_the_robot_whole_spans() -> None:
    robot = SimulatedRobot(truth_preset("ideal"))
    calls: list[float] = []
    step = robot.step

    def recording_step(duty: tuple[float, ...], dt_s: float) -> None:
        calls.append(dt_s)
        step(duty, dt_s)

    robot.step = recording_step  # type: ignore[method-assign]
    emu = FirmwareEmulator(robot, telemetry_period_s=0.01)
    emu.advance(0.0)
    emu.advance(0.035)
    # Telemetry at 10, 20, 30 ms cuts the span: four calls, not 35 one-millisecond ones.
    assert len(calls) == 4
    assert math.isclose(sum(calls), 0.035, abs_tol=1e-12)
