"""Identification of the kinematic limits from a logged run (paper Table I, steps 4–6).

Per DOF (linear: speed along the commanded direction in m/s; angular: yaw rate in rad/s) the
robot is the paper's kinematic model: its speed follows the commanded speed ``c`` (the
planner's model of the duty sent, ``unmix``) through a rate limiter,

    target = clip(k·c − b, 0, vmax),   dv/dt = a⁺ while v < target, −a⁻ while v > target,

measured ``τ`` later (latency); ``k`` is the duty-to-speed gain ratio (true speed per commanded
speed) and ``b`` the deadband in speed units. For a step command this is the trapezoid of
eq. 4: accelerate at a⁺, cruise at vmax, decelerate at a⁻. The measured along-track position
is differentiated with a Savitzky–Golay kernel, the model's position gets the same kernel (so
the smoothing of corners biases nothing), and (k, b, vmax, a⁺, a⁻, τ) are fitted by
Levenberg–Marquardt least squares. The phases (accelerate, cruise, decelerate, follow, rest)
follow from the fit. A limit counts as identified only if it bound the motion, with the
command ``margin`` beyond the robot, for ``min_phase_s`` plus the SG window; before a steady
follow phase has measured the gain, "beyond" must hold for every gain in ``gain_band``. The
gain needs such a follow phase, the deadband two of them at different levels; otherwise the
parameter is refused with the reason (the limits stay in the fit: one that binds briefly
still shapes it; an unidentified deadband is fixed at 0). Uncertainties are the fit
covariance scaled by the residual variance and the residuals' integrated autocorrelation time.

The robot must be at rest when the log starts (its first setpoint).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt
from omniball.planner.calibrate_fit import Dof, RunLog, Track, autocorr_time, lm, project, simulate
from omniball.planner.errors import InvalidParameter, PlannerError
from omniball.planner.geometry import DriveGeometry, MixTable

FloatArray = npt.NDArray[np.float64]
__all__ = [
    "Dof", "DofEstimate", "Estimate", "EstimatorSettings", "NotIdentifiable", "Phase", "PhaseSpan",
    "Refusal", "RunLog", "edge_name", "estimate_dof",
]  # fmt: skip


class Phase(StrEnum):
    """What bound the fitted motion: nothing commanded, a limit, or the command itself."""

    REST = "rest"
    ACCEL = "accel"
    CRUISE = "cruise"
    DECEL = "decel"
    FOLLOW = "follow"


class NotIdentifiable(PlannerError):
    """The data cannot identify ``parameter`` (an edge name such as ``linear.max_speed_m_s``)."""

    def __init__(self, parameter: str, reason: str) -> None:
        self.parameter = parameter
        self.reason = reason
        super().__init__(f"{parameter}: not identifiable: {reason}")


_EDGE = {
    "max_speed": ("max_speed_m_s", "max_speed_deg_s"), "accel": ("accel_m_s2", "accel_deg_s2"),
    "decel": ("decel_m_s2", "decel_deg_s2"), "gain": ("gain_duty_per_m_s", "gain_duty_per_rad_s"),
}  # fmt: skip


def edge_name(dof: Dof, quantity: str) -> str:
    """``linear.max_speed_m_s``, ``angular.accel_deg_s2``, ``linear.gain_duty_per_m_s``, …"""
    names = _EDGE.get(quantity, (quantity, quantity))
    return f"{dof.value}.{names[0] if dof is Dof.LINEAR else names[1]}"


@dataclass(frozen=True, slots=True)
class Estimate:
    """A value and its 1-σ uncertainty, SI (m/s, m/s², rad/s, rad/s², s, duty)."""

    value: float
    sigma: float


@dataclass(frozen=True, slots=True)
class Refusal:
    """A parameter (edge name) the run cannot identify, and why."""

    parameter: str
    reason: str


@dataclass(frozen=True, slots=True)
class PhaseSpan:
    """One phase of the fitted motion, in measurement time (s, the log's clock)."""

    phase: Phase
    start_s: float
    end_s: float


@dataclass(frozen=True, slots=True)
class EstimatorSettings:
    """SG window (s), the least time a limit must bind (s), the command's lead over the robot
    that counts as binding (fraction of the peak speed), least spread of two follow levels,
    and the gain ratios thought possible before a steady follow phase measures the gain."""

    window_s: float = 0.5
    min_phase_s: float = 0.3
    margin_fraction: float = 0.05
    level_ratio: float = 0.6
    gain_band: tuple[float, float] = (0.7, 1.3)

    def __post_init__(self) -> None:
        for name, lo, hi in (("window_s", 0.1, 5.0), ("min_phase_s", 0.0, 10.0),
                             ("margin_fraction", 0.0, 0.5), ("level_ratio", 0.1, 0.95)):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int | float) and lo <= v <= hi):
                raise InvalidParameter(f"estimator.{name}", v, f"must be within [{lo}, {hi}]")
        lo_k, hi_k = self.gain_band
        if not 0.0 < lo_k <= 1.0 <= hi_k < 10.0:
            raise InvalidParameter("estimator.gain_band", self.gain_band, "must hold 1, within (0, 10)")


