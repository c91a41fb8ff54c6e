"""What the Calibrate tab shows of a calibration job, as pure functions of the job JSON of
:meth:`omniball.web.service.RobotService.calibration` (unit-tested without a browser).

Residuals arrive in m and deg and are shown in cm and deg; limits arrive in edge units
(m/s, m/s², deg/s, deg/s²) and the chart shows each relative to the first iteration, in %.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
import numpy.typing as npt
from omniball.planner.errors import InvalidParameter

FloatArray = npt.NDArray[np.float64]

EXPERIMENTS = ("rotate90", "line3m", "lpath")
#: (short chart label, DOF key, limit key in edge JSON) of the six limits.
LIMITS = (
    ("lin v", "linear", "max_speed_m_s"),
    ("lin a", "linear", "accel_m_s2"),
    ("lin d", "linear", "decel_m_s2"),
    ("ang v", "angular", "max_speed_deg_s"),
    ("ang a", "angular", "accel_deg_s2"),
    ("ang d", "angular", "decel_deg_s2"),
)
NONE = "–"
#: The tab's label for each executor a calibration may run on (the config's ``executor``).
EXECUTOR_LABELS = {"virtual": "virtual simulator (fast)", "live": "robot, real time"}
EXECUTOR_BY_LABEL = {v: k for k, v in EXECUTOR_LABELS.items()}
_EXECUTOR_NOTES = {
    "virtual": "Runs on the simulator's virtual clock: minutes of runs take seconds. The robot must be idle.",
    "live": "Runs on the robot in real time: it drives the experiments and probes and returns to "
    "its start between runs. Needs free floor: 3 m × 3 m, and about 11 m straight ahead at the "
    "factory limits (from 5.5 m behind the start to 5.5 m ahead). The robot must be idle.",
}


class JobPhase(Enum):
    """Where the newest job is, as far as the panel's buttons are concerned."""

    NONE = "none"  # no job yet
    RUNNING = "running"
    AWAITING_DECISION = "awaiting_decision"  # finished with a new parameter set, undecided
    DONE = "done"  # decided, aborted, failed or finished without a new set


def job_phase(job: Mapping[str, Any] | None) -> JobPhase:
    if job is None:
        return JobPhase.NONE
    if job.get("status") == "running":
        return JobPhase.RUNNING
    result = job.get("result")
    if result and result.get("new_param_set_id") is not None and job.get("decision") is None:
        return JobPhase.AWAITING_DECISION
    return JobPhase.DONE


def calibration_config(
    experiments: Mapping[str, bool],
    repeat: float,
    max_iterations: float,
    threshold_cm: float,
    threshold_deg: float,
    executor: str,
) -> dict[str, Any]:
    """The ``start_calibration`` config from the tab's inputs; InvalidParameter names a bad one.

    The number inputs deliver floats, so whole numbers are required for the counts.
    ``executor`` is a key of :data:`EXECUTOR_LABELS`; whether this console offers it is the
    server's check.
    """
    chosen = [name for name in EXPERIMENTS if experiments.get(name)]
    if not chosen:
        raise InvalidParameter("experiments", [], f"tick at least one of {list(EXPERIMENTS)}")
    counts: dict[str, int] = {}
    for field, value, top in (("repeat", repeat, 100), ("max_iterations", max_iterations, 50)):
        if not math.isfinite(value) or value != int(value) or not 1 <= value <= top:
            raise InvalidParameter(field, value, f"must be a whole number within [1, {top}]")
        counts[field] = int(value)
    for field, value in (("threshold_cm", threshold_cm), ("threshold_deg", threshold_deg)):
        if not math.isfinite(value) or value <= 0.0:
            raise InvalidParameter(field, value, "must be > 0 and finite")
    if executor not in EXECUTOR_LABELS:
        raise InvalidParameter("executor", executor, f"must be one of {list(EXECUTOR_LABELS)}")
    return {
        "experiments": chosen,
        "repeat": counts["repeat"],
        "max_iterations": counts["max_iterations"],
        "threshold_cm": float(threshold_cm),
        "threshold_deg": float(threshold_deg),
        "executor": executor,
    }


