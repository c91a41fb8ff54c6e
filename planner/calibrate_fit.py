"""The model and the numerics behind ``omniball.planner.calibrate``: a logged run projected on one DOF,
the rate-limited speed model, its Savitzky–Golay-filtered response, Levenberg–Marquardt.

Pure: numpy only."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import DriveGeometry, unmix

FloatArray = npt.NDArray[np.float64]


class Dof(StrEnum):
    LINEAR = "linear"
    ANGULAR = "angular"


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


def sg_kernel(half: int, dt: float) -> FloatArray:
    # Savitzky–Golay first derivative (polynomial order 1 or 2 give the same symmetric kernel).
    j = np.arange(-half, half + 1, dtype=np.float64)
    k: FloatArray = (j / (float(np.sum(j * j)) * dt))[::-1].copy()
    return k


@dataclass(frozen=True, slots=True)
class Track:
    """The run projected on one DOF: uniform grid, along-track measured speed, commands."""

    t: FloatArray
    v_meas: FloatArray
    kernel: FloatArray
    peak: float
    direction: tuple[float, float]
    fine_t: FloatArray
    c_fine: FloatArray


def project(log: RunLog, geometry: DriveGeometry, dof: Dof, window_s: float) -> Track | None:
    """The run along ``dof``: None if the DOF was never commanded."""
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
    kernel = sg_kernel(half, dt)
    v_meas = np.convolve(s, kernel, mode="valid")
    # The model runs on a grid of a whole fraction (<= 5 ms) of the setpoint period, from the
    # track's start, and holds each setpoint (zero before the first and after the last).
    period = float(np.median(np.diff(log.t_cmd_s)))
    h = period / max(1, math.ceil(period / 0.005 - 1e-9))
    fine_t = t[0] + np.arange(math.floor((t[-1] - t[0]) / h) + 2) * h
    k = np.searchsorted(log.t_cmd_s, fine_t + 1e-6 * h, side="right") - 1
    live = (k >= 0) & (fine_t < log.t_cmd_s[-1] + period)
    c_fine = np.where(live, c[np.clip(k, 0, c.shape[0] - 1)], 0.0)
    return Track(t, v_meas, kernel, peak, direction, fine_t, c_fine)


def simulate(tr: Track, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Model speed on the fine grid, its SG-filtered speed on the measured grid, and the
    unclipped target (k·c − b, 0 where nothing is commanded) on the fine grid. The fine-grid
    arrays are in command time; the model starts at rest and is time-invariant, so the delay
    τ shifts its position trace exactly (and continuously, unlike a shifted command)."""
    k, b, vmax, a_up, a_dn, tau = (float(x) for x in p)
    c = tr.c_fine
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
    v_model = np.convolve(np.interp(tr.t - tau, tr.fine_t, s), tr.kernel, mode="valid")
    return vf, v_model, want


def lm(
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


def autocorr_time(r: FloatArray) -> float:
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
