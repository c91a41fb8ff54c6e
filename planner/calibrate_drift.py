"""Drifts that separate the balls' gains: the spin drift (translation per radian of a turn in
place) and the heading drift (yaw per metre of a straight run).

Balls whose true gains differ make a commanded spin translate the body too: with per-ball
gain ratios c (true surface speed per commanded one), a commanded yaw rate ω gives the body
twist ``pinv(M)·diag(c)·M·(0, 0, ω)``, whose translation ``ρ·ω`` (ρ in m/rad, body frame:
x forward, y left) is zero only when the balls that add translation cancel. A turn in place
then traces a circle of radius |ρ|. ρ is two linear conditions on c besides the per-DOF gains
(``omniball.planner.calibrate_update.corrected_geometry``); for ``diamond-4`` it separates the front
ball from the rear (ρ_y = r·(c_front − c_rear)/2) and the left from the right, which the
forward and yaw gains alone cannot.

Estimation from one log (an angular probe: no commanded translation, several turns): with the
commanded yaw rate ω_c(t) (``geometry.unmix`` of the duty, each setpoint held) and the measured
heading θ(t), the world position is linear in the unknowns,

    p(t) = p₀ + A(t)·ρ,     A(t) = ∫₀ᵗ ω_c(τ − τ_lat) R(θ(τ)) dτ,

so p₀ and ρ follow by least squares over every camera frame.

The heading drift κ (rad/m) of a straight run is the same idea for the yaw: a commanded
speed v along u gives the yaw rate ``pinv(M)[2]·diag(c)·M·u·v``, one more condition on c
(``diamond-4``: κ = (c_right − c_left)/(4r) straight ahead), which a straight line's final
heading shows directly. With the commanded travel s_c(t) = ∫ v_c(τ − τ_lat) dτ, the measured
heading is θ(t) = θ₀ + κ·s_c(t), again linear.

The 1-σ come from the residuals,
scaled by their integrated autocorrelation time (the slip noise is correlated). Pure: numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.planner.calibrate import Estimate, NotIdentifiable
from omniball.planner.calibrate_fit import RunLog, autocorr_time
from omniball.planner.geometry import DriveGeometry, unmix

FloatArray = npt.NDArray[np.float64]
MIN_TURN_RAD = 2.0 * math.pi
"""The commanded yaw must add up to at least one turn: the circle separates ρ from p₀."""
MAX_TRANSLATION_M_S = 1e-6
"""A spin probe commands no translation (m/s); anything more is not a turn in place."""


@dataclass(frozen=True, slots=True)
class SpinDrift:
    """Body translation per radian of commanded yaw (m/rad; x forward, y left), its 1-σ, and
    the camera frames and the commanded turn (rad) it came from."""

    rho_x: Estimate
    rho_y: Estimate
    frames: int
    turn_rad: float


def _rot(theta: FloatArray) -> FloatArray:
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def estimate_spin_drift(log: RunLog, geometry: DriveGeometry, latency_s: float = 0.0) -> SpinDrift:
    """ρ from a turn in place (module doc); ``geometry`` is the model the duty was mixed with,
    ``latency_s`` the delay from command to measured motion. NotIdentifiable
    (``drive.spin_drift``) for a log that translates on command or turns less than once."""
    twist = unmix(geometry, log.duty)
    if np.abs(twist[:, :2]).max() > MAX_TRANSLATION_M_S:
        raise NotIdentifiable("drive.spin_drift", "the run commands a translation: not a turn in place")
    t = log.t_cmd_s
    dt = np.diff(t)
    wz = twist[:-1, 2]
    turn = float(np.sum(np.abs(wz) * dt))
    if turn < MIN_TURN_RAD:
        raise NotIdentifiable(
            "drive.spin_drift", f"the run turns {math.degrees(turn):.0f}°; at least one full turn is needed"
        )
    heading = np.unwrap(log.heading_rad)
    mid = 0.5 * (t[:-1] + t[1:]) + latency_s
    theta = np.interp(mid, log.t_meas_s, heading)
    steps = (wz * dt)[:, None, None] * _rot(theta)
    a = np.concatenate([np.zeros((1, 2, 2)), np.cumsum(steps, axis=0)])  # A at t_cmd + latency
    tm = log.t_meas_s - latency_s
    n = tm.shape[0]
    a_meas = np.empty((n, 2, 2))
    for i in range(2):
        for j in range(2):
            a_meas[:, i, j] = np.interp(tm, t, a[:, i, j])
    x = np.zeros((2 * n, 4))
    x[:n, 0], x[n:, 1] = 1.0, 1.0
    x[:n, 2:], x[n:, 2:] = a_meas[:, 0, :], a_meas[:, 1, :]
    y = np.concatenate([log.x_m, log.y_m])
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ beta
    dof = max(2 * n - 4, 1)
    s2 = float(resid @ resid) / dof
    tau = max(autocorr_time(resid[:n]), autocorr_time(resid[n:]))
    cov = s2 * np.linalg.inv(x.T @ x) * tau
    return SpinDrift(
        Estimate(float(beta[2]), math.sqrt(float(cov[2, 2]))),
        Estimate(float(beta[3]), math.sqrt(float(cov[3, 3]))),
        n,
        turn,
    )


@dataclass(frozen=True, slots=True)
class HeadingDrift:
    """Yaw per metre of commanded straight travel (rad/m, CCW positive) along the body-frame
    unit ``direction``, its 1-σ, the frames and the commanded travel (m) it came from."""

    kappa: Estimate
    direction: tuple[float, float]
    frames: int
    travel_m: float


MIN_TRAVEL_M = 1.0
"""A heading drift needs at least this much commanded travel (m)."""
MAX_YAW_RAD_S = 1e-6
"""A straight probe commands no yaw (rad/s)."""


def estimate_heading_drift(log: RunLog, geometry: DriveGeometry, latency_s: float = 0.0) -> HeadingDrift:
    """κ from a straight run (module doc); NotIdentifiable (``drive.heading_drift``) for a run
    that commands yaw, changes direction or travels less than ``MIN_TRAVEL_M``."""
    twist = unmix(geometry, log.duty)
    if np.abs(twist[:, 2]).max() > MAX_YAW_RAD_S:
        raise NotIdentifiable("drive.heading_drift", "the run commands a yaw rate: not a straight run")
    t = log.t_cmd_s
    dt = np.diff(t)
    v = twist[:-1, :2]
    speed = np.hypot(v[:, 0], v[:, 1])
    k = int(np.argmax(speed))
    u = v[k] / speed[k] if speed[k] > 0.0 else np.array([1.0, 0.0])
    along = v @ u
    if (np.abs(v - along[:, None] * u[None, :]) > 1e-6).any():
        raise NotIdentifiable("drive.heading_drift", "the run changes direction: not a straight run")
    travel = float(np.sum(np.abs(along) * dt))
    if travel < MIN_TRAVEL_M:
        raise NotIdentifiable(
            "drive.heading_drift", f"the run travels {travel:.2f} m; at least {MIN_TRAVEL_M:g} m is needed"
        )
    s_c = np.concatenate([[0.0], np.cumsum(along * dt)])
    s_meas = np.interp(log.t_meas_s - latency_s, t, s_c)
    x = np.column_stack([np.ones_like(s_meas), s_meas])
    y = np.unwrap(log.heading_rad)
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ beta
    s2 = float(resid @ resid) / max(y.shape[0] - 2, 1)
    cov = s2 * np.linalg.inv(x.T @ x) * autocorr_time(resid)
    return HeadingDrift(
        Estimate(float(beta[1]), math.sqrt(float(cov[1, 1]))),
        (float(u[0]), float(u[1])),
        y.shape[0],
        travel,
    )


def pool_estimates(vals: Sequence[Estimate]) -> Estimate:
    """Inverse-variance mean of several runs' estimates, σ scaled up by the Birge ratio when
    they scatter more than their σ say."""
    v = np.array([e.value for e in vals])
    s = np.array([max(e.sigma, 1e-9) for e in vals])
    w = 1.0 / (s * s)
    mean = float(np.sum(w * v) / np.sum(w))
    sigma = math.sqrt(1.0 / float(np.sum(w)))
    if v.shape[0] > 1:
        chi2 = float(np.sum(w * (v - mean) ** 2))
        sigma *= max(1.0, math.sqrt(chi2 / (v.shape[0] - 1)))
    return Estimate(mean, sigma)


def pool_drift(drifts: Sequence[SpinDrift]) -> SpinDrift | None:
    """Several runs' ρ pooled (``pool_estimates``); None for none."""
    if not drifts:
        return None
    return SpinDrift(
        pool_estimates([d.rho_x for d in drifts]),
        pool_estimates([d.rho_y for d in drifts]),
        sum(d.frames for d in drifts),
        sum(d.turn_rad for d in drifts),
    )