def executor_note_md(executor: str) -> str:
    """What running on ``executor`` means for the operator (time, floor space, idle robot)."""
    return _EXECUTOR_NOTES.get(executor, f"_unknown executor {executor!r}_")


def progress_value(job: Mapping[str, Any] | None) -> float:
    """Progress bar value 0–100: runs done of the most the job may run (100 once finished)."""
    if job is None:
        return 0.0
    if job.get("status") != "running":
        return 100.0
    prog = job.get("progress") or {}
    done, most = prog.get("runs_done", 0), prog.get("runs_max", 0)
    return 100.0 * min(max(done / most, 0.0), 1.0) if most else 0.0


def _residual_text(prog: Mapping[str, Any]) -> str:
    m, deg = prog.get("residual_m"), prog.get("residual_deg")
    if m is None or deg is None:
        return ""
    return f" · residual {100.0 * m:.2f} cm, {deg:.2f}°"


def job_status_md(job: Mapping[str, Any] | None) -> str:
    """One line: job id and status, iteration, stage, runs, newest residual, message or error."""
    if job is None:
        return "_no calibration yet_"
    text = f"**Calibration #{job.get('id')}: {job.get('status')}**"
    prog = job.get("progress")
    if prog:
        text += (
            f" · iteration {prog.get('iteration')}/{prog.get('max_iterations')}, {prog.get('stage')}"
            f" · runs {prog.get('runs_done')}/{prog.get('runs_max')}{_residual_text(prog)}"
        )
        if prog.get("message") and prog["message"] != job.get("status"):  # the final message is the outcome
            text += f"  \n_{prog['message']}_"
    if job.get("error"):
        text += f"  \n**Error:** {job['error']}"
    decision = job.get("decision")
    if decision is not None:
        text += f"  \nNew parameter set **{decision}**."
    return text


@dataclass(frozen=True, slots=True)
class ConvergenceSeries:
    """Chart arrays, all one per iteration: residual in cm and deg, and each of :data:`LIMITS`
    as % of its first-iteration value (NaN where a value is missing or the first was 0)."""

    iteration: FloatArray
    residual_cm: FloatArray
    residual_deg: FloatArray
    limits_pct: tuple[FloatArray, ...]

    @property
    def count(self) -> int:
        return len(self.iteration)


def _limit(params: object, dof: str, key: str) -> float:
    if not isinstance(params, Mapping):
        return math.nan
    group = params.get(dof)
    value = group.get(key) if isinstance(group, Mapping) else None
    return float(value) if isinstance(value, (int, float)) else math.nan


def _num(value: object, scale: float = 1.0) -> float:
    return float(value) * scale if isinstance(value, (int, float)) else math.nan


def convergence_series(job: Mapping[str, Any] | None) -> ConvergenceSeries:
    """The convergence chart data from the job's ``history`` (sorted by iteration)."""
    history: Sequence[Mapping[str, Any]] = (job or {}).get("history") or []
    points = sorted(history, key=lambda h: _num(h.get("iteration")))
    iteration = np.array([_num(h.get("iteration")) for h in points], dtype=np.float64)
    residual_cm = np.array([_num(h.get("residual_m"), 100.0) for h in points], dtype=np.float64)
    residual_deg = np.array([_num(h.get("residual_deg")) for h in points], dtype=np.float64)
    limits: list[FloatArray] = []
    for _, dof, key in LIMITS:
        values = np.array([_limit(h.get("params"), dof, key) for h in points], dtype=np.float64)
        first = values[0] if len(values) else math.nan
        if math.isfinite(first) and first != 0.0:
            limits.append(100.0 * values / first)
        else:
            limits.append(np.full(len(values), math.nan))
    return ConvergenceSeries(iteration, residual_cm, residual_deg, tuple(limits))


