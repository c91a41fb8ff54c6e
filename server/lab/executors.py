"""Where experiments and calibration probes run.

An :class:`Executor` runs one plan (open or closed loop) or one duty schedule, stores it as a
run and returns what the analysis needs. Two exist:

* :class:`LockstepExecutor`: the simulated robot on the lockstep virtual clock (fast and
  deterministic: one seed per run; the true robot is hidden from the planner);
* ``omniball.server.lab.live_executor.LiveExecutor``: the console's configured robot (the simulator behind
  the pty, or hardware) in real time through the control loop, with the measured pose.
"""

from __future__ import annotations

from collections.abc import Generator, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt
from omniball.drivers.sim.lockstep import LockstepLink
from omniball.drivers.sim.truth import TruthParams
from omniball.planner.arena import Arena, OutsideArena, robot_radius_m
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import DriveGeometry
from omniball.planner.plan import Plan, WaypointMode, plan_path
from omniball.planner.run_errors import final_error
from omniball.planner.sample_layout import layout_of
from omniball.planner.state import Pose2D
from omniball.planner.waypoints import Waypoint
from omniball.server.control.recorder import RunRecorder
from omniball.server.lab.parallel import fork_map
from omniball.server.lab.robot_model import CLOSED_LOOP_HEADROOM, RobotModel, derated
from omniball.server.lab.stream_log import StreamLog
from omniball.server.lab.virtual_clock import execute_closed_loop, execute_open_loop, stream_schedule
from omniball.server.storage import Database, RunKind, RunStatus, SampleTable

if TYPE_CHECKING:  # the calibration probes' maths, imported by a calibration only
    from omniball.planner.calibrate_update import CommandSchedule

FloatArray = npt.NDArray[np.float64]
SIM_TELEMETRY_PERIOD_S = 0.1
"""Virtual runs use little telemetry: the simulated controller sends it at 10 Hz (its protocol
work is half the cost of a simulated run at 100 Hz)."""


class ExecutorError(Exception):
    """A run could not be carried out (no pose, e-stop, fault, lost control)."""


class Cancelled(Exception):
    """The caller asked to stop (the current run, if any, was aborted)."""


@dataclass(frozen=True, slots=True)
class RunContext:
    """How to store a run: its kind, parameter set, calibration session, extra metadata, and
    the noise seed (virtual runs only)."""

    kind: RunKind
    param_set_id: int | None
    session_id: int | None = None
    meta: Mapping[str, object] | None = None
    seed: int = 0


@dataclass(frozen=True, slots=True)
class RunOutcome:
    """One finished plan run: its stored id and log, the final errors (eq. 5 m, eq. 6 deg,
    signed x and y m, in the path's own frame), the RMS tracking error (m) and, on the
    simulator's virtual clock only, the true final errors."""

    run_id: int
    log: StreamLog
    position_error_m: float
    heading_error_deg: float
    x_error_m: float
    y_error_m: float
    rms_position_error_m: float
    true_position_error_m: float | None = None
    true_heading_error_deg: float | None = None


@dataclass(frozen=True, slots=True)
class ScheduleOutcome:
    """One finished schedule run: its stored id and log."""

    run_id: int
    log: StreamLog


@dataclass(frozen=True, slots=True)
class PlanRequest:
    """One plan run, as ``Executor.run_plan`` takes it."""

    waypoints: tuple[Waypoint, ...]
    model: RobotModel
    closed_loop: bool
    relative: bool
    ctx: RunContext


class Executor(Protocol):
    """Runs plans and schedules on some robot and stores them (see module doc)."""

    label: str
    """What runs them, for tables and session names (``virtual atom``, ``robot /dev/ttyUSB0``)."""

    def run_plan(
        self,
        db: Database,
        waypoints: Sequence[Waypoint],
        model: RobotModel,
        *,
        closed_loop: bool,
        relative: bool,
        ctx: RunContext,
    ) -> RunOutcome:
        """Plan ``waypoints`` with ``model`` and run it. ``relative``: the waypoints are in the
        experiment's own frame, its origin where the session started (the paper's experiments);
        otherwise they are world coordinates (a stored path)."""
        ...

    def run_plans(self, db: Database, requests: Sequence[PlanRequest]) -> Generator[RunOutcome, None, None]:
        """``run_plan`` of each request, stored and yielded in the requests' order (the
        virtual clock runs them in parallel, with the same results)."""
        ...

    def run_schedule(
        self, db: Database, schedule: CommandSchedule, model: RobotModel, ctx: RunContext
    ) -> ScheduleOutcome:
        """Stream ``schedule`` open loop from rest at the session's start pose; its log."""
        ...


