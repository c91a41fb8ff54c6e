"""Vectorised closed-form profiles of one DOF with separate acceleration and deceleration.

Every function takes numpy arrays, one element per profile, so a 1000-segment path is solved
in one pass. A profile moves a non-negative distance ``d`` in the direction of travel from
``v0 >= 0`` to ``v_final >= 0`` in three phases (paper §V-D, Fig. 5/6): ``t1`` changing speed
from ``v0`` to the peak at ``a1``, ``t2`` cruising at the peak, ``t3`` changing to ``v_final``
at ``a3`` (``-decel`` unless a stretched profile must speed up at the end). Units are whatever
the limits use (m or rad), always SI. ``docs/planner.md`` derives the formulas; the scalar API
is :mod:`omniball.planner.profile`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, TypeVar, cast

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: Distances and speeds below this are treated as zero (1 pm, 1 pm/s; or prad).
EPS = 1e-12


class ProfileCase(StrEnum):
    """Shape of an executed profile."""

    TRAPEZOID = "I"
    TRIANGLE = "II"
    NONE = "none"
    BRAKE = "brake"


@dataclass(frozen=True, slots=True)
class ProfileArrays:
    """Coefficients of many profiles, one array element per profile (SI units)."""

    distance: FloatArray
    v0: FloatArray
    v_peak: FloatArray
    v_final: FloatArray
    a1: FloatArray
    a3: FloatArray
    t1: FloatArray
    t2: FloatArray
    t3: FloatArray
    #: False where ``v_final`` could not be reached in ``distance`` (braking or short ramp).
    final_speed_reached: BoolArray
    moving: BoolArray
    #: True where v0 was too high to slow to the requested final speed within ``distance``:
    #: the profile brakes at decel all the way and arrives faster (``v_final`` is that speed).
    braked: BoolArray

    @property
    def duration(self) -> FloatArray:
        return self.t1 + self.t2 + self.t3

    def cases(self) -> list[ProfileCase]:
        out: list[ProfileCase] = []
        for moving, braked, t2 in zip(self.moving, self.braked, self.t2, strict=True):
            if not moving:
                out.append(ProfileCase.NONE)
            elif braked:
                out.append(ProfileCase.BRAKE)
            elif t2 > 0.0:
                out.append(ProfileCase.TRAPEZOID)
            else:
                out.append(ProfileCase.TRIANGLE)
        return out

    def waypoint_radius(self) -> FloatArray:
        """Eq. 7: WR = |0.5 · a⁻ · t3²|, the distance covered while slowing in phase 3."""
        return np.abs(0.5 * self.a3 * self.t3 * self.t3)

    def row(self, i: int) -> ProfileArrays:
        """Row ``i`` of profiles held as 2-D arrays (views, no copy)."""
        return ProfileArrays(
            self.distance[i],
            self.v0[i],
            self.v_peak[i],
            self.v_final[i],
            self.a1[i],
            self.a3[i],
            self.t1[i],
            self.t2[i],
            self.t3[i],
            self.final_speed_reached[i],
            self.moving[i],
            self.braked[i],
        )


#: A limit: one value for every profile, or a column (m, 1) with one value per row of (m, k)
#: profiles (the planner solves its linear and angular DOF as the two rows of one array).
Limit = float | FloatArray


_A = TypeVar("_A", bound="np.ndarray[Any, Any]")


def _broadcast(a: _A, shape: tuple[int, ...]) -> _A:
    """``np.broadcast_to`` without its cost (a few µs, the fixed cost of a short plan) when
    ``a`` already has ``shape``; callers only read the result."""
    return a if a.shape == shape else cast(_A, np.broadcast_to(a, shape))


def solve_min_time(
    distance: FloatArray,
    v0: FloatArray,
    v_final: FloatArray,
    max_speed: float,
    accel: float,
    decel: float,
) -> ProfileArrays:
    """Minimum-time profiles for arrays of distances and boundary speeds (all ``>= 0``)."""
    d = np.asarray(distance, dtype=np.float64)
    v0 = _broadcast(np.asarray(v0, dtype=np.float64), d.shape)
    vf = _broadcast(np.asarray(v_final, dtype=np.float64), d.shape)
    vmax, acc, dec = max_speed, accel, decel
    if not (v0.any() or vf.any()):
        return solve_rest_to_rest(d, vmax, acc, dec)

    moving = (d > EPS) | (v0 > EPS) | (vf > EPS)
    brake = (v0 > vf) & ((v0 * v0 - vf * vf) / (2.0 * dec) > d)
    short = (vf > v0) & ((vf * vf - v0 * v0) / (2.0 * acc) > d)
    regular = ~(brake | short)

    # Regular profiles: does the cruise at vmax fit (case I) or not (case II)?
    above = v0 > vmax
    a1_reg = np.where(above, -dec, acc)
    d1 = np.abs(vmax * vmax - v0 * v0) / (2.0 * np.abs(a1_reg))
    d3 = (vmax * vmax - vf * vf) / (2.0 * dec)
    case1 = above | (d1 + d3 < d)
    vp2 = np.sqrt(np.maximum((2.0 * acc * dec * d + dec * v0 * v0 + acc * vf * vf) / (acc + dec), 0.0))
    vp_reg = np.where(case1, vmax, vp2)
    a1_reg = np.where(case1, a1_reg, acc)
    t1_reg = np.abs(vp_reg - v0) / np.abs(a1_reg)
    t3_reg = np.maximum(vp_reg - vf, 0.0) / dec
    t2_reg = np.where(case1, np.maximum(d - (d1 + d3), 0.0) / vmax, 0.0)

    # Clamped to their bounds so that rounding (or v0² underflowing) never gives a negative time.
    v_brake = np.minimum(np.sqrt(np.maximum(v0 * v0 - 2.0 * dec * d, 0.0)), v0)
    v_short = np.maximum(np.sqrt(v0 * v0 + 2.0 * acc * d), v0)

    v_peak = np.where(brake, v0, np.where(short, v_short, vp_reg))
    v_end = np.where(brake, v_brake, np.where(short, v_short, vf))
    t1 = np.where(brake, 0.0, np.where(short, (v_short - v0) / acc, t1_reg))
    t2 = np.where(regular, t2_reg, 0.0)
    t3 = np.where(brake, (v0 - v_brake) / dec, np.where(short, 0.0, t3_reg))
    a1 = np.where(short, acc, np.where(brake, 0.0, a1_reg))
    zero = ~moving
    return ProfileArrays(
        distance=np.where(zero, 0.0, d),
        v0=v0.copy(),
        v_peak=np.where(zero, 0.0, v_peak),
        v_final=v_end,
        a1=np.where(zero, 0.0, a1),
        a3=np.where(zero, 0.0, -dec * np.ones_like(d)),
        t1=np.where(zero, 0.0, t1),
        t2=np.where(zero, 0.0, t2),
        t3=np.where(zero, 0.0, t3),
        final_speed_reached=regular | zero,
        moving=moving,
        braked=brake & moving,
    )


def solve_rest_to_rest(d: FloatArray, vmax: Limit, acc: Limit, dec: Limit) -> ProfileArrays:
    """:func:`solve_min_time` for v0 = v_final = 0 (same formulas, a fraction of the work).

    The limits may be columns (m, 1) for distances (m, k)."""
    moving = d > EPS
    d13 = vmax * vmax / (2.0 * acc) + vmax * vmax / (2.0 * dec)
    case1 = d13 < d
    v_peak = np.sqrt(2.0 * acc * dec * d / (acc + dec))
    np.copyto(v_peak, vmax, where=case1)
    v_peak *= moving
    # d − (d1 + d3) > 0 exactly where d1 + d3 < d, so t2 > 0 exactly in case I (+ 0.0: no −0).
    t2 = (d - d13) / vmax
    t2 *= case1
    t2 += 0.0
    zeros = np.zeros_like(d)
    return ProfileArrays(
        distance=d * moving,
        v0=zeros,
        v_peak=v_peak,
        v_final=zeros,
        a1=(moving * acc).astype(np.float64, copy=False),
        a3=(moving * -dec).astype(np.float64, copy=False),
        t1=v_peak / acc,
        t2=t2,
        t3=v_peak / dec,
        final_speed_reached=np.ones(d.shape, dtype=np.bool_),
        moving=moving,
        braked=np.zeros(d.shape, dtype=np.bool_),
    )


def stretch_rest_to_rest(
    profiles: ProfileArrays, duration: FloatArray, accel: Limit, decel: Limit
) -> ProfileArrays:
    """Slow rest-to-rest profiles to end exactly at ``duration`` by lowering the peak.

    Only the peak changes; accel and decel stay at their limits, so nothing overshoots. With
    A = (a⁺ + a⁻) / (2 a⁺ a⁻) the peak solves A·v² − T·v + d = 0 (smaller root).
    Profiles already at or above ``duration`` and profiles that do not move are returned as is.
    The limits may be columns (m, 1) for profiles (m, k); ``duration`` broadcasts to them.
    """
    shape = profiles.distance.shape
    T = _broadcast(np.asarray(duration, dtype=np.float64), shape)
    d_all = profiles.distance
    grow = profiles.moving & (d_all > 0.0) & (profiles.duration * (1.0 + 1e-12) + EPS < T)
    idx = np.flatnonzero(grow)
    if idx.shape[0] == 0:
        return profiles
    # Work on the profiles that change only (indexing the flat arrays, no where-chains).
    d, Tg = d_all.ravel()[idx], T.ravel()[idx]
    A = (accel + decel) / (2.0 * accel * decel)
    acc, dec = accel, decel
    if isinstance(A, np.ndarray):
        rows = idx // shape[-1]
        A, acc, dec = A.ravel()[rows], np.ravel(accel)[rows], np.ravel(decel)[rows]
    disc = np.maximum(Tg * Tg - 4.0 * A * d, 0.0)
    # Rationalised form of (T - sqrt(disc)) / 2A; stable when the root is small. d > 0 → v > 0.
    v = np.minimum(2.0 * d / (Tg + np.sqrt(disc)), profiles.v_peak.ravel()[idx])
    t1 = v / acc
    t3 = v / dec
    t2 = np.maximum(d / v - 0.5 * t1 - 0.5 * t3, 0.0)

    def put(base: FloatArray, values: FloatArray | float) -> FloatArray:
        out = base.copy()
        out.ravel()[idx] = values
        return out

    return ProfileArrays(
        distance=d_all,
        v0=profiles.v0,
        v_peak=put(profiles.v_peak, v),
        v_final=profiles.v_final,
        a1=put(profiles.a1, acc),
        a3=put(profiles.a3, -dec),
        t1=put(profiles.t1, t1),
        t2=put(profiles.t2, t2),
        t3=put(profiles.t3, t3),
        final_speed_reached=profiles.final_speed_reached,
        moving=profiles.moving,
        braked=profiles.braked,
    )


def evaluate(
    tau: FloatArray,
    distance: FloatArray,
    v0: FloatArray,
    v_peak: FloatArray,
    v_final: FloatArray,
    a1: FloatArray,
    a3: FloatArray,
    t1: FloatArray,
    t2: FloatArray,
    t3: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position, speed and acceleration at local times ``tau`` (arrays broadcast together).

    Before the start the profile is at 0 at rest; from the end on it continues at ``v_final``
    from exactly ``distance``, so a sample at the end time lands on ``distance`` exactly.
    """
    T = t1 + t2 + t3
    t12 = t1 + t2
    tc = np.clip(tau, 0.0, T)
    # Time spent in each phase so far; no branches, so no per-element mask selection.
    p1 = np.minimum(tc, t1)
    p3 = np.maximum(tc - t12, 0.0)
    p2 = tc - p1 - p3
    vel = v0 + a1 * p1 + a3 * p3
    pos = p1 * (v0 + 0.5 * a1 * p1) + v_peak * (p2 + p3) + (0.5 * a3) * p3 * p3
    # Right-continuous: at a phase boundary the acceleration is the one that starts there.
    acc = (tc < t1) * a1 + (tc >= t12) * a3  # the two conditions never hold together
    shape = np.broadcast(pos, vel, acc).shape
    if pos.shape != shape or vel.shape != shape or acc.shape != shape:
        pos, vel, acc = (np.broadcast_to(a, shape).copy() for a in (pos, vel, acc))
    after = _broadcast(tau >= T, shape)
    if after.any():
        pos[after] = np.broadcast_to(distance + v_final * (tau - T), shape)[after]
        vel[after] = np.broadcast_to(v_final, shape)[after]
        acc[after] = 0.0
    before = _broadcast(tau < 0.0, shape)
    if before.any():
        pos[before] = 0.0
        vel[before] = 0.0
        acc[before] = 0.0
    return pos, vel, acc


def time_grid(duration: float, dt: float) -> FloatArray:
    """``0, dt, 2dt, …`` below ``duration``, then ``duration`` itself (one sample if 0)."""
    n = math.floor(duration / dt * (1.0 + 1e-12))
    extra = 1 if duration - n * dt > 1e-9 * dt else 0
    t = np.arange(n + 1 + extra, dtype=np.float64)
    t *= dt
    t[-1] = duration if n + extra > 0 else 0.0
    return t