def _fmt(value: object, fmt: str) -> str:
    return format(value, fmt) if isinstance(value, (int, float)) and math.isfinite(value) else NONE


def diff_table_md(diff: Sequence[Mapping[str, Any]]) -> str:
    """The result's parameter diff: name, old, new, ±1 σ (– if not estimated), change in %."""
    if not diff:
        return "_no parameter changes_"
    rows = ["| parameter | old | new | ±σ | change % |", "|:--|--:|--:|--:|--:|"]
    for c in diff:
        pct = _fmt(c.get("change_pct"), "+.1f")
        rows.append(
            f"| {c.get('name')} | {_fmt(c.get('old'), '.4g')} | {_fmt(c.get('new'), '.4g')} "
            f"| {_fmt(c.get('sigma'), '.2g')} | {pct} |"
        )
    return "\n".join(rows)


def result_md(job: Mapping[str, Any] | None) -> str:
    """Outcome, the new (inactive until accepted) parameter set and the diff table; '' before a result."""
    result = (job or {}).get("result")
    if not result:
        return ""
    new_id = result.get("new_param_set_id")
    head = f"**Outcome:** {result.get('outcome')} after {len(result.get('iterations') or [])} iteration(s)"
    head += f" · new parameter set #{new_id}" if new_id is not None else " · no new parameter set"
    return head + "\n\n" + diff_table_md(result.get("diff") or [])


#: The relative limit change below which the loop counts the parameters as settled (the
#: server's ``CalibrationConfig.param_tolerance``, 2 %).
PARAM_TOLERANCE_PCT = 2.0


def _residual_vs_threshold(res_cm: float, res_deg: float, threshold_cm: float, threshold_deg: float) -> str:
    """``residual 4.9 cm is above your 2 cm threshold`` (and/or the heading part)."""
    parts = []
    for value, limit, unit in ((res_cm, threshold_cm, " cm"), (res_deg, threshold_deg, "°")):
        if not math.isfinite(value):
            continue
        side = "within" if value <= limit else "above"
        parts.append(f"residual {value:.2g}{unit} is {side} your {limit:g}{unit} threshold")
    return "; ".join(parts) if parts else "no residual was measured"


def outcome_words(job: Mapping[str, Any] | None, threshold_cm: float, threshold_deg: float) -> str:
    """What the finished job's outcome means, in words, against the thresholds it ran with
    (cm, °): why it stopped, the last residual against each threshold, and for ``stable`` and
    ``max_iterations`` how much the limits still changed in the last iteration. '' while the
    job runs or without a result."""
    result = (job or {}).get("result")
    if not result:
        return ""
    iterations: Sequence[Mapping[str, Any]] = result.get("iterations") or []
    n = len(iterations)
    last = iterations[-1] if iterations else {}
    res_cm, res_deg = _num(last.get("residual_m"), 100.0), _num(last.get("residual_deg"))
    vs = _residual_vs_threshold(res_cm, res_deg, threshold_cm, threshold_deg)
    changes = [_num(i.get("max_change"), 100.0) for i in iterations if "max_change" in i]
    change = changes[-1] if changes else math.nan
    changed = f"{change:.1f} %" if math.isfinite(change) else NONE
    it = f"{n} iteration{'s' if n != 1 else ''}"
    outcome = result.get("outcome")
    if outcome == "converged":
        return f"**Converged** after {it}: {vs}."
    if outcome == "stable":
        return (
            f"**Stable** after {it}: the parameters changed < {PARAM_TOLERANCE_PCT:g} % between "
            f"iterations (largest change {changed}), so another iteration would not help; {vs}."
        )
    if outcome == "max_iterations":
        return (
            f"**Stopped at the iteration limit** ({it}): {vs}; the limits still changed by "
            f"{changed} in the last one."
        )
    if outcome == "aborted":
        return f"**Cancelled** after {it}: no new parameter set."
    return f"**{outcome}** after {it}: {vs}."
