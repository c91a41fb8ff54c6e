"""The iterative empirical calibration of the paper's Table I, on an executor: the simulated
robot's virtual clock or the console's robot in real time (``omniball.server.lab.executors``). The value
types (config, progress, result) are in ``omniball.server.calibration.config``.

Starting from the active parameter set (step 3), each iteration

1. plans and runs the validation experiments N times open loop and logs them (steps 2–4);
2. computes the tracking residual (step 5): per experiment the systematic final error, i.e.
   the length of the mean final position error and the magnitude of the mean heading error
   over the repeats (what a parameter change can remove; the spread is the slip noise);
3. if the residual is above the threshold (step 6): runs the identification probes (which
   command more than the current parameters allow, see ``omniball.planner.calibrate_update``),
   estimates the limits, gains and deadbands, pools them with every earlier iteration's, and
   repeats with the updated parameters.

It stops when the residual is below the threshold (``converged``), when an update would
change no limit by more than ``param_tolerance`` or 3 σ of its estimate, whichever is larger
(``stable``: the open-loop residual left is noise), or after ``max_iterations``. Every run is
stored (kind ``calibration``) linked to the session; the result is a new, inactive parameter
set with provenance ``calibration`` and that session, shown as a diff against the old set;
accepting activates it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from omniball.planner.calibrate import Dof, DofEstimate, Estimate, NotIdentifiable, estimate_dof
from omniball.planner.calibrate_drift import (
    HeadingDrift,
    SpinDrift,
    estimate_heading_drift,
    estimate_spin_drift,
    pool_drift,
    pool_heading,
)
from omniball.planner.calibrate_update import (
    PooledDof,
    corrected_geometry,
    pool,
    probe_schedule,
    updated_params,
)
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import preset
from omniball.server.calibration.config import (
    CalibrationConfig,
    CalibrationProgress,
    CalibrationResult,
    Outcome,
    Stage,
)
from omniball.server.lab.executors import Cancelled, Executor, LockstepExecutor, RunContext
from omniball.server.lab.experiments import (
    EXPERIMENTS,
    ExperimentRun,
    diff_models,
    ensure_param_set,
    run_experiment,
)
from omniball.server.lab.robot_model import RobotModel, model_from_json, model_to_json
from omniball.server.storage import CalibrationStatus, Database, ParamSet, Provenance, RunKind

_DEG = math.degrees(1.0)
_LIMIT_KEYS = (
    ("linear", "max_speed", "max_speed_m_s", 1.0), ("linear", "accel", "accel_m_s2", 1.0),
    ("linear", "decel", "decel_m_s2", 1.0), ("angular", "max_speed", "max_speed_deg_s", _DEG),
    ("angular", "accel", "accel_deg_s2", _DEG), ("angular", "decel", "decel_deg_s2", _DEG),
)  # fmt: skip


MIN_LATENCY_S = 0.02
"""A measured latency below this (s; under one 30 Hz frame) is not compensated: the probes
resolve the latency to about ±10 ms per run."""


def _edge(e: Estimate | None, scale: float) -> dict[str, float] | None:
    return None if e is None else {"value": e.value * scale, "sigma": e.sigma * scale}


def _pooled_json(p: PooledDof) -> dict[str, Any]:
    ang = math.degrees(1.0) if p.dof is Dof.ANGULAR else 1.0
    return {
        "runs": p.runs, "max_speed": _edge(p.max_speed, ang), "accel": _edge(p.accel, ang),
        "decel": _edge(p.decel, ang), "gain": _edge(p.gain, 1.0),
        "deadband_duty": _edge(p.deadband_duty, 1.0), "latency_s": _edge(p.latency_s, 1.0),
        "refusals": [[r.parameter, r.reason] for r in p.refusals],
    }  # fmt: skip


def _sigmas(pooled: dict[Dof, PooledDof]) -> dict[str, float]:
    """1-σ of each estimated limit, by edge name and in edge units."""
    out = {}
    for dof, attr, key, scale in _LIMIT_KEYS:
        est = getattr(pooled[Dof(dof)], attr) if Dof(dof) in pooled else None
        if est is not None:
            out[f"{dof}.{key}"] = est.sigma * scale
    return out


def _significant(a: RobotModel, b: RobotModel, pooled: dict[Dof, PooledDof], tol: float) -> list[str]:
    """The limits whose update a → b exceeds both ``tol`` (relative) and 3 σ of its estimate."""
    ja, jb = a.limits.to_json(), b.limits.to_json()
    out = []
    for dof, attr, key, scale in _LIMIT_KEYS:
        est = getattr(pooled[Dof(dof)], attr)
        sigma = 0.0 if est is None else est.sigma * scale
        if abs(jb[dof][key] - ja[dof][key]) > max(tol * abs(ja[dof][key]), 3.0 * sigma):
            out.append(f"{dof}.{key}")
    return out


def _max_change(a: RobotModel, b: RobotModel) -> float:
    ja, jb = a.limits.to_json(), b.limits.to_json()
    return max(abs(jb[d][k] / ja[d][k] - 1.0) for d, _, k, _ in _LIMIT_KEYS)


def run_calibration(
    db: Database,
    config: CalibrationConfig,
    progress: Callable[[CalibrationProgress], None] | None = None,
    *,
    cancelled: Callable[[], bool] | None = None,
    executor: Executor | None = None,
) -> CalibrationResult:
    """Run the loop (module doc) on ``executor`` (default: the virtual clock on
    ``config.truth``) and store the session, its runs and the new parameter set (inactive).
    ``progress`` is called after every run; ``cancelled`` is polled before each run (and by a
    live executor during it) and, once true, ends the session ``aborted`` with no new set.
    Any other error marks the session ``failed`` and is raised again."""
    if executor is None:
        if config.truth is None:
            raise InvalidParameter("truth", None, "is needed to calibrate on the virtual clock")
        executor = LockstepExecutor(config.truth)
    loop = _Session(db, config, executor, progress, cancelled)
    try:
        outcome, final = loop.iterate()
    except Cancelled:
        return loop.aborted()
    except Exception as exc:
        db.update_calibration_session(loop.sid, status=CalibrationStatus.FAILED, report={"error": str(exc)})
        raise
    return loop.completed(outcome, final)


class _Session:
    """One calibration session's state: the model it iterates on, the estimates pooled so far,
    the iteration reports and the progress it reports (see :func:`run_calibration`)."""

    def __init__(
        self,
        db: Database,
        config: CalibrationConfig,
        executor: Executor,
        progress: Callable[[CalibrationProgress], None] | None,
        cancelled: Callable[[], bool] | None,
    ) -> None:
        self.db, self.config, self.executor = db, config, executor
        self._progress, self._cancelled = progress, cancelled
        self.active = ensure_param_set(db)
        self.base = preset(config.geometry)
        self.start = self.model = model_from_json(self.active.params, self.base)
        session = db.create_calibration_session(
            {**config.to_json(), "start_param_set_id": self.active.id, "executor": executor.label}
        )
        self.sid = session.id
        self.runs_max = (len(config.experiments) * config.repeat + 2 * config.probes) * config.max_iterations
        self.done = 0
        self.iterations: list[dict[str, Any]] = []
        self.residual: tuple[float, float] | None = None
        self.estimates: dict[Dof, list[DofEstimate]] = {Dof.LINEAR: [], Dof.ANGULAR: []}
        self.drifts: list[SpinDrift] = []
        self.headings: list[HeadingDrift] = []
        self.pooled: dict[Dof, PooledDof] = {}

    # -- the loop ----------------------------------------------------------------------------

    def iterate(self) -> tuple[Outcome, RobotModel]:
        """Validate, probe and update until converged, stable or out of iterations: the
        outcome and the model it ends on. Cancelled once ``cancelled()`` is true."""
        self._check_cancelled()
        for it in range(1, self.config.max_iterations + 1):
            report, (res_m, res_deg) = self._validate(it)
            if res_m <= self.config.threshold_m and res_deg <= self.config.threshold_deg:
                self.iterations.append(report)
                return Outcome.CONVERGED, self.model
            self._probe_all(it)
            candidate, moved = self._update(report)
            if it > 1 and not moved:
                return Outcome.STABLE, candidate
            self.model = candidate
        return Outcome.MAX_ITERATIONS, self.model

    def _validate(self, it: int) -> tuple[dict[str, Any], tuple[float, float]]:
        """Steps 2-5: the validation experiments, N times open loop; the iteration's report and
        its residual (m, deg)."""
        config, seed = self.config, self.config.seed + 1000 * it
        summaries = []
        for name in config.experiments:

            def on_run(r: ExperimentRun, n: str = name) -> None:
                self._tick(it, Stage.VALIDATING, f"{n} run {r.run_id}")

            summaries.append(run_experiment(
                self.db, name, EXPERIMENTS[name], self.model, self.executor, repeat=config.repeat,
                closed_loop=False, seed=seed, param_set_id=self.active.id, kind=RunKind.CALIBRATION,
                session_id=self.sid, meta={"iteration": it, "role": "validation"}, on_run=on_run,
            ))  # fmt: skip
        per_exp = [s.residuals() for s in summaries]
        residual = self.residual = (max(r[0] for r in per_exp), max(r[1] for r in per_exp))
        report = {
            "iteration": it, "params": model_to_json(self.model), "residual_m": residual[0],
            "residual_deg": residual[1], "experiments": [s.to_json() for s in summaries],
        }  # fmt: skip
        return report, residual

    def _probe_all(self, it: int) -> None:
        """Step 6: the identification probes of both DOFs; their estimates and drifts pooled."""
        seed = self.config.seed + 1000 * it
        for dof in (Dof.LINEAR, Dof.ANGULAR):
            for r in range(self.config.probes):
                est, drift = _probe(
                    self.db, self.executor, self.config, self.model, dof, seed + 500 + r, self.sid, it,
                    self.active,
                )  # fmt: skip
                self.estimates[dof].append(est)
                if isinstance(drift, SpinDrift):
                    self.drifts.append(drift)
                elif isinstance(drift, HeadingDrift):
                    self.headings.append(drift)
                self._tick(it, Stage.PROBING, f"{dof.value} probe {r + 1}")
        self.pooled = {dof: pool(dof, est) for dof, est in self.estimates.items()}

    def _update(self, report: dict[str, Any]) -> tuple[RobotModel, list[str]]:
        """The updated model from everything pooled so far, and the limits it moves
        significantly; the iteration's report completed and stored."""
        spin, heading = pool_drift(self.drifts), pool_heading(self.headings)
        candidate = _candidate(self.model, self.base, self.pooled, spin, heading)
        moved = _significant(self.model, candidate, self.pooled, self.config.param_tolerance)
        report.update(
            estimates={d.value: _pooled_json(p) for d, p in self.pooled.items()},
            spin_drift=None if spin is None else {
                "rho_x_m_per_rad": _edge(spin.rho_x, 1.0), "rho_y_m_per_rad": _edge(spin.rho_y, 1.0),
                "frames": spin.frames,
            },
            heading_drift=None if heading is None else {
                "kappa_rad_per_m": _edge(heading.kappa, 1.0), "direction": list(heading.direction),
                "frames": heading.frames,
            },
            max_change=_max_change(self.model, candidate),
            moved=moved,
        )  # fmt: skip
        self.iterations.append(report)
        self.db.update_calibration_session(self.sid, report={"iterations": self.iterations})
        return candidate, moved

    # -- progress ----------------------------------------------------------------------------

    def _check_cancelled(self) -> None:
        if self._cancelled is not None and self._cancelled():
            raise Cancelled

    def _tick(self, it: int, stage: Stage, msg: str) -> None:
        """One run done: Cancelled if asked to stop, else report progress."""
        self.done += 1
        self._check_cancelled()
        self._report(it, stage, self.runs_max, msg, self.model.limits.to_json())

    def _report(self, it: int, stage: Stage, runs_max: int, msg: str, params: dict[str, Any]) -> None:
        if self._progress is not None:
            res_m, res_deg = self.residual if self.residual is not None else (None, None)
            self._progress(CalibrationProgress(
                self.sid, it, self.config.max_iterations, stage, self.done, runs_max, msg, res_m, res_deg,
                params,
            ))  # fmt: skip

    # -- the end -----------------------------------------------------------------------------

    def aborted(self) -> CalibrationResult:
        """Cancelled: the session ends ``aborted`` with no new parameter set."""
        self.db.flush_samples()
        self.db.update_calibration_session(
            self.sid, status=CalibrationStatus.ABORTED, report={"iterations": self.iterations}
        )
        active = self.active
        return CalibrationResult(
            self.sid, Outcome.ABORTED, tuple(self.iterations), active.id, None, active.params, None, ()
        )

    def completed(self, outcome: Outcome, final: RobotModel) -> CalibrationResult:
        """The new parameter set (inactive) from ``final``, its diff and the session's record."""
        db, sid, active = self.db, self.sid, self.active
        db.flush_samples()
        name = self.config.name or f"calibration {sid} ({self.executor.label}, {outcome.value})"
        new_json = model_to_json(final)
        ps = db.create_param_set(
            name, new_json, Provenance.CALIBRATION, calibration_id=sid, parent_id=active.id
        )
        diff = diff_models(self.start, final, _sigmas(self.pooled))
        result = CalibrationResult(
            sid, outcome, tuple(self.iterations), active.id, ps.id, active.params, new_json, diff
        )
        db.update_calibration_session(
            sid, status=CalibrationStatus.COMPLETED, result_param_set_id=ps.id,
            report={**result.to_json(), "decision": "pending"},
        )  # fmt: skip
        self._report(len(self.iterations), Stage.DONE, self.done, outcome.value, new_json)
        return result


