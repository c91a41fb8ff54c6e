"""Identification of the kinematic limits from a logged run (paper Table I, steps 4–6).

Per DOF (linear: speed along the commanded direction in m/s; angular: yaw rate in rad/s) the
robot is modelled as the paper's kinematic model: the speed follows the commanded speed ``c``
(the planner's model of the duty it sent, ``unmix``) through a rate limiter,

    target(t) = clip(k · c(t − τ) − b, 0, vmax),   dv/dt = a⁺ while v < target, −a⁻ while v > target,

``k`` the duty-to-speed gain ratio (true speed per commanded speed), ``b`` the deadband in
speed units, ``τ`` the delay of the measurement behind the command (latency). For a step
command this is exactly the trapezoid of eq. 4: accelerate at a⁺, cruise at vmax, decelerate
at a⁻. The measured along-track position is differentiated with a Savitzky–Golay kernel; the
model's position gets the same kernel (so the smoothing of corners biases nothing), and
(k, b, vmax, a⁺, a⁻, τ) are fitted by Levenberg–Marquardt least squares. The phases follow
from the fit: a parameter counts as identified only if its limit bound the motion for at
least ``min_phase_s`` with the command ahead of the robot by ``margin``; otherwise it is
refused, with the reason, and held out of the fit. Uncertainties are the fit covariance,
scaled by the residual variance and the residuals' integrated autocorrelation time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from planner.errors import InvalidParameter, PlannerError
from planner.geometry import DriveGeometry, MixTable, unmix

FloatArray = npt.NDArray[np.float64]


class Dof(StrEnum):
    LINEAR = "linear"
    ANGULAR = "angular"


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


def edge_name(dof: Dof, quantity: str) -> str:
    """``linear.max_speed_m_s``, ``angular.accel_deg_s2``, ``linear.gain_duty_per_m_s``, …"""
    lin = dof is Dof.LINEAR
    unit = {
        "max_speed": "m_s" if lin else "deg_s", "accel": "m_s2" if lin else "deg_s2",
        "decel": "m_s2" if lin else "deg_s2", "gain": "duty_per_m_s" if lin else "duty_per_rad_s",
    }  # fmt: skip
    if quantity in ("max_speed", "accel", "decel"):
        return f"{dof.value}.{quantity}_{unit[quantity]}"
    if quantity == "gain":
        return f"{dof.value}.gain_{unit['gain']}"
    return f"{dof.value}.{quantity}"


@dataclass(frozen=True, slots=True)
class RunLog:
    """A logged run. Setpoint ``k`` (one duty per motor) was held from ``t_cmd_s[k]`` to
    ``t_cmd_s[k+1]``; the poses were captured at ``t_meas_s`` (s, same clock; heading rad)."""

    t_cmd_s: FloatArray
    duty: FloatArray
    t_meas_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray

    def __post_init__(self) -> None:
        for name in ("t_cmd_s", "duty", "t_meas_s", "x_m", "y_m", "heading_rad"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if not np.isfinite(a).all():
                raise InvalidParameter(f"log.{name}", "non-finite", "must be finite")
            object.__setattr__(self, name, a)
        if self.duty.ndim != 2 or self.duty.shape[0] != self.t_cmd_s.shape[0] or self.t_cmd_s.shape[0] < 2:
            raise InvalidParameter("log.duty", self.duty.shape, "must be (N >= 2, motors) like t_cmd_s")
        n = self.t_meas_s.shape[0]
        if n < 20 or not (self.x_m.shape == self.y_m.shape == self.heading_rad.shape == (n,)):
            raise InvalidParameter("log.t_meas_s", n, "needs >= 20 poses, with x, y, heading alike")
        for name in ("t_cmd_s", "t_meas_s"):
            if (np.diff(getattr(self, name)) <= 0.0).any():
                raise InvalidParameter(f"log.{name}", "not increasing", "must be strictly increasing")


@dataclass(frozen=True, slots=True)
class Estimate:
    """A value and its 1-σ uncertainty, SI (m/s, m/s², rad/s, rad/s², s, duty)."""

    value: float
    sigma: float


@dataclass(frozen=True, slots=True)
class Refusal:
    parameter: str
    reason: str


@dataclass(frozen=True, slots=True)
class PhaseSpan:
    phase: Phase
    start_s: float
    end_s: float


@dataclass(frozen=True, slots=True)
class EstimatorSettings:
    """SG window (s), the least time a limit must bind (s), the command's lead over the robot
    that counts as binding (fraction of the peak speed), least spread of two follow levels."""

    window_s: float = 0.5
    min_phase_s: float = 0.3
    margin_fraction: float = 0.05
    level_ratio: float = 0.6


@dataclass(frozen=True, slots=True)
class DofEstimate:
    """One DOF of one run. ``speed_ratio`` is k, ``offset`` is b (speed units); ``gain`` is
    duty per unit speed of the busiest motor and ``deadband_duty`` its deadband."""

    dof: Dof
    max_speed: Estimate | None = None
    accel: Estimate | None = None
    decel: Estimate | None = None
    speed_ratio: Estimate | None = None
    offset: Estimate | None = None
    gain: Estimate | None = None
    deadband_duty: Estimate | None = None
    latency_s: Estimate | None = None
    direction: tuple[float, float] = (1.0, 0.0)
    phases: tuple[PhaseSpan, ...] = ()
    refusals: tuple[Refusal, ...] = ()
    rms_residual: float = math.nan

    def require(self, *quantities: str) -> None:
        """Raise NotIdentifiable for the first of ``quantities`` (e.g. "max_speed") not identified."""
        for q in quantities:
            if getattr(self, q) is None:
                name = edge_name(self.dof, q)
                why = next((r.reason for r in self.refusals if r.parameter == name), "not estimated")
                raise NotIdentifiable(name, why)


_FREE_NAMES = ("speed_ratio", "offset", "max_speed", "accel", "decel", "latency_s")


def _sg_kernel(half: int, dt: float) -> FloatArray:
    # Savitzky–Golay first derivative (polynomial order 1 or 2 give the same symmetric kernel).
    j = np.arange(-half, half + 1, dtype=np.float64)
    k: FloatArray = (j / (float(np.sum(j * j)) * dt))[::-1].copy()
    return k


@dataclass(frozen=True, slots=True)
class _Track:
    """The run projected on one DOF: uniform grid, along-track measured speed, commands."""

    t: FloatArray
    v_meas: FloatArray
    kernel: FloatArray
    t_cmd_mid: FloatArray
    c_cmd: FloatArray
    peak: float
    direction: tuple[float, float]
    fine_t: FloatArray


def _track(log: RunLog, geometry: DriveGeometry, dof: Dof, window_s: float) -> _Track | None:
    tw = unmix(geometry, log.duty)
    c = np.hypot(tw[:, 0], tw[:, 1]) if dof is Dof.LINEAR else np.abs(tw[:, 2])
    peak = float(c.max())
    if peak <= (1e-4 if dof is Dof.LINEAR else 1e-3):
        return None
    dt = float(np.median(np.diff(log.t_meas_s)))
    half = max(2, round(window_s / dt / 2.0))
    # The robot rests before the first setpoint: the track starts half an SG window earlier
    # at the first measured pose, so the first move's onset is inside the fitted range.
    start = min(float(log.t_meas_s[0]), float(log.t_cmd_s[0]) - half * dt)
    t = np.arange(start, log.t_meas_s[-1] + 1e-9, dt)
    th = np.interp(t, log.t_meas_s, np.unwrap(log.heading_rad))
    moving = c > 1e-3 * peak
    idx = np.maximum.accumulate(np.where(moving, np.arange(c.shape[0]), 0))
    idx[: int(np.argmax(moving))] = int(np.argmax(moving))  # before the first move: its values
    k_at = np.clip(np.searchsorted(log.t_cmd_s, t, side="right") - 1, 0, c.shape[0] - 1)
    src = idx[k_at]
    if dof is Dof.LINEAR:
        bx, by = tw[src, 0] / c[src], tw[src, 1] / c[src]
        ux, uy = np.cos(th) * bx - np.sin(th) * by, np.sin(th) * bx + np.cos(th) * by
        dx = np.diff(np.interp(t, log.t_meas_s, log.x_m))
        dy = np.diff(np.interp(t, log.t_meas_s, log.y_m))
        ds = dx * ux[:-1] + dy * uy[:-1]
        body = tw[idx[moving.nonzero()[0]], :2]
        mean = body.mean(axis=0)
        direction = (float(mean[0] / np.hypot(*mean)), float(mean[1] / np.hypot(*mean)))
    else:
        ds = np.diff(th) * np.sign(tw[src, 2])[:-1]
        direction = (0.0, 0.0)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    if t.shape[0] < 4 * half + 8:
        raise InvalidParameter("log.t_meas_s", t.shape[0], f"too few poses for a {window_s} s window")
    kernel = _sg_kernel(half, dt)
    v_meas = np.convolve(s, kernel, mode="valid")
    hold = np.diff(log.t_cmd_s)
    hold = np.concatenate([hold, hold[-1:]])
    # Setpoint k at the middle of its hold; nothing commanded before the first or after the last.
    mid = np.concatenate([[log.t_cmd_s[0]], log.t_cmd_s + 0.5 * hold, [log.t_cmd_s[-1] + hold[-1]]])
    c = np.concatenate([[0.0], c, [0.0]])
    sub = max(1, math.ceil(dt / 0.01 - 1e-9))
    fine_t = t[0] + np.arange((t.shape[0] - 1) * sub + 1) * (dt / sub)
    return _Track(t, v_meas, kernel, mid, c, peak, direction, fine_t)


def _simulate(tr: _Track, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Model speed on the fine grid, its SG-filtered speed on the measured grid, and the
    unclipped target (k·c − b, 0 where nothing is commanded) on the fine grid."""
    k, b, vmax, a_up, a_dn, tau = (float(x) for x in p)
    c = np.interp(tr.fine_t - tau, tr.t_cmd_mid, tr.c_cmd)
    want = np.where(c > 1e-9, k * c - b, 0.0)
    target = np.clip(want, 0.0, vmax).tolist()
    h = float(tr.fine_t[1] - tr.fine_t[0])
    up, dn = a_up * h, a_dn * h
    v = 0.0
    out = [0.0] * len(target)
    for i, g in enumerate(target):
        d = g - v
        v = v + (up if d > up else (-dn if d < -dn else d))
        out[i] = v
    vf = np.asarray(out)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (vf[1:] + vf[:-1]) * h)])
    sub = (vf.shape[0] - 1) // (tr.t.shape[0] - 1)
    v_model = np.convolve(s[::sub], tr.kernel, mode="valid")
    return vf, v_model, want


