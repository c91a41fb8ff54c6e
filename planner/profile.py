"""Closed-form motion profile of one DOF with separate acceleration and deceleration (paper §V-D).

A profile moves a non-negative distance ``d`` in the direction of travel, starting at speed
``v0 >= 0`` and ending at ``v_final >= 0``. It has three phases (Fig. 5/6):

* phase 1, length ``t1``: speed changes from ``v0`` to the peak at ``a1`` (``+accel`` when
  speeding up, ``-decel`` if ``v0`` is above the limit);
* phase 2, length ``t2``: cruise at the peak;
* phase 3, length ``t3``: slow down from the peak to ``v_final`` at ``-decel``.

Case I is the trapezoid (``t2 > 0``, eq. 4 with a cruise); case II the triangle (``t2 = 0``, the
peak stays below ``max_speed``). ``docs/planner.md`` derives the formulas. The solver is
vectorised: every function takes numpy arrays, one element per profile, so a 1000-segment path
is solved in one pass. Units are whatever the limits use (m or rad), always SI.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from planner.errors import InfeasibleProfile, InvalidParameter
from planner.params import DofLimits, require_finite

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: Distances and speeds below this are treated as zero (1 nm, 1 nm/s; or nrad).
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

    @property
    def duration(self) -> FloatArray:
        return self.t1 + self.t2 + self.t3

    @property
    def braked(self) -> BoolArray:
        """True where v0 was too high to slow to the requested final speed within distance."""
        return (~self.final_speed_reached) & (self.v0 > self.v_final)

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
    v0 = np.broadcast_to(np.asarray(v0, dtype=np.float64), d.shape)
    vf = np.broadcast_to(np.asarray(v_final, dtype=np.float64), d.shape)
    vmax, acc, dec = max_speed, accel, decel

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
    t2_reg = np.where(case1, np.maximum(d - d1 - d3, 0.0) / vmax, 0.0)

    v_brake = np.sqrt(np.maximum(v0 * v0 - 2.0 * dec * d, 0.0))
    v_short = np.sqrt(v0 * v0 + 2.0 * acc * d)

    v_peak = np.select([brake, short], [v0, v_short], vp_reg)
    v_end = np.select([brake, short], [v_brake, v_short], vf)
    t1 = np.select([brake, short], [np.zeros_like(d), (v_short - v0) / acc], t1_reg)
    t2 = np.where(regular, t2_reg, 0.0)
    t3 = np.select([brake, short], [(v0 - v_brake) / dec, np.zeros_like(d)], t3_reg)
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
    )


def stretch_rest_to_rest(
    profiles: ProfileArrays, duration: FloatArray, accel: float, decel: float
) -> ProfileArrays:
    """Slow rest-to-rest profiles to end exactly at ``duration`` by lowering the peak.

    Only the peak changes; accel and decel stay at their limits, so nothing overshoots. With
    A = (a⁺ + a⁻) / (2 a⁺ a⁻) the peak solves A·v² − T·v + d = 0 (smaller root).
    Profiles already at or above ``duration`` and profiles that do not move are returned as is.
    """
    T = np.asarray(duration, dtype=np.float64)
    d = profiles.distance
    grow = profiles.moving & (profiles.duration * (1.0 + 1e-12) + EPS < T)
    A = (accel + decel) / (2.0 * accel * decel)
    disc = np.maximum(T * T - 4.0 * A * d, 0.0)
    # Rationalised form of (T - sqrt(disc)) / 2A; stable when the root is small.
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(grow, 2.0 * d / (T + np.sqrt(disc)), profiles.v_peak)
    v = np.where(grow, np.minimum(v, profiles.v_peak), v)
    t1 = np.where(grow, v / accel, profiles.t1)
    t3 = np.where(grow, v / decel, profiles.t3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t2 = np.where(grow, np.maximum(d / np.where(grow, v, 1.0) - 0.5 * t1 - 0.5 * t3, 0.0), profiles.t2)
    return ProfileArrays(
        distance=d,
        v0=profiles.v0,
        v_peak=v,
        v_final=profiles.v_final,
        a1=np.where(grow, accel, profiles.a1),
        a3=np.where(grow, -decel, profiles.a3),
        t1=t1,
        t2=t2,
        t3=t3,
        final_speed_reached=profiles.final_speed_reached,
        moving=profiles.moving,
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

    Before the start the profile is at 0 at rest; after the end it continues at ``v_final``.
    Phase 3 is evaluated backwards from the end so the last sample lands on ``distance`` exactly.
    """
    T = t1 + t2 + t3
    tc = np.clip(tau, 0.0, T)
    in1 = tc < t1
    in3 = tc > t1 + t2
    s1 = v0 * t1 + 0.5 * a1 * t1 * t1
    tp1 = tc
    tp2 = tc - t1
    rem = T - tc
    pos = np.where(
        in1,
        v0 * tp1 + 0.5 * a1 * tp1 * tp1,
        np.where(in3, distance - (v_final * rem - 0.5 * a3 * rem * rem), s1 + v_peak * tp2),
    )
    vel = np.where(in1, v0 + a1 * tp1, np.where(in3, v_final - a3 * rem, v_peak))
    acc = np.where(in1, a1, np.where(in3, a3, 0.0))
    after = tau >= T
    before = tau < 0.0
    pos = np.where(after, distance + v_final * (tau - T), np.where(before, 0.0, pos))
    vel = np.where(after, v_final, np.where(before, 0.0, vel))
    acc = np.where(after | before, 0.0, acc)
    return pos, vel, acc


