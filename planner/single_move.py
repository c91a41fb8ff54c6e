"""A plan of one move (two waypoints) in plain floats: the same segment as
:func:`omniball.planner.plan.build_segments` (the same operations, so bit-identical) and the same
piece table as :func:`omniball.planner.sampler.piece_table` (to rounding: integrated per DOF,
then scaled); ``tests/test_plan.py`` checks both.

A single move is the common interactive case (a jog to a point, a preview being dragged). In
numpy its two 1-element DOF profiles and its piece table cost about 100 small array calls (some
µs each on the 2-core box, more than sampling a 1-second move); here they are float arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from omniball.planner.params import DofLimits, MotionParams
from omniball.planner.profile_solver import EPS, ProfileArrays
from omniball.planner.sampler import PathSegments

FloatArray = npt.NDArray[np.float64]

#: One DOF's profile: distance, v_peak, t1, t2, t3 (s), a1, moving.
_Prof = tuple[float, float, float, float, float, float, bool]


def _rest_to_rest(d: float, lim: DofLimits) -> _Prof:
    """:func:`omniball.planner.profile_solver.solve_rest_to_rest` for one distance:
    (distance, v_peak, t1, t2, t3, a1, moving)."""
    vmax, acc, dec = lim.max_speed, lim.accel, lim.decel
    moving = d > EPS
    d13 = vmax * vmax / (2.0 * acc) + vmax * vmax / (2.0 * dec)
    case1 = d13 < d
    v_peak = vmax if case1 else math.sqrt(2.0 * acc * dec * d / (acc + dec))
    if not moving:
        v_peak = 0.0
    t2 = (d - d13) / vmax if case1 else 0.0
    return (d if moving else 0.0), v_peak, v_peak / acc, t2, v_peak / dec, (acc if moving else 0.0), moving


def _stretch(p: _Prof, T: float, lim: DofLimits) -> _Prof:
    """:func:`omniball.planner.profile_solver.stretch_rest_to_rest` for one profile."""
    d, v_peak, t1, t2, t3, _, moving = p
    if not (moving and d > 0.0 and (t1 + t2 + t3) * (1.0 + 1e-12) + EPS < T):
        return p
    accel, decel = lim.accel, lim.decel
    A = (accel + decel) / (2.0 * accel * decel)
    disc = max(T * T - 4.0 * A * d, 0.0)
    v = min(2.0 * d / (T + math.sqrt(disc)), v_peak)
    t1 = v / accel
    t3 = v / decel
    return d, v, t1, max(d / v - 0.5 * t1 - 0.5 * t3, 0.0), t3, accel, moving


def _wrap(a: float) -> float:
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    # Keep +π (not -π) so a half turn goes counter-clockwise, matching heading_deg = 180.
    return math.pi if abs(w + math.pi) <= 1e-15 and a > 0 else w


def single_move(wp: FloatArray, params: MotionParams) -> tuple[PathSegments, FloatArray, FloatArray]:
    """The segment of the waypoints ``wp`` (2, 3) and its piece table (starts, state), as
    ``build_segments(wp, params, mode)`` and ``piece_table`` give them (either mode: one
    segment has no corner to blend)."""
    (x0, y0, h0), (x1, y1, h1) = wp.tolist()
    dx, dy = x1 - x0, y1 - y0
    length = float(np.hypot(dx, dy))
    ux, uy = (dx / length, dy / length) if length > 0.0 else (0.0, 0.0)
    dth = _wrap(h1 - h0)
    angle = abs(dth)
    turn = float((dth > 0.0) - (dth < 0.0))
    lim, ang = params.linear, params.angular
    lin_p, ang_p = _rest_to_rest(length, lim), _rest_to_rest(angle, ang)
    T = max(lin_p[2] + lin_p[3] + lin_p[4], ang_p[2] + ang_p[3] + ang_p[4])
    lin_p, ang_p = _stretch(lin_p, T, lim), _stretch(ang_p, T, ang)
    a3 = [-lim.decel if lin_p[6] else -0.0, -ang.decel if ang_p[6] else -0.0]
    # One array holds every float of the path; the fields are views of it.
    f = np.array(
        [
            *(x0, y0, h0, x1, y1, h0 + dth, ux, uy, turn, length, angle, 0.0, length, 0.0, angle, 0.0, T),
            *(lin_p[0], ang_p[0], lin_p[1], ang_p[1], lin_p[5], ang_p[5], *a3),
            *(lin_p[2], ang_p[2], lin_p[3], ang_p[3], lin_p[4], ang_p[4], 0.0, 0.0),
        ]
    )
    dof = f[17:].reshape(8, 2)  # distance, v_peak, a1, a3, t1, t2, t3, zeros (v0, v_final)
    flags = np.array([[True, True], [lin_p[6], ang_p[6]], [False, False]])
    both = ProfileArrays(
        dof[0], dof[7], dof[1], dof[7], dof[2], dof[3], dof[4], dof[5], dof[6], flags[0], flags[1], flags[2]
    )
    path = PathSegments(
        wp=f[0:6].reshape(2, 3),
        u=f[6:8].reshape(1, 2),
        turn=f[8:9],
        length=f[9:10],
        angle=f[10:11],
        cum_len=f[11:13],
        cum_ang=f[13:15],
        starts=f[15:16],
        ends=f[16:17],
        durations=f[16:17],
        lin=_column(both, 0),
        ang=_column(both, 1),
        blend=False,
    )
    start, end = (x0, y0, h0, ux, uy, turn), (x1, y1, h0 + dth, length, angle)
    return path, *_pieces(T, lin_p, ang_p, a3, start, end)


def _column(p: ProfileArrays, i: int) -> ProfileArrays:
    """DOF ``i`` of profiles held as (k, 2) columns, as 1-element views."""
    j = slice(i, i + 1)
    return ProfileArrays(
        p.distance[j], p.v0[j], p.v_peak[j], p.v_final[j], p.a1[j], p.a3[j], p.t1[j], p.t2[j], p.t3[j],
        p.final_speed_reached[j], p.moving[j], p.braked[j],
    )  # fmt: skip


def _pieces(
    T: float,
    lin_p: _Prof,
    ang_p: _Prof,
    a3: list[float],
    start: tuple[float, float, float, float, float, float],
    end: tuple[float, float, float, float, float],
) -> tuple[FloatArray, FloatArray]:
    """:func:`omniball.planner.sampler.piece_table` of the one segment: each DOF's
    acceleration changes (snapped and clipped as there), integrated piece by piece."""
    tol = 8.0 * np.finfo(np.float64).eps * max(1.0, T)
    events: list[tuple[float, int, float]] = []
    for dof, p in ((0, lin_p), (1, ang_p)):
        _, _, t1, t2, t3, a1, _ = p
        t12 = t1 + t2
        for rel, jump in ((0.0, a1), (t1, -a1), (t12, a3[dof]), (t12 + t3, -a3[dof])):
            rel = T if abs(rel - T) <= tol else min(max(rel, 0.0), T)
            events.append((rel, dof, jump))
    events.sort(key=lambda e: e[0])
    times: list[float] = []
    acc_l: list[float] = []
    acc_a: list[float] = []
    al = aa = 0.0
    for i, (time, dof, jump) in enumerate(events):
        if dof == 0:
            al += jump
        else:
            aa += jump
        if i + 1 == len(events) or events[i + 1][0] != time:
            times.append(time)
            acc_l.append(al)
            acc_a.append(aa)
    acc_l[-1] = acc_a[-1] = 0.0
    # Linear (s, ds) and angular (r, dr) travel at each piece start, exactly integrated.
    s, ds, r, dr = [0.0], [0.0], [0.0], [0.0]
    for j in range(1, len(times)):
        h = times[j] - times[j - 1]
        a_l, a_a = acc_l[j - 1], acc_a[j - 1]
        s.append(s[-1] + (ds[-1] + 0.5 * a_l * h) * h)
        ds.append(ds[-1] + a_l * h)
        r.append(r[-1] + (dr[-1] + 0.5 * a_a * h) * h)
        dr.append(dr[-1] + a_a * h)
    x0, y0, h0, ux, uy, turn = start
    rows = [
        [x0 + ux * v for v in s], [ux * v for v in ds], [ux * v for v in acc_l],
        [y0 + uy * v for v in s], [uy * v for v in ds], [uy * v for v in acc_l],
        [h0 + turn * v for v in r], [turn * v for v in dr], [turn * v for v in acc_a],
        s, ds, acc_l, r, dr, acc_a,
    ]  # fmt: skip
    state = np.array(rows)
    # The end: the last waypoint exactly, at rest (as piece_table sets it).
    state[0::3, -1] = end
    state[1::3, -1] = 0.0
    return np.array(times), state