def pool_heading(drifts: Sequence[HeadingDrift]) -> HeadingDrift | None:
    """Several straight runs' κ (one direction: the first's) pooled; None for none."""
    if not drifts:
        return None
    u = drifts[0].direction
    same = [d for d in drifts if abs(d.direction[0] * u[0] + d.direction[1] * u[1] - 1.0) < 1e-6]
    return HeadingDrift(
        pool_estimates([d.kappa for d in same]), u, sum(d.frames for d in same), sum(d.travel_m for d in same)
    )


def drift_rows(geometry: DriveGeometry) -> FloatArray:
    """(2, n): ρ = rows · c for the per-ball gain ratios c of ``geometry`` (ρ per unit yaw)."""
    m = geometry.kinematic_matrix()
    pinv = np.linalg.pinv(m)
    spin = m @ np.array([0.0, 0.0, 1.0])
    rows: FloatArray = pinv[:2] * spin[None, :]
    return rows


def heading_row(geometry: DriveGeometry, direction: tuple[float, float]) -> FloatArray:
    """(n,): κ = row · c for travel along the body-frame unit ``direction``."""
    m = geometry.kinematic_matrix()
    pinv = np.linalg.pinv(m)
    row: FloatArray = pinv[2] * (m @ np.array([direction[0], direction[1], 0.0]))
    return row