def _lm(
    fun: Callable[[FloatArray], FloatArray],
    p0: FloatArray,
    free: list[int],
    steps: FloatArray,
    bounds: tuple[FloatArray, FloatArray],
) -> tuple[FloatArray, FloatArray]:
    """Levenberg–Marquardt on the free entries of ``p0`` within ``bounds``; returns (p, J at p)."""
    p = np.clip(p0, *bounds)
    r = fun(p)
    cost = float(r @ r)
    lam = 1e-3
    jac = np.zeros((r.shape[0], len(free)))
    for _ in range(40):
        for j, i in enumerate(free):
            q = p.copy()
            q[i] += steps[i]
            jac[:, j] = (fun(q) - r) / steps[i]
        a, g = jac.T @ jac, jac.T @ r
        improved = False
        for _ in range(8):
            delta = np.linalg.solve(a + lam * np.diag(np.diag(a)) + 1e-12 * np.eye(len(free)), -g)
            q = p.copy()
            q[free] += delta
            q = np.clip(q, *bounds)
            rq = fun(q)
            cq = float(rq @ rq)
            if cq < cost:
                improved = cost - cq > 1e-9 * cost
                p, r, cost, lam = q, rq, cq, max(lam / 3.0, 1e-7)
                break
            lam *= 4.0
        if not improved:
            break
    return p, jac


