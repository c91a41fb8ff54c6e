"""Experiments and calibration probes on the console's configured robot, in real time.

Every run goes through the console's ``RobotSession.start_spec``: the control loop (in its process),
the serial driver and the robot the console is configured for (the simulator behind the pty
by default, or hardware), with the measured pose of its pose source. A pose source is
required: the final errors, the return to the start between repeats and the probes'
estimation all need it.

Between runs the robot drives back (closed loop) to where the run starts, so that N repeats
start alike, as the paper's operator placed the robot before each run. An experiment's
waypoints are in its own frame; that frame's origin is the robot's pose when the executor was
created (where the session started), so the robot needs free floor ahead of it and to its
left (the L path: 3 m by 3 m). A straight probe is centred on that pose: at the factory limits
it runs about 11 m, from 5.5 m behind the start to 5.5 m ahead. Every run is checked against
the arena (``arena_half_size_m``) before the robot moves.
Each run is anchored at the measured start pose (mean of 0.4 s of frames): the errors are
those of the run, not of the return.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Generator, Mapping, Sequence
from typing import Protocol

import numpy as np
from omniball.planner.calibrate_update import CommandSchedule
from omniball.planner.errors import PlannerError
from omniball.planner.plan import Plan, WaypointMode, plan_path
from omniball.planner.run_errors import circular_mean, final_error, settled_pose
from omniball.planner.state import Pose2D, compose, inverse, wrap_angle
from omniball.planner.waypoints import Waypoint
from omniball.server.control.sources import CLOSED_LOOP_HOLD_S, PlanRun, RunSpec, ScheduleRun, Tracking
from omniball.server.lab.executors import (
    Cancelled,
    ExecutorError,
    PlanRequest,
    RunContext,
    RunOutcome,
    ScheduleOutcome,
    log_from_samples,
    plan_for,
    probe_offset,
    run_serially,
)
from omniball.server.lab.metrics import FINAL_WINDOW_S
from omniball.server.lab.robot_model import CLOSED_LOOP_HEADROOM, RobotModel, derated
from omniball.server.lab.stream_log import StreamLog
from omniball.server.settings import Settings
from omniball.server.storage import Database, RunKind, RunStatus
from omniball.web.service import ServiceError

#: The return to the start is done when within this (m, deg), after at most this many tries.
RETURN_TOLERANCE_M = 0.01
RETURN_TOLERANCE_DEG = 0.5
RETURN_TRIES = 3
OPEN_LOOP_HOLD_S = 1.0
"""Zero duty after an open-loop experiment before it ends: the final pose is the mean of the
last ``FINAL_WINDOW_S`` of it (as on the virtual clock)."""
SETTLED_WINDOW_S = 0.4


class RobotSession(Protocol):
    """What a live executor needs of the console: its settings, the measured pose, the one
    run check, starting a run spec as a stored run and waiting for its end, renewing the
    control lease, and stopping the run it streams. ``ConsoleService`` and its runs part
    (``omniball.server.console.runs.Runs``) both are one."""

    @property
    def settings(self) -> Settings: ...

    def robot_label(self) -> str:
        """``robot sim /dev/pts/3``: the robot and its device, stored with every run."""
        ...

    def measured_pose(self) -> Pose2D | None: ...

    def check_spec(self, spec: RunSpec, what: str = "") -> None: ...

    def start_spec(
        self,
        spec: RunSpec,
        kind: RunKind,
        client: str,
        *,
        meta: Mapping[str, object],
        session_id: int | None = None,
        param_set_id: int | None = None,
    ) -> int: ...

    def wait_run(self, run_id: int, timeout_s: float) -> RunStatus | None: ...

    def end_reason(self, run_id: int) -> str | None: ...

    def renew_control(self, client: str) -> None: ...

    def stop_run(self) -> bool:
        """Abort the run in progress (no lease check: the executor streams it); False if none."""
        ...


def _as_pose(w: Waypoint) -> Pose2D:
    return Pose2D(w.x_m, w.y_m, w.heading_rad)


def final_pose(log: StreamLog, window_s: float = FINAL_WINDOW_S) -> Pose2D:
    """Mean measured pose over the last ``window_s`` of the log (ExecutorError if none)."""
    if log.t_meas_s.shape[0] == 0:
        raise ExecutorError("no measured pose arrived during the run")
    end = float(log.t_cmd_s[-1]) if log.t_cmd_s.shape[0] else float(log.t_meas_s[-1])
    pose = settled_pose(
        log.t_meas_s, log.meas_x_m, log.meas_y_m, log.meas_heading_rad, end_s=end, window_s=window_s
    )
    if pose is None:
        raise ExecutorError(f"no measured pose in the last {window_s} s of the run")
    return pose


class LiveExecutor:
    """Runs on ``session``'s robot as control client ``client`` (see module doc).
    ``cancelled`` is polled while a run streams; once true the run is aborted and
    :class:`Cancelled` raised. Not for concurrent use: one session at a time."""

    def __init__(
        self,
        session: RobotSession,
        client: str,
        *,
        cancelled: Callable[[], bool] | None = None,
        poll_s: float = 0.05,
    ) -> None:
        self._session = session
        self._client = client
        self._cancelled = cancelled or (lambda: False)
        self._poll_s = poll_s
        self.label = session.robot_label()
        self.home = self.settled_pose()

    # -- poses -------------------------------------------------------------------------------

    def settled_pose(self, window_s: float = SETTLED_WINDOW_S) -> Pose2D:
        """Mean of the measured poses over ``window_s`` (the robot at rest)."""
        poses: list[Pose2D] = []
        end = time.monotonic() + window_s
        while True:
            pose = self._session.measured_pose()
            if pose is not None and (not poses or pose != poses[-1]):
                poses.append(pose)
            if time.monotonic() >= end:
                break
            time.sleep(self._poll_s / 2)
        if not poses:
            raise ExecutorError(
                "no measured pose: runs on the robot need a pose source "
                "(--pose camera, or the simulator's camera; "
                f"this console has --pose {self._session.settings.pose})"
            )
        return Pose2D(
            float(np.mean([p.x_m for p in poses])),
            float(np.mean([p.y_m for p in poses])),
            circular_mean(np.array([p.heading_rad for p in poses])),
        )

    # -- runs --------------------------------------------------------------------------------

    def _check_arena(self, spec: RunSpec, what: str) -> None:
        """Refuse a run whose planned (or, for a probe, ideal) path leaves the arena, or that
        lasts too long: the console's one check (``RobotSession.check_spec``)."""
        try:
            self._session.check_spec(spec, what)
        except ServiceError as exc:
            hint = "; start nearer the middle or enlarge the arena (arena_half_size_m)"
            raise ExecutorError(f"{exc}{hint if 'arena' in str(exc) else ''}") from None

    def _stream(self, spec: RunSpec, ctx: RunContext, meta: dict[str, object], timeout_s: float) -> int:
        if self._cancelled():
            raise Cancelled
        # Every streamed run is checked, the returns included.
        what = str(meta.get("role") or meta.get("experiment") or "the run")
        self._check_arena(spec, what if "dof" not in meta else f"the {meta['dof']} probe")
        try:
            run_id = self._session.start_spec(
                spec, ctx.kind, self._client, meta=meta, session_id=ctx.session_id,
                param_set_id=ctx.param_set_id,
            )  # fmt: skip
        except ServiceError as exc:
            raise ExecutorError(str(exc)) from None
        deadline = time.monotonic() + timeout_s
        status: RunStatus | None = None
        while status is None:
            status = self._session.wait_run(run_id, self._poll_s)
            if status is not None:
                break
            self._session.renew_control(self._client)
            if self._cancelled():
                self._session.stop_run()
                self._session.wait_run(run_id, 10.0)
                raise Cancelled
            if time.monotonic() > deadline:
                self._session.stop_run()
                self._session.wait_run(run_id, 10.0)
                raise ExecutorError(f"run {run_id} did not end within {timeout_s:.0f} s")
        if status is not RunStatus.COMPLETED:
            detail = self._session.end_reason(run_id)
            raise ExecutorError(f"run {run_id} ended {status.value}" + (f": {detail}" if detail else ""))
        return run_id

    def _return_to(self, target: Pose2D, model: RobotModel, ctx: RunContext) -> Pose2D:
        """Drive (closed loop) to ``target`` unless already there; the settled pose."""
        tracking = Tracking(model.tracking, model.limits, model.latency_s)
        pose = self.settled_pose()
        for _ in range(RETURN_TRIES):
            dist = math.hypot(pose.x_m - target.x_m, pose.y_m - target.y_m)
            turn = abs(math.degrees(wrap_angle(pose.heading_rad - target.heading_rad)))
            if dist <= RETURN_TOLERANCE_M and turn <= RETURN_TOLERANCE_DEG:
                break
            wps = [
                Waypoint(pose.x_m, pose.y_m, pose.heading_rad),
                Waypoint(target.x_m, target.y_m, target.heading_rad),
            ]
            try:
                plan = plan_path(
                    wps, derated(model.limits, CLOSED_LOOP_HEADROOM), model.geometry,
                    1.0 / self._session.settings.loop_hz, WaypointMode.STOP,
                )  # fmt: skip
            except PlannerError as exc:
                raise ExecutorError(f"cannot plan the return to the start: {exc}") from None
            meta: dict[str, object] = {
                "role": "return", "target": [target.x_m, target.y_m, target.heading_rad],
                "executor": self.label, **{k: v for k, v in (ctx.meta or {}).items() if k == "iteration"},
            }  # fmt: skip
            back = RunContext(ctx.kind, ctx.param_set_id, ctx.session_id, meta)
            self._stream(PlanRun(plan, tracking), back, meta, plan.duration_s + CLOSED_LOOP_HOLD_S + 10.0)
            pose = self.settled_pose()
        return pose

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
        frame = self.home if relative else Pose2D(0.0, 0.0, 0.0)
        first = _as_pose(waypoints[0])
        name = str((ctx.meta or {}).get("experiment", "the run"))
        dt = 1.0 / self._session.settings.loop_hz

        def planned(anchor: Pose2D) -> tuple[list[Waypoint], Plan]:
            world = [compose(anchor, _as_pose(w)) for w in waypoints]
            wps = [Waypoint(p.x_m, p.y_m, p.heading_rad) for p in world]
            plan = plan_for(wps, model, closed_loop=closed_loop, dt_s=dt)
            self._check_arena(PlanRun(plan), name)
            return wps, plan

        planned(frame)  # refuse before driving anywhere
        start = self._return_to(compose(frame, first), model, ctx)
        # The run is anchored at the measured start: T maps the path's frame to the world
        # with waypoint 0 exactly where the robot stands.
        anchor = compose(start, inverse(first))
        wps, plan = planned(anchor)
        tracking = Tracking(model.tracking, model.limits, model.latency_s) if closed_loop else None
        hold = CLOSED_LOOP_HOLD_S if closed_loop else OPEN_LOOP_HOLD_S
        meta: dict[str, object] = {
            **(ctx.meta or {}), "closed_loop": closed_loop, "executor": self.label,
            "anchor": [anchor.x_m, anchor.y_m, anchor.heading_rad],
            "world_waypoints": [w.to_json() for w in wps], "planned_duration_s": plan.duration_s,
        }  # fmt: skip
        run_id = self._stream(PlanRun(plan, tracking, hold), ctx, meta, plan.duration_s + hold + 10.0)
        log = log_from_samples(db.load_samples(run_id))
        end = compose(inverse(anchor), final_pose(log))
        goal = waypoints[-1]
        err = final_error(end, _as_pose(goal))
        xe, ye, he = err.x_m, err.y_m, err.heading_deg
        metrics = db.get_run(run_id).metrics
        rms = float(metrics.get("rms_position_error_m", math.nan))  # type: ignore[arg-type]
        db.add_run_metrics(
            run_id,
            {"final_position_error_m": err.position_m, "final_heading_error_deg": he,
             "x_error_m": xe, "y_error_m": ye, "final_window_s": FINAL_WINDOW_S},
        )  # fmt: skip
        return RunOutcome(run_id, log, err.position_m, he, xe, ye, rms)

    def run_plans(self, db: Database, requests: Sequence[PlanRequest]) -> Generator[RunOutcome, None, None]:
        return run_serially(self, db, requests)  # one robot: one run at a time

    def run_schedule(
        self, db: Database, schedule: CommandSchedule, model: RobotModel, ctx: RunContext
    ) -> ScheduleOutcome:
        what = f"the {(ctx.meta or {}).get('dof', '')} probe"
        origin = compose(self.home, probe_offset(schedule))
        self._check_arena(ScheduleRun(schedule, model.limits, origin=origin), what)
        start = self._return_to(origin, model, ctx)
        meta: dict[str, object] = {**(ctx.meta or {}), "executor": self.label,
                                   "origin": [start.x_m, start.y_m, start.heading_rad]}  # fmt: skip
        spec = ScheduleRun(schedule, model.limits, origin=start)
        run_id = self._stream(spec, ctx, meta, spec.duration_s + spec.hold_s + 10.0)
        return ScheduleOutcome(run_id, log_from_samples(db.load_samples(run_id)))
