"""Identification experiments and the parameter update of the calibration loop (Table I,
step 6): the probe commands, pooling of per-run estimates, the new limits and the drive
geometry corrected to the measured gains and deadbands. Pure: numpy only."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.planner.calibrate import Dof, DofEstimate, Estimate, Refusal, edge_name
from omniball.planner.calibrate_drift import HeadingDrift, SpinDrift, drift_rows, heading_row
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import Ball, DriveGeometry, MixTable, mix
from omniball.planner.params import DofLimits, MotionParams

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ProbeSettings:
    """An identification probe: one pulse per level (fraction of the assumed max speed), its
    ramps commanded ``excitation`` times faster than the assumed accel and decel, each level
    held ``plateau_s`` beyond the time the robot needs to reach it at 80 % of the assumed accel,
    and a rest of ``rest_s`` beyond its stop. A level above 1 drives the robot into its true
    max speed; two levels below it separate the gain from the deadband."""

    levels: tuple[float, ...] = (0.25, 0.6, 1.5)
    excitation: float = 3.0
    plateau_s: float = 1.5
    rest_s: float = 0.3

    def __post_init__(self) -> None:
        if not self.levels or any(not (0.01 <= lv <= 3.0) for lv in self.levels):
            raise InvalidParameter("probe.levels", self.levels, "must be fractions within [0.01, 3]")
        for name, lo, hi in (("excitation", 1.0, 20.0), ("plateau_s", 0.2, 30.0), ("rest_s", 0.0, 30.0)):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and lo <= v <= hi):
                raise InvalidParameter(f"probe.{name}", v, f"must be within [{lo}, {hi}]")


@dataclass(frozen=True, slots=True)
class CommandSchedule:
    """Setpoints every ``dt_s`` from t = 0, each held for ``dt_s``: the body twist meant
    (m/s, m/s, rad/s), its duty (N, motors), and the pose an ideal robot would be at."""

    dt_s: float
    t_s: FloatArray
    vx_m_s: FloatArray
    vy_m_s: FloatArray
    wz_rad_s: FloatArray
    duty: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray


def probe_schedule(
    dof: Dof,
    params: MotionParams,
    geometry: DriveGeometry,
    dt_s: float = 0.02,
    settings: ProbeSettings | None = None,
) -> CommandSchedule:
    """The identification probe of ``dof`` (linear: straight ahead; angular: turning CCW)
    scaled from the assumed ``params``. It commands more than the robot is assumed to deliver
    (ramps and a top level beyond the limits): a robot that only ever follows its command
    shows nothing of its limits."""
    st = settings or ProbeSettings()
    lim = params.linear if dof is Dof.LINEAR else params.angular
    parts: list[FloatArray] = [np.zeros(round(0.3 / dt_s))]
    for lv in st.levels:
        level = lv * lim.max_speed
        reach = min(level, 1.2 * lim.max_speed)
        n_up = max(1, math.floor(level / (st.excitation * lim.accel) / dt_s))
        n_dn = max(1, math.floor(level / (st.excitation * lim.decel) / dt_s))
        hold = st.plateau_s + 1.25 * reach / lim.accel
        rest = st.rest_s + 1.25 * reach / lim.decel
        parts += [
            level * np.arange(1, n_up + 1) / n_up,
            np.full(math.ceil(hold / dt_s), level),
            level * np.arange(n_dn - 1, -1, -1) / n_dn,
            np.zeros(math.ceil(rest / dt_s)),
        ]
    speed = np.concatenate(parts)
    zero = np.zeros_like(speed)
    vx, wz = (speed, zero) if dof is Dof.LINEAR else (zero, speed)
    duty = mix(geometry, vx, zero, wz).duty
    travel = np.concatenate([[0.0], np.cumsum(speed[:-1] * dt_s)])
    x, th = (travel, zero) if dof is Dof.LINEAR else (zero, travel)
    t = np.arange(speed.shape[0], dtype=np.float64) * dt_s
    return CommandSchedule(dt_s, t, vx, zero, wz, duty, x, zero.copy(), th)


_POOLED = ("max_speed", "accel", "decel", "gain", "deadband_duty", "latency_s")


@dataclass(frozen=True, slots=True)
class PooledDof:
    """Estimates of one DOF pooled over runs: inverse-variance mean, its σ scaled up by the
    Birge ratio when the runs scatter more than their σ say. ``refusals``: the parameters no
    run identified, with the first run's reason."""

    dof: Dof
    runs: int
    max_speed: Estimate | None
    accel: Estimate | None
    decel: Estimate | None
    gain: Estimate | None
    deadband_duty: Estimate | None
    latency_s: Estimate | None
    direction: tuple[float, float]
    refusals: tuple[Refusal, ...]


def _pool_one(values: Sequence[Estimate]) -> Estimate | None:
    if not values:
        return None
    x = np.array([e.value for e in values])
    s = np.array([max(e.sigma, 1e-12 + 1e-6 * abs(e.value)) for e in values])
    w = 1.0 / (s * s)
    mean = float(np.sum(w * x) / np.sum(w))
    sigma = math.sqrt(1.0 / float(np.sum(w)))
    if x.shape[0] > 1:
        birge = math.sqrt(float(np.sum(w * (x - mean) ** 2)) / (x.shape[0] - 1))
        sigma *= max(1.0, birge)
    return Estimate(mean, sigma)


