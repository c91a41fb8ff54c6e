"""One streaming core on two clocks: the virtual clock (``omniball.server.lab.virtual_clock``)
steps the live loop's run sources and records through its ``RunRecorder``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from omniball.drivers.protocol import ControllerState
from omniball.drivers.sim.lockstep import LockstepLink
from omniball.drivers.sim.truth import truth_preset
from omniball.planner.calibrate import Dof
from omniball.planner.calibrate_update import probe_schedule
from omniball.planner.geometry import preset
from omniball.planner.params import ATOM_GEN2
from omniball.planner.plan import WaypointMode, plan_path
from omniball.planner.sample_layout import sample_layout
from omniball.planner.waypoints import Waypoint
from omniball.server.control.recorder import RunRecorder
from omniball.server.control.sources import OPEN_LOOP_HOLD_S, PlanRun, ScheduleRun, make_source
from omniball.server.lab.executors import LockstepExecutor, RunContext, log_from_samples
from omniball.server.lab.robot_model import RobotModel
from omniball.server.lab.virtual_clock import execute_open_loop, stream_schedule
from omniball.server.storage import RunKind, open_database

GEO = preset("diamond-4")
IDEAL = truth_preset("ideal")
WPS = (Waypoint(0.0, 0.0, 0.0), Waypoint(1.0, 0.0, 0.0))
LINE = plan_path(WPS, ATOM_GEN2, GEO, 0.01, WaypointMode.STOP)


def test_an_open_loop_run_sends_exactly_what_the_open_loop_source_steps() -> None:
    ex = execute_open_loop(LINE, LockstepLink(IDEAL), rest_s=OPEN_LOOP_HOLD_S)
    src = make_source(PlanRun(LINE), 4)  # the live loop's source, default hold
    log = ex.log
    assert log.t_cmd_s.shape[0] == math.ceil(LINE.duration_s / 0.01 - 1e-9) + math.ceil(src.hold_s / 0.01)
    for k, t in enumerate(log.t_cmd_s):
        step = src.step(float(t), 0.01, None, 0.0)
        assert tuple(log.duty[k]) == step.duty
        assert log.cmd_vx_m_s[k] == step.command.vx_m_s and bool(log.saturated[k]) == step.saturated
    assert ex.setpoints_sent == log.t_cmd_s.shape[0]


def test_a_probe_sends_exactly_what_the_schedule_source_steps() -> None:
    sched = probe_schedule(Dof.ANGULAR, ATOM_GEN2, GEO)
    log = stream_schedule(sched, LockstepLink(IDEAL))
    src = make_source(ScheduleRun(sched, ATOM_GEN2, hold_s=0.0), 4)
    assert log.duty.shape == sched.duty.shape
    for k, t in enumerate(log.t_cmd_s):
        assert tuple(log.duty[k]) == src.step(float(t), sched.dt_s, None, 0.0).duty


def test_the_recorder_gets_one_row_per_step_with_the_frames_and_the_telemetry() -> None:
    rows: list[np.ndarray] = []  # type: ignore[type-arg]
    rec = RunRecorder(4, rows.append, LINE)
    ex = execute_open_loop(LINE, LockstepLink(IDEAL), recorder=rec)
    lay = sample_layout(4)
    data = rec.rows()
    assert len(rows) == data.shape[0] == ex.log.t_cmd_s.shape[0] and data.shape[1] == lay.width
    assert np.array_equal(data[:, lay.duty], ex.log.duty)
    # Every camera frame of the run once, at its capture time, as the live loop stores them.
    mt = data[:, lay.meas_t]
    assert np.array_equal(mt[np.isfinite(mt)], ex.log.t_meas_s)
    # The controller's applied duty and state come from its telemetry, as on the robot.
    applied = data[:, lay.applied]
    assert np.isfinite(applied).all()
    late = data[:, lay.t] > 0.05
    assert np.abs(applied[late] - data[late][:, lay.duty]).max() <= 0.02 + 1.0 / 32767
    assert set(data[:, lay.controller_state]) == {float(ControllerState.ARMED.value)}
    m = rec.metrics(LINE.duration_s)
    assert m["final_position_error_m"] < 1e-3 and m["samples"] == data.shape[0]


def test_a_virtual_run_is_stored_with_the_recorders_rows_and_metrics(tmp_path: Path) -> None:
    model = RobotModel(ATOM_GEN2, GEO)
    ctx = RunContext(RunKind.EXPERIMENT, None, meta={"experiment": "line"}, seed=3)
    with open_database(tmp_path / "v.db") as db:
        out = LockstepExecutor(IDEAL).run_plan(db, WPS, model, closed_loop=False, relative=True, ctx=ctx)
    with open_database(tmp_path / "v.db") as db:
        table = db.load_samples(out.run_id)
        run = db.get_run(out.run_id)
    assert table.columns == sample_layout(4).columns
    # Applied duty from the first telemetry frame on (the executor's controller sends it at 10 Hz).
    lay = sample_layout(4)
    assert np.isfinite(table.data[table.data[:, lay.t] > 0.15][:, lay.applied]).all()
    # The recorder's metrics, the virtual run's own errors on top.
    assert {"samples", "recorded_s", "planned_duration_s", "final_frames"} <= set(run.metrics)
    assert run.metrics["final_position_error_m"] == pytest.approx(out.position_error_m)
    assert run.metrics["x_error_m"] == pytest.approx(out.x_error_m)
    log = log_from_samples(table)
    assert np.array_equal(log.t_meas_s, out.log.t_meas_s)
    assert np.array_equal(log.duty, out.log.duty)


def test_the_collector_is_off_only_while_a_run_streams() -> None:
    import gc

    from omniball.server.lab.virtual_clock import gc_paused

    assert gc.isenabled()
    with pytest.raises(RuntimeError), gc_paused():
        assert not gc.isenabled()
        raise RuntimeError("a run that fails")
    assert gc.isenabled()  # back on, after an error too
    gc.disable()
    try:
        with gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()  # left off by whoever turned it off
    finally:
        gc.enable()