@dataclass(frozen=True, slots=True)
class DofEstimate:
    """One DOF of one run. ``speed_ratio`` is k, ``offset`` is b (speed units); ``gain`` is
    duty per unit speed of the busiest motor and ``deadband_duty`` its deadband."""

    dof: Dof
    #: Limits in SI (m/s, m/s² or rad/s, rad/s²); None when refused (see ``refusals``).
    max_speed: Estimate | None = None
    accel: Estimate | None = None
    decel: Estimate | None = None
    speed_ratio: Estimate | None = None
    offset: Estimate | None = None
    gain: Estimate | None = None
    deadband_duty: Estimate | None = None
    latency_s: Estimate | None = None
    #: Mean commanded direction in the body frame (linear DOF; (0, 0) for the angular one).
    direction: tuple[float, float] = (1.0, 0.0)
    phases: tuple[PhaseSpan, ...] = ()
    refusals: tuple[Refusal, ...] = ()
    rms_residual: float = math.nan

    def require(self, *quantities: str) -> None:
        """Raise NotIdentifiable for the first of ``quantities`` (e.g. "max_speed") not identified."""
        for q in quantities:
            if q not in _QUANTITIES:
                raise InvalidParameter("quantity", q, f"must be one of {list(_QUANTITIES)}")
            if getattr(self, q) is None:
                name = edge_name(self.dof, q)
                why = next((r.reason for r in self.refusals if r.parameter == name), "not estimated")
                raise NotIdentifiable(name, why)


_QUANTITIES = ("max_speed", "accel", "decel", "speed_ratio", "offset", "gain", "deadband_duty", "latency_s")
_FREE_NAMES = ("speed_ratio", "offset", "max_speed", "accel", "decel", "latency_s")