def run_serially(
    executor: Executor, db: Database, requests: Sequence[PlanRequest]
) -> Generator[RunOutcome, None, None]:
    """``Executor.run_plans`` one run after the other."""
    for r in requests:
        yield executor.run_plan(
            db, r.waypoints, r.model, closed_loop=r.closed_loop, relative=r.relative, ctx=r.ctx
        )


def plan_for(
    waypoints: Sequence[Waypoint], model: RobotModel, *, closed_loop: bool, dt_s: float = 0.01
) -> Plan:
    """The experiment's plan: stop mode at the model's limits (85 % of them closed loop)."""
    limits = derated(model.limits, CLOSED_LOOP_HEADROOM) if closed_loop else model.limits
    return plan_path(waypoints, limits, model.geometry, dt_s, WaypointMode.STOP)


def probe_offset(schedule: CommandSchedule) -> Pose2D:
    """Where a probe starts relative to the session's start: a straight probe is centred on it
    (half of it behind, half ahead), so it needs half the room ahead; a turn starts there."""
    return Pose2D(-0.5 * float(schedule.x_m[-1]), -0.5 * float(schedule.y_m[-1]), 0.0)


def ensure_geometry(db: Database, geometry: DriveGeometry) -> int:
    for g in db.list_geometries():
        if g.geometry == geometry.to_json():
            return g.id
    return db.create_geometry(geometry.name, geometry.to_json()).id


def store_run(
    db: Database,
    kind: RunKind,
    columns: tuple[str, ...],
    rows: FloatArray,
    *,
    meta: Mapping[str, object],
    metrics: Mapping[str, object],
    param_set_id: int | None,
    geometry_id: int | None,
    session_id: int | None = None,
) -> int:
    """Store one finished virtual run: the rows its recorder collected (in ``columns``; a
    virtual run's rows are stored at its end, not as they come: its recorder has no sink), its
    metrics and meta."""
    run = db.start_run(
        kind, sample_columns=columns, param_set_id=param_set_id, geometry_id=geometry_id,
        calibration_session_id=session_id, meta=dict(meta),
    )  # fmt: skip
    db.append_samples(run.id, rows)
    db.finish_run(run.id, RunStatus.COMPLETED, dict(metrics))
    return run.id


@dataclass(frozen=True, slots=True)
class VirtualPlanRun:
    """A plan run simulated on the virtual clock and not yet stored: its sample rows (in
    ``columns``), metrics and meta as they will be stored, and its outcome (``run_id`` 0
    until stored). It crosses from a worker process to the one that stores it."""

    columns: tuple[str, ...]
    rows: FloatArray
    metrics: Mapping[str, object]
    meta: Mapping[str, object]
    outcome: RunOutcome


