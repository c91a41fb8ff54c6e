"""Motion plan from waypoints (paper Table II, eq. 3): WP → P(vx, vy, ω, Δt) → PWM.

Each segment between two waypoints is one linear profile along the straight line and one
angular profile of the heading (shortest way round). Both DOFs finish together: the faster
one is slowed by lowering its peak. In ``stop`` mode the robot rests at every waypoint. In
``blend`` mode the next segment starts as soon as both DOFs are inside their waypoint radius
(eq. 7, Table II step 3.5), i.e. when the last one begins to slow down; the rest of the
current segment's deceleration then overlaps the next segment's acceleration, so velocity is
carried through the waypoint and every segment's full displacement is still delivered.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt

from planner.errors import InvalidParameter
from planner.geometry import DriveGeometry, mix
from planner.params import MotionParams
from planner.profile import (
    ProfileArrays,
    ProfileCase,
    evaluate,
    solve_min_time,
    stretch_rest_to_rest,
    time_grid,
)
from planner.state import world_to_body
from planner.waypoints import Waypoint

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

MIN_DT_S = 1e-4
MAX_DT_S = 1.0
MAX_SAMPLES = 20_000_000


class WaypointMode(StrEnum):
    """``stop``: rest at every waypoint. ``blend``: take the next one inside the waypoint radius."""

    STOP = "stop"
    BLEND = "blend"


@dataclass(frozen=True, slots=True)
class DofSegment:
    """One DOF of one segment (SI: m, m/s or rad, rad/s). ``distance`` is unsigned."""

    case: ProfileCase
    t1_s: float
    t2_s: float
    t3_s: float
    peak: float
    distance: float
    waypoint_radius: float


@dataclass(frozen=True, slots=True)
class Segment:
    """Segment ``from_index`` → ``to_index``; ``start_s`` is its start time within the plan."""

    from_index: int
    to_index: int
    start_s: float
    duration_s: float
    linear: DofSegment
    angular: DofSegment


@dataclass(frozen=True, slots=True)
class SegmentTable:
    """Per-segment arrays: start time and duration (s) and both DOFs' profiles (SI)."""

    start_s: FloatArray
    duration_s: FloatArray
    linear: ProfileArrays
    angular: ProfileArrays


@dataclass(frozen=True, slots=True)
class Plan:
    """A sampled plan. Arrays have one element per sample (read-only).

    ``x, y`` (m) and ``theta`` (rad, unwrapped) are world pose; ``vx, vy`` (m/s) and ``wz``
    (rad/s) the body twist; ``vx_world, vy_world`` (m/s) and ``ax_world, ay_world`` (m/s²),
    ``alpha`` (rad/s²) world-frame rates; ``distance_m`` and ``angle_rad`` the linear and
    angular displacement travelled so far; ``duty`` (N, n) the motor duty in [-1, 1].
    """

    dt_s: float
    mode: WaypointMode
    duration_s: float
    waypoints: tuple[Waypoint, ...]
    params: MotionParams
    geometry: DriveGeometry
    table: SegmentTable
    t: FloatArray
    x: FloatArray
    y: FloatArray
    theta: FloatArray
    vx: FloatArray
    vy: FloatArray
    wz: FloatArray
    vx_world: FloatArray
    vy_world: FloatArray
    ax_world: FloatArray
    ay_world: FloatArray
    alpha: FloatArray
    distance_m: FloatArray
    angle_rad: FloatArray
    duty: FloatArray
    saturated: BoolArray
    segment_index: IntArray

    @property
    def segments(self) -> tuple[Segment, ...]:
        """The segment table as value objects (built on each call; cache it if reused)."""
        tab = self.table
        return tuple(
            Segment(k, k + 1, float(tab.start_s[k]), float(tab.duration_s[k]), lr, ar)
            for k, (lr, ar) in enumerate(zip(_dof_rows(tab.linear), _dof_rows(tab.angular), strict=True))
        )

    @property
    def sample_count(self) -> int:
        return int(self.t.shape[0])

    @property
    def max_abs_duty(self) -> float:
        return float(np.abs(self.duty).max()) if self.duty.size else 0.0


def _wrap(a: FloatArray) -> FloatArray:
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    # Keep +π (not -π) so a half turn goes counter-clockwise, matching heading_deg = 180.
    return np.where(np.isclose(w, -np.pi, rtol=0.0, atol=1e-15) & (a > 0), np.pi, w)


def _dof_rows(p: ProfileArrays) -> list[DofSegment]:
    wr = p.waypoint_radius()
    return [
        DofSegment(case, float(a), float(b), float(c), float(vp), float(d), float(r))
        for case, a, b, c, vp, d, r in zip(p.cases(), p.t1, p.t2, p.t3, p.v_peak, p.distance, wr, strict=True)
    ]


