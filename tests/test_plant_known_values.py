"""SimulatedRobot on a fixed duty program against values recorded before its hot path was
restructured (issue 18: the pieces split by responsibility, cos/sin kept with the heading).

The program drives straight, spins, turns while translating, stops and reverses, stepped
every 10 ms with the encoders read each tick (what the firmware emulator does). A change to
the model or to its integration moves these numbers; a speed-up must not.
"""

from __future__ import annotations

import pytest
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.truth import truth_preset

#: (duty per motor, seconds held)
PROGRAM = (
    ((0.6, 0.6, 0.6, 0.6), 0.4),
    ((0.5, -0.5, 0.5, -0.5), 0.3),
    ((0.7, 0.2, -0.3, 0.4), 0.25),
    ((0.0, 0.0, 0.0, 0.0), 0.3),
    ((-0.4, 0.9, 0.1, -0.8), 0.35),
    ((0.3, 0.3, 0.35, 0.3), 0.5),
)
#: preset, seed, final (x_m, y_m, heading_rad), encoder counts; recorded at commit 53a023b.
KNOWN = [
    ("ideal", 0, (-0.056158267112730295, -0.006967715788594093, 0.09899890946625674), (271, 963, 323, -369)),
    ("ideal", 7, (-0.056158267112730295, -0.006967715788594093, 0.09899890946625674), (271, 963, 323, -369)),
    ("atom", 0, (-0.05435091927588847, 0.06550910918349376, 0.11984945496724118), (1263, 977, -538, -253)),
    ("atom", 7, (-0.055713555980244474, 0.06948814636372218, 0.1212790342229208), (1262, 977, -538, -253)),
]
TOL = 1e-12  # m, rad: round-off of another libm, far below any model change


@pytest.mark.parametrize(("preset", "seed", "pose", "counts"), KNOWN)
def test_fixed_program_reproduces_the_recorded_run(
    preset: str, seed: int, pose: tuple[float, float, float], counts: tuple[int, ...]
) -> None:
    robot = SimulatedRobot(truth_preset(preset), seed=seed)
    for duty, span_s in PROGRAM:
        for _ in range(round(span_s / 0.01)):
            robot.step(duty, 0.01)
            robot.encoder_counts()
    got = robot.true_pose()
    assert got.x_m == pytest.approx(pose[0], abs=TOL)
    assert got.y_m == pytest.approx(pose[1], abs=TOL)
    assert got.heading_rad == pytest.approx(pose[2], abs=TOL)
    assert robot.encoder_counts() == counts
