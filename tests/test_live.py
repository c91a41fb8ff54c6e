"""Experiments, calibration and closed-loop runs on the console's robot in real time: the real
stack (serial driver ↔ pty ↔ firmware emulator ↔ simulated atom robot, the simulated
camera) and a real SQLite file. The in-process host lets a test stop or e-stop mid-run; the
CLI tests run the control loop in its child process, as ``omniball serve`` does."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from omniball.drivers.sim.truth import truth_preset
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.planner.plan import WaypointMode
from omniball.planner.waypoints import Waypoint
from omniball.server.app import open_console
from omniball.server.console.service import ConsoleService
from omniball.server.lab.executors import Cancelled, ExecutorError, RunContext
from omniball.server.lab.experiments import EXPERIMENTS, ensure_param_set, run_experiment
from omniball.server.lab.live_executor import LiveExecutor
from omniball.server.lab.robot_model import CLOSED_LOOP_HEADROOM, RobotModel, model_from_json, model_to_json
from omniball.server.settings import Settings
from omniball.server.storage import Provenance, RunKind, RunStatus, open_database
from omniball.web.service import Rejected

from tests.lease_util import operator
from tests.serverproc import ROOT, wait_for

ATOM = truth_preset("atom")
LINE = (Waypoint(0.0, 0.0, 0.0), Waypoint(3.0, 0.0, 0.0))


def _console(tmp_path: Path, **kw: object) -> Iterator[ConsoleService]:
    settings = Settings(db=str(tmp_path / "live.db"), control="thread", viser=False, **kw).validated()  # type: ignore[arg-type]
    db = open_database(settings.db)
    svc = open_console(settings, db, api_base="http://127.0.0.1:1")
    svc.start()
    operator(svc)
    try:
        yield svc
    finally:
        svc.close()
        db.close()


@pytest.fixture
def console(tmp_path: Path) -> Iterator[ConsoleService]:
    yield from _console(tmp_path)


def test_closed_loop_console_run_ends_on_the_goal(console: ConsoleService) -> None:
    svc = console
    assert wait_for(lambda: svc.host.snapshot().measured_pose is not None, 2.0)
    run_id = svc.start_run(LINE, WaypointMode.STOP, operator(svc), closed_loop=True)
    assert svc.wait_run(run_id, 20.0) is RunStatus.COMPLETED
    run = svc.db.get_run(run_id)
    assert run.meta["closed_loop"] is True
    # Planned at 85 % of the limits: the feedback gets the rest.
    planned_v = run.meta["params"]["linear"]["max_speed_m_s"]  # type: ignore[index]
    assert planned_v == pytest.approx(CLOSED_LOOP_HEADROOM * svc.drive_model().limits.linear.max_speed)
    # The atom robot ends a 3 m line 13 ± 4 cm off open loop (virtual clock); closed loop ≤ 2 cm.
    assert run.metrics["final_position_error_m"] <= 0.02, run.metrics
    assert abs(run.metrics["final_heading_error_deg"]) <= 1.0, run.metrics  # type: ignore[arg-type]


def test_runs_and_jog_mix_with_the_active_sets_calibrated_balls(console: ConsoleService) -> None:
    svc = console
    base = svc.geometry()
    balls = tuple(
        dataclasses.replace(b, gain_duty_per_m_s=0.5) if b.name == "front" else b for b in base.balls
    )
    model = RobotModel(svc.drive_model().limits, DriveGeometry(base.name, balls))
    svc.db.create_param_set("front ball slow", model_to_json(model), Provenance.MANUAL, activate=True)
    assert svc.drive_model().geometry.balls[0].gain_duty_per_m_s == 0.5
    # Sideways the front and rear balls drive: the front one needs 0.5/0.625 of the rear's duty.
    svc.jog(0.0, 1.0, 0.0, operator(svc))
    assert wait_for(lambda: abs(svc.host.snapshot().duty[2]) > 0.05, 2.0)
    front, _, rear, _ = svc.host.snapshot().duty
    svc.jog_release(operator(svc))
    assert abs(front) / abs(rear) == pytest.approx(0.5 / 0.625, rel=1e-6)
    plan = svc.plan(LINE, WaypointMode.STOP)
    assert plan.geometry.balls[0].gain_duty_per_m_s == 0.5


def test_closed_loop_is_refused_without_a_pose_source(tmp_path: Path) -> None:
    for svc in _console(tmp_path, pose="none"):
        with pytest.raises(Rejected, match=r"closed_loop = true: needs a measured pose .*--pose none"):
            svc.start_run(LINE, WaypointMode.STOP, operator(svc), closed_loop=True)
        assert svc.db.list_runs() == []  # nothing half-written
        with pytest.raises(ExecutorError, match="no measured pose"):
            LiveExecutor(svc, operator(svc))


def test_live_experiment_returns_to_the_start_between_repeats(console: ConsoleService) -> None:
    svc = console
    ex = LiveExecutor(svc, operator(svc))
    active = ensure_param_set(svc.db)
    model = model_from_json(active.params, svc.geometry())
    summary = run_experiment(
        svc.db, "rotate90", EXPERIMENTS["rotate90"], model, ex, repeat=2, closed_loop=False, seed=0,
        param_set_id=active.id,
    )  # fmt: skip
    # The atom robot turns short by 4.4 ± 0.7° (virtual clock), the paper's by 4 ± 1.2°.
    mean, _ = summary.stat("heading_error_deg")
    assert -7.0 <= mean <= -2.0, [r.heading_error_deg for r in summary.runs]
    runs = {r.id: r for r in svc.db.list_runs(kind=RunKind.EXPERIMENT)}
    for r in summary.runs:
        stored = runs[r.run_id]
        assert stored.status is RunStatus.COMPLETED
        assert stored.metrics["final_heading_error_deg"] == pytest.approx(r.heading_error_deg)
        ax, ay, ath = stored.meta["anchor"]  # type: ignore[misc]
        # Each repeat started where the session did (the return drove it back).
        assert math.hypot(ax - ex.home.x_m, ay - ex.home.y_m) <= 0.02
        assert abs(math.degrees(ath - ex.home.heading_rad)) <= 1.0
    returns = [r for r in runs.values() if r.meta.get("role") == "return"]
    assert len(returns) >= 1 and all(r.status is RunStatus.COMPLETED for r in returns)


def test_a_run_that_would_leave_the_arena_is_refused(tmp_path: Path) -> None:
    for svc in _console(tmp_path, arena_half_size_m=2.0):
        ex = LiveExecutor(svc, operator(svc))
        model = model_from_json(ensure_param_set(svc.db).params, svc.geometry())
        # Waypoint 1 at 3 m; the robot's 0.25 m radius counts too (the centre stops at 1.75 m).
        msg = r"^line3m: waypoint 1 \(3\.0\d, -?0\.0\d\) m is outside the arena \(±2 m less the robot's 0\.25"
        with pytest.raises(ExecutorError, match=msg):
            run_experiment(svc.db, "line3m", LINE, model, ex, repeat=1, closed_loop=False, seed=0,
                           param_set_id=None)  # fmt: skip
        assert svc.db.list_runs(kind=RunKind.EXPERIMENT) == []
        assert svc.host.snapshot().run_id is None


def _in_thread(fn: Callable[[], None]) -> tuple[threading.Thread, list[BaseException]]:
    errors: list[BaseException] = []

    def target() -> None:
        try:
            fn()
        except BaseException as exc:
            errors.append(exc)

    t = threading.Thread(target=target)
    t.start()
    return t, errors


def test_cancel_aborts_the_running_run(console: ConsoleService) -> None:
    svc = console
    stop = threading.Event()
    ex = LiveExecutor(svc, operator(svc), cancelled=stop.is_set)
    model = model_from_json(ensure_param_set(svc.db).params, svc.geometry())

    def work() -> None:
        run_experiment(
            svc.db, "line3m", LINE, model, ex, repeat=3, closed_loop=False, seed=0, param_set_id=None
        )

    t, errors = _in_thread(work)
    snap = svc.host.snapshot
    assert wait_for(lambda: snap().run_id is not None and snap().elapsed_s > 1.0, 10.0)
    run_id = svc.host.snapshot().run_id
    stop.set()
    t.join(timeout=10.0)
    assert not t.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], Cancelled)
    assert run_id is not None and svc.db.get_run(run_id).status is RunStatus.ABORTED
    assert svc.host.snapshot().run_id is None
    assert len(svc.db.list_runs(kind=RunKind.EXPERIMENT)) == 1  # no further repeat started


def test_estop_during_an_experiment_ends_it_with_the_reason(console: ConsoleService) -> None:
    svc = console
    ex = LiveExecutor(svc, operator(svc))
    model = model_from_json(ensure_param_set(svc.db).params, svc.geometry())
    def work() -> None:
        ctx = RunContext(RunKind.EXPERIMENT, None)
        ex.run_plan(svc.db, LINE, model, closed_loop=True, relative=True, ctx=ctx)

    t, errors = _in_thread(work)
    assert wait_for(lambda: svc.host.snapshot().elapsed_s > 0.5, 10.0)
    svc.estop("anyone")
    t.join(timeout=10.0)
    assert len(errors) == 1 and isinstance(errors[0], ExecutorError)
    assert "estopped: e-stop pressed" in str(errors[0])
    svc.clear_estop(operator(svc))


def _omniball(tmp_path: Path, *argv: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "omniball.server.cli", *argv, "--db", str(tmp_path / "cli.db")],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def test_cli_experiment_live_closed_loop(tmp_path: Path) -> None:
    out = _omniball(tmp_path, "experiment", "line3m", "--live", "--closed-loop", "--repeat", "1", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["robot"].startswith("robot sim ")
    assert data["closed_loop"] is True and data["repeat"] == 1
    assert data["position_error_m"]["mean"] <= 0.02
    db = open_database(str(tmp_path / "cli.db"))
    try:
        run = db.get_run(data["runs"][0]["run_id"])
        assert run.kind is RunKind.EXPERIMENT and run.meta["executor"] == data["robot"]
        assert db.sample_count(run.id) > 400  # 100 Hz for 4.6 s plus the hold
    finally:
        db.close()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (("experiment", "rotate90", "--device", "/dev/tty9"), "--device = '/dev/tty9': only with --live"),
        (("experiment", "rotate90", "--live", "--seed", "3"), "--seed: the live robot has no noise seed"),
        (("experiment", "rotate90", "--live", "--pose", "none"), "no measured pose"),
        (("calibrate", "--pose", "camera"), "--pose = 'camera': only with --live"),
        (
            ("calibrate", "--live", "--robot", "serial", "--device", "/nonexistent/tty"),
            "device = '/nonexistent/tty'",
        ),
    ],
)
def test_cli_live_errors_are_one_line_exit_2(tmp_path: Path, argv: tuple[str, ...], message: str) -> None:
    out = _omniball(tmp_path, *argv, timeout=60.0)
    assert out.returncode == 2, (out.stdout, out.stderr)
    assert message in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "Traceback" not in out.stderr


def _within(new: MotionParams, truth: MotionParams, rel: float) -> list[str]:
    bad = []
    for dof in ("linear", "angular"):
        for q in ("max_speed", "accel", "decel"):
            a, b = getattr(getattr(new, dof), q), getattr(getattr(truth, dof), q)
            if abs(a / b - 1.0) > rel:
                bad.append(f"{dof}.{q}: {a:.4f} vs {b:.4f}")
    return bad


def test_cli_calibrate_live_recovers_the_limits_in_one_iteration(tmp_path: Path) -> None:
    start = time.monotonic()
    out = _omniball(
        tmp_path, "calibrate", "--live", "--experiments", "rotate90", "--repeat", "1",
        "--max-iterations", "1", "--json", "--accept",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["decision"] == "accepted"
    new = MotionParams.from_json(data["new_params"])
    # One probe per DOF in real time, as on the virtual clock: every limit within 5 %.
    assert _within(new, ATOM.limits, 0.05) == [], data["diff"]
    db = open_database(str(tmp_path / "cli.db"))
    try:
        session = db.get_calibration_session(data["session_id"])
        assert str(session.config["executor"]).startswith("robot sim ")
        runs = [r for r in db.list_runs(kind=RunKind.CALIBRATION) if r.calibration_session_id == session.id]
        roles = sorted(str(r.meta.get("role", "validation")) for r in runs)
        assert roles.count("probe") == 2 and "validation" in roles
        active = db.active_param_set()
        assert active is not None and active.id == data["new_param_set_id"]
    finally:
        db.close()
    assert time.monotonic() - start < 240.0
