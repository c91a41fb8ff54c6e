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

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import DriveGeometry, MixTable
from omniball.planner.params import MotionParams
from omniball.planner.profile import (
    ProfileArrays,
    ProfileCase,
    solve_rest_to_rest,
    stretch_rest_to_rest,
    time_grid,
)
from omniball.planner.sampler import PathSegments, Samples, piece_table, sample
from omniball.planner.single_move import single_move_of
from omniball.planner.waypoints import Waypoint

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
    #: True where segment k blends into k + 1 (blend mode and the corner is within the limits).
    blended: BoolArray


@dataclass(frozen=True, slots=True)
class Plan:
    """A sampled plan: what was planned (waypoints, limits, geometry, segment table) and its
    ``samples`` (read-only arrays, one element per sample; see :class:`Samples`)."""

    dt_s: float
    mode: WaypointMode
    duration_s: float
    waypoints: tuple[Waypoint, ...]
    params: MotionParams
    geometry: DriveGeometry
    table: SegmentTable
    samples: Samples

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
        return int(self.samples.t_s.shape[0])

    @property
    def max_abs_duty(self) -> float:
        duty = self.samples.duty
        return float(np.abs(duty).max()) if duty.size else 0.0


def _wrap(a: FloatArray) -> FloatArray:
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    # Keep +π (not -π) so a half turn goes counter-clockwise, matching heading_deg = 180.
    w[(np.abs(w + np.pi) <= 1e-15) & (a > 0)] = np.pi
    return w


def _dof_rows(p: ProfileArrays) -> list[DofSegment]:
    wr = p.waypoint_radius()
    return [
        DofSegment(case, float(a), float(b), float(c), float(vp), float(d), float(r))
        for case, a, b, c, vp, d, r in zip(p.cases(), p.t1, p.t2, p.t3, p.v_peak, p.distance, wr, strict=True)
    ]


_WAYPOINT_FIELDS = ("x_m", "y_m", "heading_rad")


def _waypoint_array(waypoints: Sequence[Waypoint]) -> FloatArray:
    if len(waypoints) < 2:
        raise InvalidParameter("waypoints", len(waypoints), "needs at least 2 waypoints")
    try:
        wp = np.array([(w.x_m, w.y_m, w.heading_rad) for w in waypoints], dtype=np.float64)
    except (AttributeError, TypeError, ValueError):
        raise InvalidParameter("waypoints", type(waypoints).__name__, "must hold Waypoint values") from None
    bad = ~np.isfinite(wp)
    if bad.any():
        i, j = (int(v) for v in np.argwhere(bad)[0])
        raise InvalidParameter(f"waypoints[{i}].{_WAYPOINT_FIELDS[j]}", float(wp[i, j]), "must be finite")
    return wp


def _two_waypoints(waypoints: Sequence[Waypoint]) -> tuple[float, float, float, float, float, float] | None:
    """The six floats of exactly two waypoints holding finite floats, else None (then
    :func:`_waypoint_array` converts, or names what is wrong)."""
    if len(waypoints) != 2:
        return None
    a, b = waypoints
    try:
        v = (a.x_m, a.y_m, a.heading_rad, b.x_m, b.y_m, b.heading_rad)
    except AttributeError:
        return None
    for x in v:
        if type(x) is not float or not math.isfinite(x):
            # ints, numpy scalars, non-finite or non-numbers: the general conversion decides.
            return _as_floats(_waypoint_array(waypoints))
    return v


def _as_floats(wp: FloatArray) -> tuple[float, float, float, float, float, float]:
    (x0, y0, h0), (x1, y1, h1) = wp.tolist()
    return x0, y0, h0, x1, y1, h1


#: ``SegmentTable.blended`` of a single move (read-only, shared).
_NO_BLEND = np.zeros(1, dtype=np.bool_)
_NO_BLEND.setflags(write=False)
_NO_ARRAY = np.empty((0, 3))


