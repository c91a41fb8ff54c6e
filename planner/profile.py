"""Closed-form motion profile of one DOF with separate acceleration and deceleration (paper §V-D).

A profile moves a non-negative distance ``d`` in the direction of travel, starting at speed
``v0 >= 0`` and ending at ``v_final >= 0``. It has three phases (Fig. 5/6):

* phase 1, length ``t1``: speed changes from ``v0`` to the peak at ``a1`` (``+accel`` when
  speeding up, ``-decel`` if ``v0`` is above the limit or a stretched profile must slow first);
* phase 2, length ``t2``: cruise at the peak;
* phase 3, length ``t3``: slow down from the peak to ``v_final`` at ``a3 = -decel`` (``+accel``
  only when a stretched profile cruises below ``v_final``).

Case I is the trapezoid (``t2 > 0``, eq. 4 with a cruise); case II the triangle (``t2 = 0``, the
peak stays below ``max_speed``); ``brake`` when v0 is too high to reach ``v_final`` within ``d``
(it then brakes all the way and arrives faster, reported and never hidden). This module is the
scalar API; the vectorised solver the planner uses is :mod:`omniball.planner.profile_solver` (its names
are re-exported here). ``docs/planner.md`` derives the formulas. Units are SI (m or rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.planner.errors import InfeasibleProfile, InvalidParameter
from omniball.planner.params import DofLimits, require_finite
from omniball.planner.profile_solver import (
    EPS,
    ProfileArrays,
    ProfileCase,
    evaluate,
    solve_min_time,
    solve_rest_to_rest,
    stretch_rest_to_rest,
    time_grid,
)

__all__ = [
    "EPS",
    "MAX_PROFILE_SAMPLES",
    "Profile",
    "ProfileArrays",
    "ProfileCase",
    "ProfileSamples",
    "evaluate",
    "plan_profile",
    "sample_profile",
    "solve_min_time",
    "solve_rest_to_rest",
    "stretch_rest_to_rest",
    "time_grid",
]

FloatArray = npt.NDArray[np.float64]

#: sample_profile refuses to produce more samples than this.
MAX_PROFILE_SAMPLES = 20_000_000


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
    t1_s: float
    t2_s: float
    t3_s: float
    final_speed_reached: bool

    @property
    def duration_s(self) -> float:
        return self.t1_s + self.t2_s + self.t3_s

    @property
    def braked(self) -> bool:
        """True when v0 was too high to slow to the requested final speed within the distance."""
        return self.case is ProfileCase.BRAKE

    @property
    def waypoint_radius(self) -> float:
        """Eq. 7: WR = |0.5 · a⁻ · t3²|."""
        return abs(0.5 * self.a3 * self.t3_s * self.t3_s)


@dataclass(frozen=True, slots=True)
class ProfileSamples:
    """Samples of a profile: time (s), position, speed and acceleration (SI)."""

    t_s: FloatArray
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

    ``v0`` may exceed ``max_speed`` (the profile then slows to it first). Raises
    InvalidParameter for negative or non-finite inputs or ``v_final > max_speed``;
    InfeasibleProfile if ``duration`` is below the minimum, if v0 cannot reach v_final within
    ``distance`` at all, or if the duration is so long that the robot would have to reverse.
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
        if not bool(pa.moving[0]):
            # Nothing to move: the DOF waits at rest for the whole duration.
            pa = _with_wait(pa, T)
        elif s0 > EPS or sf > EPS:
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
        t1_s=float(pa.t1[0]),
        t2_s=float(pa.t2[0]),
        t3_s=float(pa.t3[0]),
        final_speed_reached=bool(pa.final_speed_reached[0]),
    )


def _with_wait(pa: ProfileArrays, T: float) -> ProfileArrays:
    return ProfileArrays(
        distance=pa.distance,
        v0=pa.v0,
        v_peak=pa.v_peak,
        v_final=pa.v_final,
        a1=pa.a1,
        a3=pa.a3,
        t1=pa.t1,
        t2=np.full(1, T),
        t3=pa.t3,
        final_speed_reached=pa.final_speed_reached,
        moving=pa.moving,
        braked=pa.braked,
    )


def _stretch_general(pa: ProfileArrays, T: float, limits: DofLimits) -> ProfileArrays:
    """Stretch a profile with non-zero boundary speeds to last exactly ``T``.

    The shape is: change speed from v0 to a cruise speed v (speeding up at accel or slowing at
    decel), cruise, change from v to v_final. With ``t1(v)``, ``t3(v)`` those ramp times, the
    distance covered in ``T`` is ``D(v) = (v0+v)·t1/2 + (v+vf)·t3/2 + v·(T − t1 − t3)``, and
    ``dD/dv = T − t1 − t3 = t2 ≥ 0``: D is monotone on the feasible speeds, so bisection finds
    the unique v. Raises InfeasibleProfile if even the slowest feasible cruise covers more
    than ``distance`` (the robot would have to reverse) or v0 cannot reach v_final at all.
    """
    if float(pa.duration[0]) * (1.0 + 1e-12) + EPS >= T:
        return pa
    if not bool(pa.final_speed_reached[0]):
        raise InfeasibleProfile(
            f"duration = {T!r} s: v0 cannot reach v_final within the distance, so no slower profile"
        )
    acc, dec, vmax = limits.accel, limits.decel, limits.max_speed
    d, s0, sf = float(pa.distance[0]), float(pa.v0[0]), float(pa.v_final[0])

    def ramp(v_from: float, v_to: float) -> tuple[float, float]:
        if v_to >= v_from:
            return (v_to - v_from) / acc, acc
        return (v_from - v_to) / dec, -dec

    def covered(v: float) -> float:
        t1, t3 = ramp(s0, v)[0], ramp(v, sf)[0]
        return 0.5 * (s0 + v) * t1 + 0.5 * (v + sf) * t3 + v * (T - t1 - t3)

    # Feasible cruise speeds: 0 <= v <= vmax with t1(v) + t3(v) <= T (convex, piecewise linear).
    v_hi = min(vmax, (T + s0 / acc + sf / dec) / (1.0 / acc + 1.0 / dec))
    v_lo = max(0.0, (s0 / dec + sf / acc - T) / (1.0 / dec + 1.0 / acc))
    tol = 1e-12 * (1.0 + d)
    if v_lo > v_hi or covered(v_lo) > d + tol:
        raise InfeasibleProfile(
            f"duration = {T!r} s: too long to cover {d!r} from v0 = {s0!r} to v_final = {sf!r} "
            "without reversing"
        )
    if covered(v_hi) <= d:
        v = v_hi
    else:
        lo, hi = v_lo, v_hi
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid <= lo or mid >= hi:
                break
            if covered(mid) < d:
                lo = mid
            else:
                hi = mid
        v = lo if abs(covered(lo) - d) <= abs(covered(hi) - d) else hi
    t1, a1 = ramp(s0, v)
    t3, a3_up = ramp(v, sf)
    t2 = max(T - t1 - t3, 0.0)
    one = np.ones(1)
    return ProfileArrays(
        distance=pa.distance,
        v0=pa.v0,
        v_peak=v * one,
        v_final=pa.v_final,
        a1=a1 * one,
        # Phase 3 ends at v_final; it speeds up (+accel) only when the cruise is below v_final.
        a3=-dec * one if a3_up < 0.0 else acc * one,
        t1=t1 * one,
        t2=t2 * one,
        t3=t3 * one,
        final_speed_reached=pa.final_speed_reached,
        moving=pa.moving,
        braked=pa.braked,
    )


def sample_profile(profile: Profile, dt: float) -> ProfileSamples:
    """Sample at ``0, dt, 2dt, …`` plus the exact end time, so the last sample is on target."""
    step = _non_negative("dt", dt)
    if step <= 0.0:
        raise InvalidParameter("dt", dt, "must be > 0")
    T = profile.duration_s
    if not np.isfinite(T) or T / step > MAX_PROFILE_SAMPLES:
        raise InvalidParameter(
            "dt", dt, f"the profile lasts {T:.6g} s: more than {MAX_PROFILE_SAMPLES} samples"
        )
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
            profile.t1_s,
            profile.t2_s,
            profile.t3_s,
        )
    ]
    pos, vel, acc = evaluate(t, *c)  # type: ignore[arg-type]
    return ProfileSamples(t_s=t, position=pos, velocity=vel, acceleration=acc)


def _non_negative(field: str, value: float) -> float:
    v = require_finite(field, value)
    if v < 0.0:
        raise InvalidParameter(field, value, "must be >= 0")
    return v