@dataclass(frozen=True, slots=True)
class Profile:
    """One DOF's profile (SI). ``distance`` is along the direction of travel."""

    case: ProfileCase
    distance: float
    v0: float
    v_peak: float
    v_final: float
    a1: float
    a3: float
    t1: float
    t2: float
    t3: float
    final_speed_reached: bool

    @property
    def duration(self) -> float:
        return self.t1 + self.t2 + self.t3

    @property
    def braked(self) -> bool:
        """True when v0 was too high to slow to the requested final speed within the distance."""
        return self.case is ProfileCase.BRAKE

    @property
    def waypoint_radius(self) -> float:
        """Eq. 7: WR = |0.5 · a⁻ · t3²|."""
        return abs(0.5 * self.a3 * self.t3 * self.t3)


@dataclass(frozen=True, slots=True)
class ProfileSamples:
    """Samples of a profile: time (s), position, speed and acceleration (SI)."""

    t: FloatArray
    position: FloatArray
    velocity: FloatArray
    acceleration: FloatArray


def plan_profile(
    distance: float,
    limits: DofLimits,
    v0: float = 0.0,
    v_final: float = 0.0,
    duration: float | None = None,
) -> Profile:
    """Minimum-time profile, or, with ``duration``, the one that takes exactly that long.

    Raises InvalidParameter for negative or non-finite inputs or ``v_final > max_speed``;
    InfeasibleProfile if ``duration`` is below the minimum or cannot be met without slowing
    below a non-zero boundary speed.
    """
    d = _non_negative("distance", distance)
    s0 = _non_negative("v0", v0)
    sf = _non_negative("v_final", v_final)
    if sf > limits.max_speed:
        raise InvalidParameter("v_final", v_final, f"must be <= max_speed ({limits.max_speed})")
    pa = solve_min_time(
        np.array([d]), np.array([s0]), np.array([sf]), limits.max_speed, limits.accel, limits.decel
    )
    if duration is not None:
        T = _non_negative("duration", duration)
        t_min = float(pa.duration[0])
        if t_min * (1.0 - 1e-12) - EPS > T:
            raise InfeasibleProfile(f"duration = {T!r} s: below the minimum {t_min:.6g} s")
        if s0 > EPS or sf > EPS:
            pa = _stretch_general(pa, T, limits)
        else:
            pa = stretch_rest_to_rest(pa, np.array([T]), limits.accel, limits.decel)
    return Profile(
        case=pa.cases()[0],
        distance=float(pa.distance[0]),
        v0=float(pa.v0[0]),
        v_peak=float(pa.v_peak[0]),
        v_final=float(pa.v_final[0]),
        a1=float(pa.a1[0]),
        a3=float(pa.a3[0]),
        t1=float(pa.t1[0]),
        t2=float(pa.t2[0]),
        t3=float(pa.t3[0]),
        final_speed_reached=bool(pa.final_speed_reached[0]),
    )


def _stretch_general(pa: ProfileArrays, T: float, limits: DofLimits) -> ProfileArrays:
    """Stretch with non-zero boundary speeds: accelerate to v, cruise, slow to v_final."""
    if float(pa.duration[0]) * (1.0 + 1e-12) + EPS >= T:
        return pa
    acc, dec = limits.accel, limits.decel
    d, s0, sf = float(pa.distance[0]), float(pa.v0[0]), float(pa.v_final[0])
    A = (acc + dec) / (2.0 * acc * dec)
    B = s0 / acc + sf / dec + T
    C = d + s0 * s0 / (2.0 * acc) + sf * sf / (2.0 * dec)
    disc = B * B - 4.0 * A * C
    v = 2.0 * C / (B + np.sqrt(max(disc, 0.0)))
    if disc < 0.0 or v < max(s0, sf) - 1e-12:
        raise InfeasibleProfile(
            f"duration = {T!r} s: cannot stretch without slowing below the boundary speeds"
        )
    t1, t3 = (v - s0) / acc, (v - sf) / dec
    t2 = max(T - t1 - t3, 0.0)
    one = np.ones(1)
    return ProfileArrays(
        distance=pa.distance,
        v0=pa.v0,
        v_peak=v * one,
        v_final=pa.v_final,
        a1=acc * one,
        a3=-dec * one,
        t1=t1 * one,
        t2=t2 * one,
        t3=t3 * one,
        final_speed_reached=pa.final_speed_reached,
        moving=pa.moving,
    )


def sample_profile(profile: Profile, dt: float) -> ProfileSamples:
    """Sample at ``0, dt, 2dt, …`` plus the exact end time, so the last sample is on target."""
    step = _non_negative("dt", dt)
    if step <= 0.0:
        raise InvalidParameter("dt", dt, "must be > 0")
    T = profile.duration
    t = time_grid(T, step)
    c = [
        np.float64(x)
        for x in (
            profile.distance,
            profile.v0,
            profile.v_peak,
            profile.v_final,
            profile.a1,
            profile.a3,
            profile.t1,
            profile.t2,
            profile.t3,
        )
    ]
    pos, vel, acc = evaluate(t, *c)  # type: ignore[arg-type]
    return ProfileSamples(t=t, position=pos, velocity=vel, acceleration=acc)


def time_grid(duration: float, dt: float) -> FloatArray:
    """``0, dt, 2dt, …`` below ``duration``, then ``duration`` itself (one sample if 0)."""
    n = int(np.floor(duration / dt * (1.0 + 1e-12)))
    t = np.arange(n + 1, dtype=np.float64) * dt
    if duration - t[-1] > 1e-9 * dt:
        t = np.append(t, duration)
    else:
        t[-1] = duration if n > 0 else 0.0
    return t


def _non_negative(field: str, value: float) -> float:
    v = require_finite(field, value)
    if v < 0.0:
        raise InvalidParameter(field, value, "must be >= 0")
    return v