def estimate_dof(
    log: RunLog, geometry: DriveGeometry, dof: Dof, settings: EstimatorSettings | None = None
) -> DofEstimate:
    """Estimate one DOF's limits, gain, deadband and latency from ``log`` (see module doc).

    ``geometry`` is the planner's model the duties were mixed with. A DOF that was never
    commanded returns an estimate with every parameter refused ("did not move").
    """
    st = settings or EstimatorSettings()
    tr = project(log, geometry, dof, st.window_s)
    if tr is None:
        names = ("max_speed", "accel", "decel", "gain", "deadband_duty")
        return DofEstimate(dof, refusals=tuple(Refusal(edge_name(dof, q), "did not move") for q in names))
    vs = tr.peak
    v = tr.v_meas
    q = max(1, round(0.3 / float(tr.t[1] - tr.t[0])))
    slope = (v[q:] - v[:-q]) / (tr.t[q] - tr.t[0])
    a0 = max(float(np.percentile(slope, 98)), 0.05 * vs)
    d0 = max(float(-np.percentile(slope, 2)), 0.05 * vs)
    p = np.array([1.0, 0.0, 1.02 * float(np.percentile(v, 99.5)), a0, d0, 0.0])
    steps = np.array([1e-3, 1e-3 * vs, 1e-3 * vs, 1e-3 * vs, 1e-3 * vs, 2e-3])

    bounds = (
        np.array([0.2, -0.3 * vs, 0.01 * vs, 1e-3 * vs, 1e-3 * vs, -0.2]),
        np.array([5.0, 0.3 * vs, 1e3 * vs, 1e4 * vs, 1e4 * vs, 1.0]),
    )

    def resid(x: FloatArray) -> FloatArray:
        return v - simulate(tr, x)[1]

    taus = np.arange(-0.1, 0.41, 0.05)
    p[5] = taus[int(np.argmin([float(np.sum(resid(np.r_[p[:5], tau]) ** 2)) for tau in taus]))]
    free = list(range(6))
    p, jac = lm(resid, p, free, steps, bounds)
    verdict = _identify(tr, p, st)
    if "offset" in verdict:
        # One speed level cannot split gain from deadband: fit the gain alone (b = 0). The
        # limits stay free even when refused: a limit that binds briefly still shapes the fit.
        p[1] = 0.0
        free = [0, 2, 3, 4, 5]
        p, jac = lm(resid, p, free, steps, bounds)
        verdict = {**_identify(tr, p, st), "offset": verdict["offset"]}
    norms = np.linalg.norm(jac, axis=0)
    if norms[-1] <= 1e-6 * norms.max():
        # Only limits bound the motion and no limit's start depends on the command's timing.
        verdict["latency_s"] = "the response does not depend on when the command changed"
    r = resid(p)
    dof_n = max(1, r.shape[0] - len(free))
    sigma2 = float(r @ r) / dof_n
    cov = np.linalg.pinv(jac.T @ jac) * sigma2 * autocorr_time(r)
    est: dict[str, Estimate] = {}
    for j, i in enumerate(free):
        if _FREE_NAMES[i] not in verdict:
            est[_FREE_NAMES[i]] = Estimate(float(p[i]), float(math.sqrt(max(cov[j, j], 0.0))))
    return _finish(tr, p, est, verdict, dof, geometry, float(math.sqrt(sigma2)))


def _identify(tr: Track, p: FloatArray, st: EstimatorSettings) -> dict[str, str]:
    """Reasons for the parameters the fit ``p`` cannot support (empty: all identified).

    A limit must bind, with the command ``margin`` beyond what the robot does, for
    ``min_phase_s`` plus the SG window (a shorter phase can be an artefact of the smoothing);
    the gain needs the robot to follow a steady command that long, the deadband two levels."""
    vf, _, want = simulate(tr, p)
    h = float(tr.fine_t[1] - tr.fine_t[0])
    k, b, vmax, a_up, a_dn = (float(x) for x in p[:5])
    margin = st.margin_fraction * tr.peak * k
    prev = np.concatenate([[0.0], vf[:-1]])
    target = np.clip(want, 0.0, vmax)
    c = tr.c_fine
    # Steady: the command stays within 2 % of the peak for half an SG window either side.
    w = max(1, round(0.5 * st.window_s / h))
    padded = np.pad(c, w, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * w + 1)
    steady = windows.max(axis=1) - windows.min(axis=1) <= 0.02 * tr.peak
    capped = (want - vmax > margin) & (vf >= vmax * (1.0 - 1e-9))
    follow = (np.abs(target - vf) <= 1e-9 * tr.peak) & (c > 0.05 * tr.peak) & ~capped & steady
    span = st.min_phase_s + st.window_s
    need = span / h
    # Until a steady follow phase pins the gain, a limit only counts where no plausible gain
    # (within st.gain_band) would let the robot have followed the command.
    k_lo, k_hi = (k, k) if follow.sum() >= need else st.gain_band
    up = (vf - prev > 0.999 * a_up * h) & (k_lo * c - b - vf > margin)
    down = (prev - vf > 0.999 * a_dn * h) & (vf - np.maximum(k_hi * c - b, 0.0) > margin)
    cruised = capped.sum() >= need
    capped &= k_lo * c - b - vmax > margin
    out: dict[str, str] = {}
    if up.sum() < need:
        out["accel"] = (
            f"the robot kept up with every commanded speed-up (the command was never {margin:.3g} "
            f"ahead for {span:g} s); command a faster ramp than the robot can follow"
        )
    if down.sum() < need:
        out["decel"] = (
            f"the robot kept up with every commanded slow-down (never {margin:.3g} behind for "
            f"{span:g} s); command a faster stop than the robot can follow"
        )
    if capped.sum() < need and cruised:
        out["max_speed"] = (
            f"the robot cruised below its command, but with no steady follow phase to measure the "
            f"gain a gain ratio within {st.gain_band} could explain that; add a slower level"
        )
    elif capped.sum() < need:
        asked, got = float(want.max()), float(tr.v_meas.max())
        out["max_speed"] = (
            f"the robot never cruised at a limit for {span:g} s (the command asked for at most "
            f"{asked:.4g}, the robot reached {got:.4g}): a move too short or too slow to reach vmax "
            "cannot identify it"
        )
    if follow.sum() < need:
        out["speed_ratio"] = f"the robot never followed a steady command below its limits for {span:g} s"
    levels = c[follow]
    low = levels < st.level_ratio * levels.max() if levels.size else levels > 0
    if low.sum() < need or (~low).sum() < need:
        out["offset"] = (
            f"needs the robot to follow two steady speed levels for {span:g} s each, one below "
            f"{st.level_ratio:.0%} of the other"
        )
    return out