class LockstepExecutor:
    """The simulated robot ``truth`` on the virtual clock; each run starts at rest on the
    plan's first waypoint, with noise seed ``ctx.seed``. With ``arena``, a plan that leaves it
    is refused (ExecutorError) as on the robot, and so is a probe that would not fit centred
    on the start (``probe_offset``), as the live executor places it. ``run_plans`` simulates
    on ``jobs`` worker processes (``omniball.server.lab.parallel``), storing here, in order."""

    def __init__(self, truth: TruthParams, arena: Arena | None = None, *, jobs: int = 1) -> None:
        if not (isinstance(jobs, int) and jobs >= 1):
            raise InvalidParameter("jobs", jobs, "must be an integer >= 1")
        self.truth = truth
        self.arena = arena
        self.jobs = jobs
        self.label = f"virtual {truth.name}"

    def _link(self, seed: int) -> LockstepLink:
        return LockstepLink(self.truth, seed=seed, telemetry_period_s=SIM_TELEMETRY_PERIOD_S)

    def run_plan(
        self,
        db: Database,
        waypoints: Sequence[Waypoint],
        model: RobotModel,
        *,
        closed_loop: bool,
        relative: bool,
        ctx: RunContext,
    ) -> RunOutcome:
        request = PlanRequest(tuple(waypoints), model, closed_loop, relative, ctx)
        return self._store(db, request, self.simulate(request))

    def run_plans(self, db: Database, requests: Sequence[PlanRequest]) -> Generator[RunOutcome, None, None]:
        for request, run in zip(requests, fork_map(self.simulate, requests, self.jobs), strict=False):
            yield self._store(db, request, run)

    def simulate(self, request: PlanRequest) -> VirtualPlanRun:
        """Plan and run ``request`` on the virtual clock; nothing is stored."""
        model, ctx, closed_loop = request.model, request.ctx, request.closed_loop
        plan = plan_for(request.waypoints, model, closed_loop=closed_loop)
        name = str((ctx.meta or {}).get("experiment", ""))
        try:
            if self.arena is not None:
                self.arena.check_plan(plan, what=name)
        except OutsideArena as exc:
            raise ExecutorError(str(exc)) from None
        recorder = RunRecorder(model.geometry.motor_count, None, plan)
        link = self._link(ctx.seed)
        if closed_loop:
            ex = execute_closed_loop(
                plan, link, gains=model.tracking, limits=model.limits, latency_s=model.latency_s,
                recorder=recorder,
            ).execution  # fmt: skip
        else:
            ex = execute_open_loop(plan, link, recorder=recorder)
        goal = request.waypoints[-1]
        err = final_error(ex.final_pose, Pose2D(goal.x_m, goal.y_m, goal.heading_rad))
        # The recorder's metrics, as a live run stores them, with the camera-measured errors
        # of the virtual run (eq. 5 and 6 on the settle window) and the true final error.
        metrics = {
            **recorder.metrics(plan.duration_s), **ex.summary(), "x_error_m": err.x_m, "y_error_m": err.y_m,
            "true_final_position_error_m": ex.true_final_position_error_m,
        }  # fmt: skip
        meta = {"seed": ctx.seed, "truth": self.truth.name, "closed_loop": closed_loop,
                "executor": self.label, **(ctx.meta or {})}  # fmt: skip
        outcome = RunOutcome(
            0, ex.log, ex.final_position_error_m, ex.final_heading_error_deg, err.x_m, err.y_m,
            ex.rms_position_error_m, ex.true_final_position_error_m, ex.true_final_heading_error_deg,
        )  # fmt: skip
        return VirtualPlanRun(recorder.columns, recorder.rows(), metrics, meta, outcome)

    def _store(self, db: Database, request: PlanRequest, run: VirtualPlanRun) -> RunOutcome:
        ctx = request.ctx
        run_id = store_run(
            db, ctx.kind, run.columns, run.rows, meta=run.meta, metrics=run.metrics,
            param_set_id=ctx.param_set_id, geometry_id=ensure_geometry(db, request.model.geometry),
            session_id=ctx.session_id,
        )  # fmt: skip
        return replace(run.outcome, run_id=run_id)

    def run_schedule(
        self, db: Database, schedule: CommandSchedule, model: RobotModel, ctx: RunContext
    ) -> ScheduleOutcome:
        if self.arena is not None:
            o = probe_offset(schedule)
            what = f"the {(ctx.meta or {}).get('dof', '')} probe"
            try:
                self.arena.check_samples(
                    schedule.t_s, o.x_m + schedule.x_m, o.y_m + schedule.y_m,
                    robot_radius_m(model.geometry), what,
                )  # fmt: skip
            except OutsideArena as exc:
                raise ExecutorError(str(exc)) from None
        recorder = RunRecorder(model.geometry.motor_count, None, None)
        log = stream_schedule(schedule, self._link(ctx.seed), recorder=recorder)
        meta = {"seed": ctx.seed, "truth": self.truth.name, "executor": self.label, **(ctx.meta or {})}
        run_id = store_run(
            db, ctx.kind, recorder.columns, recorder.rows(), meta=meta, metrics={},
            param_set_id=ctx.param_set_id, geometry_id=ensure_geometry(db, model.geometry),
            session_id=ctx.session_id,
        )  # fmt: skip
        return ScheduleOutcome(run_id, log)


def log_from_samples(table: SampleTable) -> StreamLog:
    """The run's log from its stored samples: every control tick (its duty held until the
    next) and every camera frame once, at capture time."""
    lay = layout_of(table.columns)
    data = table.data
    duty = data[:, lay.duty]
    mt = data[:, lay.meas_t]
    _, first = np.unique(np.where(np.isfinite(mt), mt, np.inf), return_index=True)
    keep = np.sort(first[np.isfinite(mt[first])])
    cmd = data[:, lay.cmd]
    meas = data[keep, lay.meas]
    return StreamLog(
        data[:, lay.t], duty, cmd[:, 0], cmd[:, 1], cmd[:, 2], np.abs(duty).max(axis=1) >= 1.0 - 1e-9,
        mt[keep], meas[:, 0], meas[:, 1], meas[:, 2],
    )  # fmt: skip