def pool(dof: Dof, estimates: Sequence[DofEstimate]) -> PooledDof:
    """Pool the estimates of ``dof`` from several runs (those of other DOFs are ignored)."""
    mine = [e for e in estimates if e.dof is dof]
    got: dict[str, Estimate | None] = {}
    refusals = []
    for q in _POOLED:
        vals = [v for v in (getattr(e, q) for e in mine) if v is not None]
        got[q] = _pool_one(vals)
        if got[q] is None and q != "latency_s":
            name = edge_name(dof, q)
            why = next((r.reason for e in mine for r in e.refusals if r.parameter == name), "no run")
            refusals.append(Refusal(name, why))
    moved = [e for e in mine if e.latency_s is not None]
    direction = moved[0].direction if moved else (1.0, 0.0)
    return PooledDof(
        dof, len(mine), got["max_speed"], got["accel"], got["decel"], got["gain"], got["deadband_duty"],
        got["latency_s"], direction, tuple(refusals),
    )  # fmt: skip


def updated_params(
    current: MotionParams, linear: PooledDof | None, angular: PooledDof | None
) -> MotionParams:
    """``current`` with every identified limit replaced by its pooled estimate."""
    out = []
    for lim, pooled in ((current.linear, linear), (current.angular, angular)):
        vals = [lim.max_speed, lim.accel, lim.decel]
        if pooled is not None:
            for i, q in enumerate(("max_speed", "accel", "decel")):
                e = getattr(pooled, q)
                if e is not None:
                    vals[i] = e.value
        out.append(DofLimits(*vals))
    return MotionParams(out[0], out[1])


def corrected_geometry(
    base: DriveGeometry,
    linear: PooledDof | None,
    angular: PooledDof | None,
    spin: SpinDrift | None = None,
    heading: HeadingDrift | None = None,
) -> DriveGeometry:
    """``base`` with each ball's gain and deadband corrected so that the planner's model
    reproduces the measured per-DOF gain and deadband. Each DOF gives one linear condition on
    the per-ball gain ratios c (twist = pinv(M)·diag(c)·M·command) and one on the deadband
    offsets; the spin drift and the heading drift (``omniball.planner.calibrate_drift``), if given,
    three more on c. Each condition is weighted by its 1-σ; the smallest change from ``base``
    meeting them (weighted least squares where they are more than c has entries) is taken."""
    m = base.kinematic_matrix()
    pinv = np.linalg.pinv(m)
    table = MixTable.of(base)
    w_rows, k_vals, k_sig, q_rows, b_vals = [], [], [], [], []
    for pooled in (linear, angular):
        if pooled is None or pooled.gain is None:
            continue
        lin = pooled.dof is Dof.LINEAR
        u = np.array([*pooled.direction, 0.0]) if lin else np.array([0.0, 0.0, 1.0])
        coef = np.abs(table.duty_matrix @ u)
        busy = coef >= 0.5 * coef.max()
        g_model = float(coef.max())
        db_model = float(np.mean([b.deadband_duty for b, on in zip(base.balls, busy, strict=True) if on]))
        k = g_model / pooled.gain.value
        w_rows.append((u @ pinv) * (m @ u))
        k_vals.append(k)
        k_sig.append(max(k * pooled.gain.sigma / pooled.gain.value, 1e-9))
        if pooled.deadband_duty is not None:
            q_rows.append((u @ pinv) * np.sign(m @ u))
            b_vals.append((pooled.deadband_duty.value - db_model) / pooled.gain.value)
    if w_rows and spin is not None:
        rows = drift_rows(base)
        w_rows += [rows[0], rows[1]]
        k_vals += [spin.rho_x.value, spin.rho_y.value]
        k_sig += [max(spin.rho_x.sigma, 1e-9), max(spin.rho_y.sigma, 1e-9)]
    if w_rows and heading is not None:
        w_rows.append(heading_row(base, heading.direction))
        k_vals.append(heading.kappa.value)
        k_sig.append(max(heading.kappa.sigma, 1e-9))
    if not w_rows:
        return base
    sig = np.array(k_sig)
    w = np.array(w_rows) / sig[:, None]
    c = 1.0 + np.linalg.pinv(w) @ (np.array(k_vals) / sig - w @ np.ones(m.shape[0]))
    beta = np.linalg.pinv(np.array(q_rows)) @ np.array(b_vals) if q_rows else np.zeros(m.shape[0])
    balls = []
    for b, ci, bi in zip(base.balls, c, beta, strict=True):
        gain = b.gain_duty_per_m_s / max(float(ci), 0.2)
        dead = min(max(b.deadband_duty + float(bi) * gain, 0.0), 0.5)
        balls.append(Ball(b.name, b.px_m, b.py_m, b.dir_x, b.dir_y, gain, b.sign, dead))
    return DriveGeometry(base.name, tuple(balls))
