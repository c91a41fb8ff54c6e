"""The paper's experiments (§VI), repeated and stored as runs, and their summary table.

``rotate90`` (90° in place), ``line3m`` (3 m straight) and ``lpath`` (3 m, a 90° turn in place,
3 m) or any waypoint list, each run N times open loop (as in the paper) or closed loop on an
``Executor``: the lockstep virtual clock or the console's robot in real time. Every run is
stored (kind ``experiment``, or ``calibration`` inside a calibration session) with its samples
in the console's layout (``omniball.planner.sample_layout``), recorded by the same
``RunRecorder`` on either clock.
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from omniball.planner.errors import InvalidParameter
from omniball.planner.params import ATOM_GEN2, MotionParams
from omniball.planner.plan import Plan
from omniball.planner.profile import solve_min_time
from omniball.planner.tracking import TrackingGains
from omniball.planner.waypoints import Waypoint
from omniball.server.lab.executors import Executor, PlanRequest, RunContext, RunOutcome, plan_for
from omniball.server.lab.robot_model import RobotModel
from omniball.server.storage import Database, ParamSet, Provenance, RunKind

if TYPE_CHECKING:  # the estimator, imported by a calibration only (not at a run's start-up)
    from omniball.planner.calibrate import RunLog

_D = math.radians
EXPERIMENTS: dict[str, tuple[Waypoint, ...]] = {
    "rotate90": (Waypoint(0.0, 0.0, 0.0), Waypoint(0.0, 0.0, _D(90.0))),
    "line3m": (Waypoint(0.0, 0.0, 0.0), Waypoint(3.0, 0.0, 0.0)),
    "lpath": (
        Waypoint(0.0, 0.0, 0.0),
        Waypoint(3.0, 0.0, 0.0),
        Waypoint(3.0, 0.0, _D(90.0)),
        Waypoint(3.0, 3.0, _D(90.0)),
    ),
}
#: The paper's §VII results (mean, sd): heading deg, position cm, y error after the turn cm.
PAPER = {
    "rotate90": {"heading_deg": (4.0, 1.2)},
    "line3m": {"position_cm": (12.0, 3.0)},
    "lpath": {"heading_deg": (4.5, 1.5), "y_error_cm": (15.0, 6.0)},
}
FACTORY_NAME = "ATOM gen-2 (paper §VI)"


def ensure_param_set(db: Database) -> ParamSet:
    """The active parameter set; the factory set (paper §VI), stored and active, if none is."""
    active = db.active_param_set()
    if active is not None:
        return active
    return db.create_param_set(FACTORY_NAME, ATOM_GEN2.to_json(), Provenance.FACTORY, activate=True)


def time_optimal_s(waypoints: Sequence[Waypoint], params: MotionParams) -> float:
    """A lower bound on the time of the same straight legs under the same per-DOF limits:
    rest where the direction of travel changes (a polyline corner needs it), each heading
    change turned during a leg (holonomic), so a leg takes max(linear, angular) min time."""
    legs: list[list[float]] = []
    for a, b in itertools.pairwise(waypoints):
        d = math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
        turn = abs(math.remainder(b.heading_rad - a.heading_rad, math.tau))
        if d > 0.0 or not legs:
            legs.append([d, turn])
        else:
            legs[-1][1] += turn
    dist = np.array([leg[0] for leg in legs])
    ang = np.array([leg[1] for leg in legs])
    zero = np.zeros_like(dist)
    lin, an = params.linear, params.angular
    t_lin = solve_min_time(dist, zero, zero, lin.max_speed, lin.accel, lin.decel).duration
    t_ang = solve_min_time(ang, zero, zero, an.max_speed, an.accel, an.decel).duration
    return float(np.maximum(t_lin, t_ang).sum())


@dataclass(frozen=True, slots=True)
class ExperimentRun:
    """One repeat: stored run id, seed, final errors from the camera (eq. 5 m, eq. 6 deg,
    signed x and y error m in the experiment's frame) and, on the virtual clock only, the
    simulator's true final errors."""

    run_id: int
    seed: int
    position_error_m: float
    heading_error_deg: float
    x_error_m: float
    y_error_m: float
    rms_position_error_m: float
    true_position_error_m: float | None
    true_heading_error_deg: float | None


@dataclass(frozen=True, slots=True)
class ExperimentSummary:
    name: str
    closed_loop: bool
    planned_s: float
    time_optimal_s: float
    runs: tuple[ExperimentRun, ...]

    def stat(self, field: str) -> tuple[float, float]:
        """Mean and sample standard deviation of one ``ExperimentRun`` field."""
        x = np.array([getattr(r, field) for r in self.runs], dtype=np.float64)
        return float(x.mean()), float(x.std(ddof=1)) if x.shape[0] > 1 else 0.0

    def residuals(self) -> tuple[float, float]:
        """The systematic final error: |mean (x, y) error| (m) and |mean heading error| (deg)."""
        return math.hypot(self.stat("x_error_m")[0], self.stat("y_error_m")[0]), abs(
            self.stat("heading_error_deg")[0]
        )

    def to_json(self) -> dict[str, Any]:
        fields = ("position_error_m", "heading_error_deg", "x_error_m", "y_error_m", "rms_position_error_m")
        return {
            "experiment": self.name,
            "closed_loop": self.closed_loop,
            "repeat": len(self.runs),
            "planned_s": self.planned_s,
            "time_optimal_s": self.time_optimal_s,
            **{f: {"mean": self.stat(f)[0], "sd": self.stat(f)[1]} for f in fields},
            "mean_abs_heading_error_deg": float(np.mean([abs(r.heading_error_deg) for r in self.runs])),
            "runs": [
                {
                    "run_id": r.run_id,
                    "seed": r.seed,
                    "position_error_m": r.position_error_m,
                    "heading_error_deg": r.heading_error_deg,
                    "y_error_m": r.y_error_m,
                }
                for r in self.runs
            ],
        }


@dataclass(frozen=True, slots=True)
class ExperimentSpec:
    """One experiment to repeat: its name, waypoints, and whether they are relative (in the
    experiment's frame, see ``Executor.run_plan``) rather than world coordinates."""

    name: str
    waypoints: tuple[Waypoint, ...]
    relative: bool = True


def run_experiments(
    db: Database,
    specs: Sequence[ExperimentSpec],
    model: RobotModel,
    executor: Executor,
    *,
    repeat: int,
    closed_loop: bool,
    seed: int,
    param_set_id: int | None,
    kind: RunKind = RunKind.EXPERIMENT,
    session_id: int | None = None,
    meta: Mapping[str, object] | None = None,
    on_run: Callable[[str, ExperimentRun], None] | None = None,
    logs: list[RunLog] | None = None,
) -> list[ExperimentSummary]:
    """Each of ``specs`` planned with ``model`` and run ``repeat`` times on ``executor``
    (virtual seeds ``seed``, ``seed + 1``, … for each), every run stored in order (all of one
    experiment, then the next), and summarised. The runs go to ``executor.run_plans`` at
    once (the virtual clock runs them in parallel). ``on_run`` is told of each stored run with
    its experiment's name; ``logs`` (if given) collects each run's log."""
    if not 1 <= repeat <= 1000:
        raise InvalidParameter("repeat", repeat, "must be within [1, 1000]")
    plans = [plan_for(s.waypoints, model, closed_loop=closed_loop) for s in specs]
    requests = [
        PlanRequest(s.waypoints, model, closed_loop, s.relative, RunContext(kind, param_set_id, session_id, {
            "experiment": s.name, "repeat_index": i, "closed_loop": closed_loop,
            "waypoints": [w.to_json() for w in s.waypoints], **(meta or {}),
        }, seed + i))
        for s in specs for i in range(repeat)
    ]  # fmt: skip
    summaries = []
    # Closed on the way out, an error or Ctrl-C included: the workers of the runs not yet
    # stored are stopped there.
    with contextlib.closing(executor.run_plans(db, requests)) as outcomes:
        for spec, plan in zip(specs, plans, strict=True):
            summaries.append(_summary(db, spec, plan, outcomes, repeat, closed_loop, seed, on_run, logs))
    return summaries


def _summary(
    db: Database,
    spec: ExperimentSpec,
    plan: Plan,
    outcomes: Iterator[RunOutcome],
    repeat: int,
    closed_loop: bool,
    seed: int,
    on_run: Callable[[str, ExperimentRun], None] | None,
    logs: list[RunLog] | None,
) -> ExperimentSummary:
    """The next ``repeat`` of ``outcomes``, the runs of ``spec``, summarised."""
    runs = []
    for i in range(repeat):
        out = next(outcomes)
        run = ExperimentRun(
            out.run_id, seed + i, out.position_error_m, out.heading_error_deg, out.x_error_m,
            out.y_error_m, out.rms_position_error_m, out.true_position_error_m, out.true_heading_error_deg,
        )  # fmt: skip
        runs.append(run)
        if logs is not None:
            logs.append(out.log.run_log())
        if on_run is not None:
            on_run(spec.name, run)
    db.flush_samples()
    bound = time_optimal_s(spec.waypoints, plan.params)
    return ExperimentSummary(spec.name, closed_loop, plan.duration_s, bound, tuple(runs))


def run_experiment(
    db: Database,
    name: str,
    waypoints: Sequence[Waypoint],
    model: RobotModel,
    executor: Executor,
    *,
    repeat: int,
    closed_loop: bool,
    seed: int,
    param_set_id: int | None,
    relative: bool = True,
    kind: RunKind = RunKind.EXPERIMENT,
    session_id: int | None = None,
    meta: Mapping[str, object] | None = None,
    on_run: Callable[[ExperimentRun], None] | None = None,
    logs: list[RunLog] | None = None,
) -> ExperimentSummary:
    """``run_experiments`` of one experiment: ``waypoints`` run ``repeat`` times."""
    (summary,) = run_experiments(
        db, [ExperimentSpec(name, tuple(waypoints), relative)], model, executor, repeat=repeat,
        closed_loop=closed_loop, seed=seed, param_set_id=param_set_id, kind=kind, session_id=session_id,
        meta=meta, on_run=None if on_run is None else lambda _name, run: on_run(run), logs=logs,
    )  # fmt: skip
    return summary


def format_table(summaries: Sequence[ExperimentSummary], robot: str) -> str:
    """The paper-style table: mean ± sd over the repeats, and the paper's figures."""
    head = (
        f"{'experiment':<10} {'loop':<6} {'runs':>4} | {'position cm':>13} {'heading deg':>13} "
        f"{'y error cm':>13} | {'paper':<28} | {'plan s':>6} {'optimal s':>9}"
    )
    lines = [f"{robot}: final errors from the camera (eq. 5, 6), mean ± sd", head, "-" * len(head)]
    for s in summaries:
        pm, ps = s.stat("position_error_m")
        hm, hs = s.stat("heading_error_deg")
        ym, ys = s.stat("y_error_m")
        paper = ", ".join(f"{k.split('_')[0]} {m:g} ± {sd:g}" for k, (m, sd) in PAPER.get(s.name, {}).items())
        lines.append(
            f"{s.name:<10} {'closed' if s.closed_loop else 'open':<6} {len(s.runs):>4} | "
            f"{pm * 100:6.2f} ± {ps * 100:4.2f} {hm:6.2f} ± {hs:4.2f} {ym * 100:6.2f} ± {ys * 100:4.2f} | "
            f"{paper:<28} | {s.planned_s:6.2f} {s.time_optimal_s:9.2f}"
        )
    return "\n".join(lines)


def with_gains(model: RobotModel, gains: TrackingGains) -> RobotModel:
    return replace(model, tracking=gains)


@dataclass(frozen=True, slots=True)
class ParamChange:
    """One parameter, old → new in edge units, the estimate's 1-σ (None if not estimated)."""

    name: str
    old: float
    new: float
    sigma: float | None

    @property
    def change_pct(self) -> float | None:
        """Relative change in %, None from a zero old value."""
        return 100.0 * (self.new - self.old) / self.old if self.old != 0.0 else None


def diff_models(old: RobotModel, new: RobotModel, sigmas: Mapping[str, float]) -> tuple[ParamChange, ...]:
    """Every limit, ball gain and deadband and the latency, old → new in edge units; ``sigmas``
    gives the 1-σ of those that were estimated, by name (``linear.max_speed_m_s``, …)."""
    out = []
    oj, nj = old.limits.to_json(), new.limits.to_json()
    for dof in ("linear", "angular"):
        for key, value in oj[dof].items():
            name = f"{dof}.{key}"
            out.append(ParamChange(name, value, nj[dof][key], sigmas.get(name)))
    for bo, bn in zip(old.geometry.balls, new.geometry.balls, strict=True):
        gain = f"drive.{bo.name}.gain_duty_per_m_s"
        out.append(ParamChange(gain, bo.gain_duty_per_m_s, bn.gain_duty_per_m_s, sigmas.get(gain)))
        dead = f"drive.{bo.name}.deadband_duty"
        out.append(ParamChange(dead, bo.deadband_duty, bn.deadband_duty, sigmas.get(dead)))
    out.append(ParamChange("drive.latency_s", old.latency_s, new.latency_s, sigmas.get("drive.latency_s")))
    return tuple(out)
