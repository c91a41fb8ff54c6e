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
from bisect import bisect_right

import numpy as np
import numpy.typing as npt
from omniball.planner.params import DofLimits, MotionParams
from omniball.planner.profile_solver import EPS, ProfileArrays
from omniball.planner.sampler import PathSegments

FloatArray = npt.NDArray[np.float64]

#: piece_table's snapping tolerance per unit of plan duration.
_EPS8 = 8.0 * float(np.finfo(np.float64).eps)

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
    return single_move_of(x0, y0, h0, x1, y1, h1, params)


def single_move_of(
    x0: float, y0: float, h0: float, x1: float, y1: float, h1: float, params: MotionParams
) -> tuple[PathSegments, FloatArray, FloatArray]:
    """:func:`single_move` of the waypoints (x0, y0, h0) → (x1, y1, h1) (m, rad), given as
    finite floats (``plan_path`` checks them)."""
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
    la3 = -lim.decel if lin_p[6] else -0.0
    aa3 = -ang.decel if ang_p[6] else -0.0
    h_end = h0 + dth
    # One array holds every float of the path; the fields are views of it. Per DOF: distance,
    # v0, v_peak, v_final, a1, a3, t1, t2, t3 (ProfileArrays' order).
    f = np.array(
        [
            *(x0, y0, h0, x1, y1, h_end, ux, uy, turn, length, angle, 0.0, length, 0.0, angle, 0.0, T),
            *(lin_p[0], 0.0, lin_p[1], 0.0, lin_p[5], la3, lin_p[2], lin_p[3], lin_p[4]),
            *(ang_p[0], 0.0, ang_p[1], 0.0, ang_p[5], aa3, ang_p[2], ang_p[3], ang_p[4]),
        ]
    )
    dof = f[17:].reshape(2, 9, 1)
    # final_speed_reached, moving, braked
    flags = np.array([[[True], [lin_p[6]], [False]], [[True], [ang_p[6]], [False]]])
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
        lin=ProfileArrays(*dof[0], *flags[0]),
        ang=ProfileArrays(*dof[1], *flags[1]),
        blend=False,
    )
    start, end = (x0, y0, h0, ux, uy, turn), (x1, y1, h_end, length, angle)
    return path, *_pieces(T, lin_p, ang_p, (la3, aa3), start, end)


def _pieces(
    T: float,
    lin_p: _Prof,
    ang_p: _Prof,
    a3: tuple[float, float],
    start: tuple[float, float, float, float, float, float],
    end: tuple[float, float, float, float, float],
) -> tuple[FloatArray, FloatArray]:
    """:func:`omniball.planner.sampler.piece_table` of the one segment: each DOF's
    acceleration changes (snapped and clipped as there), integrated piece by piece."""
    tol = _EPS8 * max(1.0, T)
    # Per DOF: its four change times and the running sum of the changes (+a1, −a1, +a3, −a3)
    # after each, in that order (the sums piece_table forms).
    ev: list[tuple[list[float], tuple[float, float, float, float]]] = []
    for p, a3_dof in ((lin_p, a3[0]), (ang_p, a3[1])):
        t1, t12, a1 = p[2], p[2] + p[3], p[5]
        rel = [0.0, t1, t12, t12 + p[4]]
        for i, e in enumerate(rel):
            rel[i] = T if abs(e - T) <= tol else min(max(e, 0.0), T)
        c0 = 0.0 + a1
        c1 = c0 + -a1
        c2 = c1 + a3_dof
        ev.append((rel, (c0, c1, c2, c2 + -a3_dof)))
    (rel_l, sum_l), (rel_a, sum_a) = ev
    times = sorted({*rel_l, *rel_a})
    acc_l: list[float] = []
    acc_a: list[float] = []
    for time in times:
        i, j = bisect_right(rel_l, time), bisect_right(rel_a, time)
        acc_l.append(sum_l[i - 1] if i else 0.0)
        acc_a.append(sum_a[j - 1] if j else 0.0)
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
    rows: list[list[float]] = [
        [x0 + ux * v for v in s], [ux * v for v in ds], [ux * v for v in acc_l],
        [y0 + uy * v for v in s], [uy * v for v in ds], [uy * v for v in acc_l],
        [h0 + turn * v for v in r], [turn * v for v in dr], [turn * v for v in acc_a],
        s, ds, acc_l, r, dr, acc_a,
    ]  # fmt: skip
    # The end: the last waypoint exactly, at rest (as piece_table sets it).
    for row, value in zip(rows[0::3], end, strict=True):
        row[-1] = value
    for row in rows[1::3]:
        row[-1] = 0.0
    return np.array(times), np.array(rows)