def plan_path(
    waypoints: Sequence[Waypoint],
    params: MotionParams,
    geometry: DriveGeometry,
    dt_s: float = 0.01,
    mode: WaypointMode = WaypointMode.STOP,
) -> Plan:
    """Plan ``waypoints`` under ``params`` and sample it every ``dt_s`` seconds (plus the end)."""
    if len(waypoints) < 2:
        raise InvalidParameter("waypoints", len(waypoints), "needs at least 2 waypoints")
    if not (isinstance(dt_s, int | float) and MIN_DT_S <= dt_s <= MAX_DT_S):
        raise InvalidParameter("dt_s", dt_s, f"must be within [{MIN_DT_S}, {MAX_DT_S}] s")
    mode = WaypointMode(mode)
    wp = np.array([[w.x_m, w.y_m, w.heading_rad] for w in waypoints], dtype=np.float64)
    dxy = np.diff(wp[:, :2], axis=0)
    length = np.hypot(dxy[:, 0], dxy[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(length[:, None] > 0.0, dxy / length[:, None], 0.0)
    dth = _wrap(np.diff(wp[:, 2]))
    turn_sign = np.sign(dth)
    heading = np.concatenate([[wp[0, 2]], wp[0, 2] + np.cumsum(dth)])
    zeros = np.zeros_like(length)

    lim, ang = params.linear, params.angular
    lin_p = solve_min_time(length, zeros, zeros, lim.max_speed, lim.accel, lim.decel)
    ang_p = solve_min_time(np.abs(dth), zeros, zeros, ang.max_speed, ang.accel, ang.decel)
    seg_t = np.maximum(lin_p.duration, ang_p.duration)
    lin_p = stretch_rest_to_rest(lin_p, seg_t, lim.accel, lim.decel)
    ang_p = stretch_rest_to_rest(ang_p, seg_t, ang.accel, ang.decel)

    if mode is WaypointMode.STOP:
        advance = seg_t
    else:
        lin_go = np.where(lin_p.moving, lin_p.t1 + lin_p.t2, 0.0)
        ang_go = np.where(ang_p.moving, ang_p.t1 + ang_p.t2, 0.0)
        advance = np.maximum(lin_go, ang_go)
    starts = np.concatenate([[0.0], np.cumsum(advance)[:-1]])
    ends = starts + seg_t
    total = float(ends.max())
    n_samples = int(total / dt_s) + 2
    if n_samples > MAX_SAMPLES:
        raise InvalidParameter("dt_s", dt_s, f"gives {n_samples} samples; at most {MAX_SAMPLES}")
    t = time_grid(total, float(dt_s))
    idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)

    cum_len = np.concatenate([[0.0], np.cumsum(length)])
    cum_ang = np.concatenate([[0.0], np.cumsum(np.abs(dth))])
    out = _Accum(t.shape[0])
    _add_segment(out, t, idx, starts, lin_p, ang_p, u, turn_sign, length, np.abs(dth), remaining=False)
    out.x += wp[idx, 0]
    out.y += wp[idx, 1]
    out.th += heading[idx]
    out.dist += cum_len[idx]
    out.ang += cum_ang[idx]
    back = 1
    while mode is WaypointMode.BLEND:
        prev = idx - back
        live = (prev >= 0) & (t < ends[np.maximum(prev, 0)])
        if not live.any():
            break
        sel = np.nonzero(live)[0]
        part = _Accum(sel.shape[0])
        _add_segment(
            part, t[sel], prev[sel], starts, lin_p, ang_p, u, turn_sign, length, np.abs(dth), remaining=True
        )
        out.add_at(sel, part)
        back += 1

    vx_b, vy_b = world_to_body(out.vx, out.vy, out.th)
    mixed = mix(geometry, vx_b, vy_b, out.w)
    table = SegmentTable(start_s=starts, duration_s=seg_t, linear=lin_p, angular=ang_p)
    arrays: dict[str, Any] = {
        "t": t,
        "x": out.x,
        "y": out.y,
        "theta": out.th,
        "vx": vx_b,
        "vy": vy_b,
        "wz": out.w,
        "vx_world": out.vx,
        "vy_world": out.vy,
        "ax_world": out.ax,
        "ay_world": out.ay,
        "alpha": out.al,
        "distance_m": out.dist,
        "angle_rad": out.ang,
        "duty": mixed.duty,
        "saturated": mixed.saturated,
        "segment_index": idx.astype(np.int64),
    }
    for a in arrays.values():
        a.setflags(write=False)
    return Plan(
        dt_s=float(dt_s),
        mode=mode,
        duration_s=total,
        waypoints=tuple(waypoints),
        params=params,
        geometry=geometry,
        table=table,
        **arrays,
    )


class _Accum:
    """Mutable per-sample sums used while building a plan."""

    def __init__(self, n: int) -> None:
        z = np.zeros
        self.x, self.y, self.th = z(n), z(n), z(n)
        self.vx, self.vy, self.w = z(n), z(n), z(n)
        self.ax, self.ay, self.al = z(n), z(n), z(n)
        self.dist, self.ang = z(n), z(n)

    def add_at(self, sel: IntArray, other: _Accum) -> None:
        for name in ("x", "y", "th", "vx", "vy", "w", "ax", "ay", "al", "dist", "ang"):
            getattr(self, name)[sel] += getattr(other, name)


def _add_segment(
    out: _Accum,
    t: FloatArray,
    k: IntArray,
    starts: FloatArray,
    lin: ProfileArrays,
    ang: ProfileArrays,
    u: FloatArray,
    turn: FloatArray,
    length: FloatArray,
    angle: FloatArray,
    *,
    remaining: bool,
) -> None:
    """Add segment ``k[i]``'s motion at time ``t[i]``. With ``remaining`` add only the part
    still to come (negative), for segments the base waypoint already counts as finished."""
    tau = t - starts[k]
    s, v, a = _eval(lin, k, tau)
    r, w, al = _eval(ang, k, tau)
    if remaining:
        s = s - length[k]
        r = r - angle[k]
    ux, uy = u[k, 0], u[k, 1]
    out.x += ux * s
    out.y += uy * s
    out.vx += ux * v
    out.vy += uy * v
    out.ax += ux * a
    out.ay += uy * a
    out.dist += s
    sg = turn[k]
    out.th += sg * r
    out.w += sg * w
    out.al += sg * al
    out.ang += r


def _eval(p: ProfileArrays, k: IntArray, tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    return evaluate(
        tau,
        p.distance[k],
        p.v0[k],
        p.v_peak[k],
        p.v_final[k],
        p.a1[k],
        p.a3[k],
        p.t1[k],
        p.t2[k],
        p.t3[k],
    )
