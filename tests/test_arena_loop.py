"""The arena bound in the real control loop (ThreadHost: serial driver ↔ pty ↔ emulator ↔
simulated atom robot, its simulated camera): jog and closed-loop runs stop inside the arena."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from omniball.planner.plan import WaypointMode
from omniball.planner.state import Pose2D
from omniball.planner.waypoints import Waypoint
from omniball.server.app import open_console
from omniball.server.console.service import ConsoleService
from omniball.server.settings import Settings
from omniball.server.storage import RunStatus, open_database
from omniball.web.service import Busy, Rejected

from tests.lease_util import operator
from tests.serverproc import wait_for

HALF = 1.25  # the robot (0.25 m radius) starts at the origin, its edge 1 m from each wall
RADIUS = 0.25
#: The footprint may pass the boundary by this much (m): rounding, and the camera's noise
#: (σ 5 mm) in a mean of 10 frames.
SLACK_M = 0.005


def _console(tmp_path: Path, **kw: object) -> Iterator[ConsoleService]:
    kw.setdefault("control", "thread")  # the emulator and the robot reachable in-process
    settings = Settings(
        db=str(tmp_path / "arena.db"),
        viser=False,
        arena_half_size_m=HALF,
        **kw,  # type: ignore[arg-type]
    ).validated()
    db = open_database(settings.db)
    svc = open_console(settings, db, api_base="http://127.0.0.1:1")
    svc.start()
    try:
        yield svc
    finally:
        svc.close()
        db.close()


@pytest.fixture
def console(tmp_path: Path) -> Iterator[ConsoleService]:
    yield from _console(tmp_path)


def _true_pose(svc: ConsoleService) -> Pose2D:
    robot = svc.host.hardware.robot  # type: ignore[attr-defined]
    pose: Pose2D = robot.true_pose()
    return pose


def _jog_for(
    svc: ConsoleService, vx: float, vy: float, seconds: float, true: list[Pose2D] | None = None
) -> list[Pose2D]:
    """Hold the jog input for ``seconds`` (messages at 20 Hz); the measured poses seen (and
    the simulated robot's true poses into ``true``)."""
    op = operator(svc)
    poses: list[Pose2D] = []
    end = time.monotonic() + seconds
    arm_tries = 3
    while time.monotonic() < end:
        try:
            svc.jog(vx, vy, 0.0, op)
        except Busy as exc:
            # A loaded 2-core host can miss the ARM's ACK deadline (or the previous session
            # is still being written): not what these tests are about, so try again.
            arm_tries -= 1
            if arm_tries < 0 or not str(exc).startswith(("cannot arm", "run ")):
                raise AssertionError(f"{exc}; loop: {svc.host.snapshot()}") from None
            time.sleep(0.5)
        pose = svc.host.snapshot().measured_pose
        if pose is not None:
            poses.append(pose)
        if true is not None:
            true.append(_true_pose(svc))
        time.sleep(0.05)
    return poses


def test_jog_toward_a_wall_stops_inside_and_jogging_away_still_works(console: ConsoleService) -> None:
    svc = console
    assert wait_for(lambda: svc.host.snapshot().measured_pose is not None, 3.0)
    # Full jog speed (0.5 m/s) at the +x wall until it is there (about 2.5 s), then 2.5 s
    # more pushing: 2.5 m of travel without the bound.
    true: list[Pose2D] = []
    assert _jog_until(svc, 1.0, 0.0, lambda p: p.x_m + RADIUS >= HALF - 0.05, true, 15.0)
    poses = _jog_for(svc, 1.0, 0.0, 2.5, true)
    reach = max(p.x_m for p in true) + RADIUS
    assert reach <= HALF + SLACK_M, f"the robot's edge reached x = {reach:.3f} m (wall at {HALF} m)"
    stopped = sum(p.x_m for p in poses[-10:]) / 10  # measured, at rest against the wall
    assert HALF - 0.1 <= stopped + RADIUS <= HALF + SLACK_M, stopped
    # And sideways along the wall, then straight away from it: both still move.
    assert _jog_until(svc, 0.0, 1.0, lambda p: p.y_m - poses[-1].y_m >= 0.2, true, 15.0)
    assert max(p.x_m for p in true) + RADIUS <= HALF + SLACK_M
    assert _jog_until(svc, -1.0, 0.0, lambda p: stopped - p.x_m >= 0.3, None, 15.0)


def _jog_until(
    svc: ConsoleService,
    vx: float,
    vy: float,
    done: Callable[[Pose2D], bool],
    true: list[Pose2D] | None = None,
    timeout_s: float = 5.0,
) -> bool:
    """Jog until the measured pose satisfies ``done`` (True), or ``timeout_s`` has passed
    (False). Slow under load (late messages trip the dead-man), so wait for it."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if any(done(p) for p in _jog_for(svc, vx, vy, 0.2, true)):
            return True
    return False


def test_jog_without_a_pose_source_is_bounded_on_the_estimate(tmp_path: Path) -> None:
    for svc in _console(tmp_path, pose="none"):
        assert svc.host.snapshot().measured_pose is None
        estimates: list[float] = []
        op = operator(svc)
        end, pushed = time.monotonic() + 15.0, None
        while time.monotonic() < (pushed or end):  # toward the -y wall, then 2 s more pushing
            svc.jog(0.0, -1.0, 0.0, op)
            est = svc.host.snapshot().planned_pose  # a jog's estimate: its integrated command
            if est is not None:
                estimates.append(est.y_m)
                if pushed is None and -est.y_m + RADIUS >= HALF - 0.05:
                    pushed = time.monotonic() + 2.0
            time.sleep(0.05)
        svc.jog_release(op)
        assert wait_for(lambda s=svc: s.host.snapshot().mode.value == "idle", 5.0)
        # The estimate stops at the boundary (less the loop's 1.5 cm margin) ...
        assert HALF - 0.1 <= -min(estimates) + RADIUS <= HALF, min(estimates)
        # ... and so does the robot, off by what the open-loop estimate misses: the atom robot
        # drives a few % off its command (more on a loaded host, whose late ticks the estimate
        # does not see). Unbounded, it ended 1 m past the wall.
        true = _true_pose(svc)
        assert -true.y_m + RADIUS <= HALF + 0.25, true
        # A new jog session goes on from the estimate where the last one ended, not from the
        # origin: it cannot win another metre.
        again = _jog_for(svc, 0.0, -1.0, 2.0)
        assert again == []  # (no measured pose)
        assert _true_pose(svc).y_m >= true.y_m - 0.02, (_true_pose(svc), true)


def test_closed_loop_feedback_is_bounded_at_the_wall(tmp_path: Path) -> None:
    """A closed-loop run to a goal on the boundary, with a feedback gain that overshoots: the
    bound stops the overshoot at the wall (open loop, or without the bound, it goes past).
    The loop in its child process, as ``omniball serve`` runs it (real-time priority)."""
    for svc in _console(tmp_path, control="process"):
        assert wait_for(lambda s=svc: s.host.snapshot().measured_pose is not None, 3.0)
        op = operator(svc)
        goal = HALF - RADIUS
        run_id = svc.start_run(
            [Waypoint(0.0, 0.0, 0.0), Waypoint(goal, 0.0, 0.0)], WaypointMode.STOP, op, closed_loop=True
        )
        xs: list[float] = []
        while svc.wait_run(run_id, 0.02) is None:
            pose = svc.host.snapshot().measured_pose
            if pose is not None:
                xs.append(pose.x_m)
        assert svc.db.get_run(run_id).status is RunStatus.COMPLETED, svc.end_reason(run_id)
        # Means of 5 frames (the camera's σ is 5 mm): unbounded, the robot passed the goal by
        # 1.2-1.4 cm; bounded, it stops POSE_MARGIN_M (1.5 cm) short of the boundary.
        smooth = [sum(xs[i : i + 5]) / 5 for i in range(len(xs) - 4)]
        assert max(smooth) + RADIUS <= HALF, max(smooth)
        assert math.isclose(xs[-1], goal, abs_tol=0.03), xs[-1]


def test_a_robot_put_down_outside_is_refused_a_lead_in_and_can_only_jog_back(tmp_path: Path) -> None:
    """The lead-in from the measured pose is part of the plan: from outside it is refused.
    Jogging further out does nothing; jogging back in moves."""
    for svc in _console(tmp_path):
        robot = svc.host.hardware.robot  # type: ignore[attr-defined]
        robot.reset(Pose2D(1.5, 0.0, 0.0))  # carried by hand, its edge 0.5 m past the wall
        assert wait_for(lambda s=svc: (s.host.snapshot().measured_pose or Pose2D(0, 0, 0)).x_m > 1.4, 3.0)
        op = operator(svc)
        with pytest.raises(
            Rejected, match=r"^the robot's measured pose \(1\.5\d, -?0\.0\d\) m is outside the arena"
        ):
            svc.start_run([Waypoint(0.0, 0.0, 0.0), Waypoint(0.5, 0.0, 0.0)], WaypointMode.STOP, op)
        assert svc.db.list_runs() == []
        out = _jog_for(svc, 1.0, 0.0, 1.0)
        assert max(p.x_m for p in out) <= 1.5 + SLACK_M + 0.01  # no further out (camera noise)
        assert _jog_until(svc, -1.0, 0.0, lambda p: p.x_m <= 1.2, None, 15.0)