def estimate_dof(
    log: RunLog, geometry: DriveGeometry, dof: Dof, settings: EstimatorSettings | None = None
) -> DofEstimate:
    """Estimate one DOF's limits, gain, deadband and latency from ``log`` (see module doc).

    ``geometry`` is the planner's model the duties were mixed with. A DOF that was never
    commanded returns an estimate with every parameter refused ("did not move").
    """
    st = settings or EstimatorSettings()
    tr = _track(log, geometry, dof, st.window_s)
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
    unbound = np.array([1.0, 0.0, 1e3 * vs, 1e4 * vs, 1e4 * vs, 0.0])
    steps = np.array([1e-3, 1e-3 * vs, 1e-3 * vs, 1e-3 * vs, 1e-3 * vs, 2e-3])

    bounds = (
        np.array([0.2, -0.3 * vs, 0.01 * vs, 1e-3 * vs, 1e-3 * vs, -0.2]),
        np.array([5.0, 0.3 * vs, *unbound[2:5], 1.0]),
    )

    def resid(x: FloatArray) -> FloatArray:
        return v - _simulate(tr, x)[1]

    taus = np.arange(-0.1, 0.41, 0.05)
    p[5] = taus[int(np.argmin([float(np.sum(resid(np.r_[p[:5], tau]) ** 2)) for tau in taus]))]
    free = list(range(6))
    refusals: dict[str, str] = {}
    for _ in range(3):
        p, jac = _lm(resid, p, free, steps, bounds)
        verdict = _identify(tr, p, st)
        newly = [i for i in free if _FREE_NAMES[i] in verdict]
        if not newly:
            break
        for i in newly:
            refusals[_FREE_NAMES[i]] = verdict[_FREE_NAMES[i]]
            p[i] = unbound[i]
        free = [i for i in free if i not in newly]
    r = resid(p)
    dof_n = max(1, r.shape[0] - len(free))
    sigma2 = float(r @ r) / dof_n
    cov = np.linalg.pinv(jac.T @ jac) * sigma2 * _autocorr_time(r)
    est: dict[str, Estimate] = {}
    for j, i in enumerate(free):
        est[_FREE_NAMES[i]] = Estimate(float(p[i]), float(math.sqrt(max(cov[j, j], 0.0))))
    return _finish(tr, p, est, refusals, dof, geometry, float(math.sqrt(sigma2)))