def _finish(
    tr: Track,
    p: FloatArray,
    est: dict[str, Estimate],
    refused: dict[str, str],
    dof: Dof,
    geometry: DriveGeometry,
    rms: float,
) -> DofEstimate:
    vf, _, want = simulate(tr, p)
    h = float(tr.fine_t[1] - tr.fine_t[0])
    prev = np.concatenate([[0.0], vf[:-1]])
    label = np.full(vf.shape[0], Phase.FOLLOW.value, dtype=object)
    label[(want <= 0.0) & (vf <= 1e-9)] = Phase.REST.value
    label[vf - prev > 0.999 * p[3] * h] = Phase.ACCEL.value
    label[prev - vf > 0.999 * p[4] * h] = Phase.DECEL.value
    label[(want > p[2]) & (vf >= p[2] * (1.0 - 1e-9))] = Phase.CRUISE.value
    cuts = np.flatnonzero(label[1:] != label[:-1]) + 1
    starts, ends = np.r_[0, cuts], np.r_[cuts, vf.shape[0]]
    phases = tuple(
        PhaseSpan(Phase(label[s]), float(tr.fine_t[s] + p[5]), float(tr.fine_t[e - 1] + p[5]))
        for s, e in zip(starts, ends, strict=True)
    )
    dir3 = (tr.direction[0], tr.direction[1], 0.0) if dof is Dof.LINEAR else (0.0, 0.0, 1.0)
    coef = np.abs(MixTable.of(geometry).duty_matrix @ np.array(dir3))
    busy = coef >= 0.5 * coef.max()
    g_model = float(coef.max())
    db_model = float(np.mean([b.deadband_duty for b, on in zip(geometry.balls, busy, strict=True) if on]))
    gain = dead = None
    kk, bb = est.get("speed_ratio"), est.get("offset")
    if kk is not None:
        gain = Estimate(g_model / kk.value, g_model * kk.sigma / kk.value**2)
        if bb is not None:
            dead = Estimate(db_model + bb.value * gain.value, abs(gain.value) * bb.sigma)
    why = {**refused, "gain": refused.get("speed_ratio", ""), "deadband_duty": refused.get("offset", "")}
    if "speed_ratio" in refused:
        why["deadband_duty"] = refused["speed_ratio"]
    shown = ("max_speed", "accel", "decel", "latency_s") + (("gain",) if gain is None else ())
    shown += ("deadband_duty",) if dead is None else ()
    refusals = tuple(Refusal(edge_name(dof, q), why[q]) for q in shown if q in refused or why.get(q))
    return DofEstimate(
        dof,
        max_speed=est.get("max_speed"),
        accel=est.get("accel"),
        decel=est.get("decel"),
        speed_ratio=est.get("speed_ratio"),
        offset=est.get("offset"),
        gain=gain,
        deadband_duty=dead,
        latency_s=est.get("latency_s"),
        direction=tr.direction,
        phases=phases,
        refusals=refusals,
        rms_residual=rms,
    )