def _probe(
    db: Database, executor: Executor, config: CalibrationConfig, model: RobotModel, dof: Dof, seed: int,
    sid: int, it: int, active: ParamSet,
) -> tuple[DofEstimate, SpinDrift | HeadingDrift | None]:  # fmt: skip
    """One probe run: its estimate and its drift (angular: the spin drift, linear: the heading
    drift; None if it cannot be identified: the reason goes to the run's metrics)."""
    # Probes are mixed with the uncorrected preset geometry, so that the gain and deadband
    # every iteration measures are relative to the same model and pool.
    base = preset(config.geometry)
    sched = probe_schedule(dof, model.limits, base, settings=config.probe)
    meta = {"iteration": it, "role": "probe", "dof": dof.value}
    ctx = RunContext(RunKind.CALIBRATION, active.id, sid, meta, seed)
    out = executor.run_schedule(db, sched, replace(model, geometry=base), ctx)
    est = estimate_dof(out.log.run_log(), base, dof)
    metrics: dict[str, object] = {
        q: getattr(est, q).value for q in ("max_speed", "accel", "decel", "gain", "latency_s")
        if getattr(est, q) is not None
    }  # fmt: skip
    refusals = [[r.parameter, r.reason] for r in est.refusals]
    drift: SpinDrift | HeadingDrift | None = None
    lat = est.latency_s.value if est.latency_s is not None else 0.0
    try:
        if dof is Dof.ANGULAR:
            drift = estimate_spin_drift(out.log.run_log(), base, lat)
            metrics["spin_drift_m_per_rad"] = [drift.rho_x.value, drift.rho_y.value]
        else:
            drift = estimate_heading_drift(out.log.run_log(), base, lat)
            metrics["heading_drift_rad_per_m"] = drift.kappa.value
    except NotIdentifiable as exc:
        refusals.append([exc.parameter, exc.reason])
    metrics["refusals"] = refusals
    db.add_run_metrics(out.run_id, metrics)
    return est, drift