def _autocorr_time(r: FloatArray) -> float:
    x = r - r.mean()
    var = float(x @ x)
    if var <= 0.0:
        return 1.0
    total = 1.0
    for lag in range(1, min(200, x.shape[0] // 4)):
        rho = float(x[lag:] @ x[:-lag]) / var
        if rho <= 0.0:
            break
        total += 2.0 * rho
    return total


def _identify(tr: _Track, p: FloatArray, st: EstimatorSettings) -> dict[str, str]:
    """Reasons for the parameters the fit ``p`` cannot support (empty: all identified).

    A limit must bind, with the command ``margin`` beyond what the robot does, for
    ``min_phase_s`` plus the SG window (a shorter phase can be an artefact of the smoothing);
    the gain needs the robot to follow a steady command that long, the deadband two levels."""
    vf, _, want = _simulate(tr, p)
    h = float(tr.fine_t[1] - tr.fine_t[0])
    k, vmax, a_up, a_dn = float(p[0]), float(p[2]), float(p[3]), float(p[4])
    margin = st.margin_fraction * tr.peak * k
    prev = np.concatenate([[0.0], vf[:-1]])
    target = np.clip(want, 0.0, vmax)
    c = np.interp(tr.fine_t - p[5], tr.t_cmd_mid, tr.c_cmd)
    steady = np.abs(np.gradient(c, h)) <= 0.05 * tr.peak
    up = (vf - prev > 0.999 * a_up * h) & (target - vf > margin)
    down = (prev - vf > 0.999 * a_dn * h) & (vf - target > margin)
    capped = (want - vmax > margin) & (vf >= vmax * (1.0 - 1e-9))
    follow = (np.abs(target - vf) <= 1e-9 * tr.peak) & (c > 0.05 * tr.peak) & ~capped & steady
    span = st.min_phase_s + st.window_s
    need = span / h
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
    if capped.sum() < need:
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
    tr: _Track,
    p: FloatArray,
    est: dict[str, Estimate],
    refused: dict[str, str],
    dof: Dof,
    geometry: DriveGeometry,
    rms: float,
) -> DofEstimate:
    vf, _, want = _simulate(tr, p)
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
        PhaseSpan(Phase(label[s]), float(tr.fine_t[s]), float(tr.fine_t[e - 1]))
        for s, e in zip(starts, ends, strict=True)
    )
    dir3 = (tr.direction[0], tr.direction[1], 0.0) if dof is Dof.LINEAR else (0.0, 0.0, 1.0)
    coef = np.abs(MixTable.of(geometry).duty_matrix @ np.array(dir3))
    busy = coef >= 0.5 * coef.max()
    g_model = float(coef.max())
    db_model = float(np.mean([b.deadband_duty for b, on in zip(geometry.balls, busy, strict=True) if on]))
    gain = dead = None
    if "speed_ratio" in est:
        kk = est["speed_ratio"]
        gain = Estimate(g_model / kk.value, g_model * kk.sigma / kk.value**2)
        if "offset" in est:
            bb = est["offset"]
            dead = Estimate(db_model + bb.value * gain.value, abs(gain.value) * bb.sigma)
    refusals = [Refusal(edge_name(dof, q), why) for q, why in refused.items() if q != "offset"]
    if gain is None:
        refusals.append(Refusal(edge_name(dof, "gain"), refused.get("speed_ratio", "not estimated")))
    if dead is None:
        why = refused.get("offset", refused.get("speed_ratio", "not estimated"))
        refusals.append(Refusal(edge_name(dof, "deadband_duty"), why))
    refusals = [r for r in refusals if not r.parameter.endswith(".speed_ratio")]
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
        refusals=tuple(refusals),
        rms_residual=rms,
    )