@functools.lru_cache(maxsize=64)
def _limit_columns(params: MotionParams) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Max speed, accel and decel as columns (2, 1): row 0 linear, row 1 angular."""
    lim, ang = params.linear, params.angular
    cols = np.array([[lim.max_speed, ang.max_speed], [lim.accel, ang.accel], [lim.decel, ang.decel]])
    cols.setflags(write=False)
    return cols[0][:, None], cols[1][:, None], cols[2][:, None]


def _check_dt(dt_s: object) -> float:
    if isinstance(dt_s, bool) or not isinstance(dt_s, int | float) or not MIN_DT_S <= dt_s <= MAX_DT_S:
        raise InvalidParameter("dt_s", dt_s, f"must be a number within [{MIN_DT_S}, {MAX_DT_S}] s")
    return float(dt_s)


def _check_mode(mode: object) -> WaypointMode:
    try:
        return WaypointMode(mode if isinstance(mode, str) else repr(mode))
    except ValueError:
        raise InvalidParameter("mode", mode, f"must be one of {[m.value for m in WaypointMode]}") from None


def build_segments(
    wp: FloatArray, params: MotionParams, mode: WaypointMode, stop_at: BoolArray | None = None
) -> PathSegments:
    """Profiles, time sync and start times of every segment of the waypoints ``wp`` (K+1, 3).

    In blend mode ``stop_at[k]`` (one per segment) makes the robot stop at the end of segment
    ``k`` instead of blending into segment ``k + 1``.
    """
    step = wp[1:] - wp[:-1]
    # Row 0 the linear DOF (length, m), row 1 the angular one (|Δθ|, rad): one solve for both.
    dist = np.empty((2, step.shape[0]))
    length = dist[0]
    np.hypot(step[:, 0], step[:, 1], out=length)
    u = np.zeros((step.shape[0], 2))
    np.divide(step[:, :2], length[:, None], out=u, where=length[:, None] > 0.0)
    dth = _wrap(step[:, 2])
    angle = dist[1]
    np.abs(dth, out=angle)
    heading = np.empty(wp.shape[0])
    heading[0] = wp[0, 2]
    np.cumsum(dth, out=heading[1:])
    heading[1:] += wp[0, 2]

    vmax, acc, dec = _limit_columns(params)
    both = solve_rest_to_rest(dist, vmax, acc, dec)
    # Time sync: the slower DOF sets the segment time, the faster one is stretched to it.
    seg_t = np.maximum(both.t1[0] + both.t2[0] + both.t3[0], both.t1[1] + both.t2[1] + both.t3[1])
    both = stretch_rest_to_rest(both, seg_t, acc, dec)
    lin_p, ang_p = both.row(0), both.row(1)

    if mode is WaypointMode.STOP:
        advance = seg_t
    else:
        # Eq. 7 / Table II step 3.5: take the next waypoint once every DOF is inside its
        # waypoint radius, i.e. when the last DOF begins to slow down.
        lin_go = np.where(lin_p.moving, lin_p.t1 + lin_p.t2, 0.0)
        ang_go = np.where(ang_p.moving, ang_p.t1 + ang_p.t2, 0.0)
        advance = np.maximum(lin_go, ang_go)
        if stop_at is not None:
            advance = np.where(stop_at, seg_t, advance)
    starts = np.empty(advance.shape[0])
    starts[0] = 0.0
    np.cumsum(advance[:-1], out=starts[1:])
    wp_unwrapped = wp.copy()
    wp_unwrapped[:, 2] = heading
    cum = np.zeros((2, wp.shape[0]))
    np.cumsum(dist, axis=1, out=cum[:, 1:])
    return PathSegments(
        wp=wp_unwrapped,
        u=u,
        turn=np.sign(dth),
        length=length,
        angle=angle,
        cum_len=cum[0],
        cum_ang=cum[1],
        starts=starts,
        ends=starts + seg_t,
        durations=seg_t,
        lin=lin_p,
        ang=ang_p,
        blend=mode is WaypointMode.BLEND,
    )


def plan_path(
    waypoints: Sequence[Waypoint],
    params: MotionParams,
    geometry: DriveGeometry,
    dt_s: float = 0.01,
    mode: WaypointMode = WaypointMode.STOP,
    *,
    max_duration_s: float = math.inf,
    max_samples: int = MAX_SAMPLES,
) -> Plan:
    """Plan ``waypoints`` under ``params`` and sample it every ``dt_s`` seconds (plus the end).

    Raises InvalidParameter (naming the field) for fewer than 2 waypoints, a non-finite
    waypoint value, ``dt_s`` outside [MIN_DT_S, MAX_DT_S], an unknown mode, a plan longer
    than ``max_duration_s`` (field ``duration_s``) or one that would need more than
    ``max_samples`` (at most MAX_SAMPLES) samples (field ``dt_s``). Both are refused from the
    segment profiles' closed-form durations, before any sample array is allocated.
    """
    two = _two_waypoints(waypoints)
    wp = _waypoint_array(waypoints) if two is None else _NO_ARRAY
    dt = _check_dt(dt_s)
    mode = _check_mode(mode)
    pieces: tuple[FloatArray, FloatArray] | None = None
    with np.errstate(over="ignore"):
        # Absurdly small limits overflow durations to inf: refused just below, not warned.
        if two is not None:
            # One move: plain floats, no blending (no corner), no fixed numpy cost.
            path, *one = single_move_of(*two, params)
            pieces = (one[0], one[1])
            total = float(path.ends[0])
            blended = _NO_BLEND
        else:
            path = build_segments(wp, params, mode)
            blended = np.zeros(path.starts.shape[0], dtype=np.bool_)
            if mode is WaypointMode.BLEND and path.starts.shape[0] > 1 and math.isfinite(path.total):
                path, blended, pieces = _safe_blend(wp, params, path)
            total = path.total
    if math.isfinite(total) and total > max_duration_s:
        raise InvalidParameter(
            "duration_s", total, f"the plan lasts {total:.6g} s, longer than {max_duration_s:g} s (the cap)"
        )
    cap = min(max_samples, MAX_SAMPLES)
    if not math.isfinite(total) or total / dt + 2.0 > cap:
        raise InvalidParameter(
            "dt_s", dt_s, f"the plan lasts {total:.6g} s, which needs more than {cap} samples"
        )
    t = time_grid(total, dt)
    smp = sample(path, t, MixTable.of(geometry), pieces)
    table = SegmentTable(
        start_s=path.starts, duration_s=path.durations, linear=path.lin, angular=path.ang, blended=blended
    )
    return Plan(
        dt_s=dt,
        mode=mode,
        duration_s=total,
        waypoints=tuple(waypoints),
        params=params,
        geometry=geometry,
        table=table,
        samples=smp,
    )


_MAX_BLEND_PASSES = 8


def _safe_blend(
    wp: FloatArray, params: MotionParams, path: PathSegments
) -> tuple[PathSegments, BoolArray, tuple[FloatArray, FloatArray] | None]:
    """Blend only at corners where the overlapping motion stays within every limit.

    Overlapping segments add their velocities and accelerations; at a sharp corner the sum of
    one segment's deceleration and the next one's acceleration exceeds the limits (1.15 m/s²
    at 90° with the paper's values, 1.6 m/s² on a reversal). Such corners become stops, and
    the check repeats until the whole plan is within the limits (a plan with every corner
    stopped is the stop-mode plan, which always is). Returns the path, which segments blend,
    and the path's piece table if the last check computed it.
    """
    k = path.starts.shape[0]
    stop_at = np.zeros(k, dtype=np.bool_)
    stop_at[-1] = True
    for _ in range(_MAX_BLEND_PASSES):
        pieces = piece_table(path)
        bad = _corner_violations(path, params, pieces)
        if not bad.any():
            return path, ~stop_at, pieces
        stop_at |= bad
        path = build_segments(wp, params, WaypointMode.BLEND, stop_at)
    stop_at[:] = True
    return build_segments(wp, params, WaypointMode.BLEND, stop_at), ~stop_at, None


def _corner_violations(
    path: PathSegments, params: MotionParams, pieces: tuple[FloatArray, FloatArray]
) -> BoolArray:
    """Per segment k: does the overlap of k with k + 1 contain a sample beyond a limit?
    ``pieces`` is the path's :func:`piece_table`."""
    bp, st = pieces
    tol = 1e-9
    lin, ang = params.linear, params.angular

    def over_accel(
        a_mid: FloatArray, p0: FloatArray, p1: FloatArray, accel: float, decel: float
    ) -> BoolArray:
        # Accelerations are constant between breakpoints; the power a·v is linear there, so
        # its sign at both ends tells speeding up (≤ accel), slowing down (≤ decel) or both.
        limit = np.where(
            (p0 > 0) & (p1 > 0), accel, np.where((p0 <= 0) & (p1 <= 0), decel, min(accel, decel))
        )
        bad: BoolArray = a_mid > limit * (1.0 + tol) + tol
        return bad

    # Row p of the second rates is piece p's constant value; rates at both ends of piece p
    # are columns p and p + 1.
    ax, ay, al = st[2, :-1], st[5, :-1], st[8, :-1]
    vx, vy, w = st[1], st[4], st[7]
    pw = ax[None, :] * np.stack([vx[:-1], vx[1:]]) + ay[None, :] * np.stack([vy[:-1], vy[1:]])
    bad_piece = over_accel(np.hypot(ax, ay), pw[0], pw[1], lin.accel, lin.decel)
    bad_piece |= over_accel(np.abs(al), al * w[:-1], al * w[1:], ang.accel, ang.decel)
    speed = np.hypot(vx, vy) > lin.max_speed * (1.0 + tol) + tol
    speed |= np.abs(w) > ang.max_speed * (1.0 + tol) + tol
    bad_piece |= speed[:-1] | speed[1:]
    lo, hi = bp[:-1][bad_piece], bp[1:][bad_piece]
    out = np.zeros(path.starts.shape[0], dtype=np.bool_)
    if lo.shape[0] == 0:
        return out
    # Corner k overlaps over [start of k + 1, end of k]; a bad piece inside it condemns k.
    win_lo = np.append(path.starts[1:], np.inf)
    win_hi = path.ends
    order = np.argsort(lo)
    lo_s, hi_max = lo[order], np.maximum.accumulate(hi[order])
    first = np.searchsorted(lo_s, win_hi, side="left")  # pieces starting before the window ends
    has = first > 0
    idx = np.maximum(first - 1, 0)
    out = has & (hi_max[idx] > win_lo) & (win_lo < win_hi)
    return out