def _candidate(
    model: RobotModel,
    base: Any,
    pooled: dict[Dof, PooledDof],
    spin: SpinDrift | None,
    heading: HeadingDrift | None,
) -> RobotModel:
    lin, ang = pooled.get(Dof.LINEAR), pooled.get(Dof.ANGULAR)
    limits = updated_params(model.limits, lin, ang)
    geometry = corrected_geometry(base, lin, ang, spin, heading)
    lat = [p.latency_s for p in (lin, ang) if p is not None and p.latency_s is not None]
    latency = model.latency_s
    if lat:
        # Only a latency the probes resolve (above MIN_LATENCY_S and 3 σ) is compensated.
        best = min(lat, key=lambda e: e.sigma)
        latency = best.value if best.value > max(MIN_LATENCY_S, 3.0 * best.sigma) else 0.0
    return replace(model, limits=limits, geometry=geometry, latency_s=latency)


def accept_calibration(db: Database, result: CalibrationResult) -> ParamSet:
    """Activate the result's parameter set and record the decision in the session."""
    if result.new_param_set_id is None:
        raise InvalidParameter("calibration", result.session_id, "produced no parameter set")
    ps = db.activate_param_set(result.new_param_set_id)
    db.update_calibration_session(result.session_id, report={**result.to_json(), "decision": "accepted"})
    return ps


def reject_calibration(db: Database, result: CalibrationResult) -> None:
    """Leave the result's set inactive and record the decision in the session."""
    db.update_calibration_session(result.session_id, report={**result.to_json(), "decision": "rejected"})
