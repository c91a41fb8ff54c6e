"""Sampling a planned path: exact state at any time, and fast expansion onto the time grid.

Every DOF profile is piecewise quadratic in time (constant acceleration per phase), and so is
any sum of them. Between two consecutive *breakpoints* (segment starts, phase boundaries and
segment ends of every DOF) each world quantity is therefore one quadratic
``q(t) = q0 + q1·τ + ½·q2·τ²`` with ``τ = t − t_start``. The sampler evaluates the exact state
(:func:`state_at`) only at the few thousand piece starts (``q0``, ``q1``) and midpoints (``q2``),
then expands the pieces onto the time grid block by block, and rotates (``fastmath.sincos``)
and mixes each block while it is still in cache. The last sample is the end state: the last waypoint, at rest.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import numpy.typing as npt
from omniball.planner.fastmath import sincos
from omniball.planner.geometry import MixTable, mix_twist_into
from omniball.planner.profile import ProfileArrays, evaluate
from omniball.planner.state import Pose2D

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

#: Samples per block: ~10 temporaries of this many floats stay in L2 cache.
BLOCK = 16384
#: Up to this many samples numpy's sin and cos (two calls) cost less than ``fastmath.sincos``
#: (about 40 calls, cheaper per element); measured crossover about 4000 on the 2-core box.
NUMPY_SINCOS_MAX = 4096


@dataclass(frozen=True, slots=True)
class PathSegments:
    """What evaluating a plan needs (SI, world frame), one row per segment ``k → k+1``.

    ``wp`` holds x, y (m) and the unwrapped heading (rad) of each waypoint; ``u`` the unit
    direction of travel (0 if the segment only turns); ``turn`` the sign of the heading change.
    """

    wp: FloatArray
    u: FloatArray
    turn: FloatArray
    length: FloatArray
    angle: FloatArray
    cum_len: FloatArray
    cum_ang: FloatArray
    starts: FloatArray
    ends: FloatArray
    durations: FloatArray
    lin: ProfileArrays
    ang: ProfileArrays
    blend: bool

    @property
    def total(self) -> float:
        return float(self.ends.max())


class State:
    """World state at some times: pose, velocity, acceleration, and travelled distance/angle
    with their unsigned rates (``ds``, ``dds``, ``dr``, ``ddr``). One row of ``data`` each."""

    NAMES: ClassVar[tuple[str, ...]] = (
        "x", "vx", "ax", "y", "vy", "ay", "th", "w", "al", "dist", "ds", "dds", "ang", "dr", "ddr"
    )  # fmt: skip
    ROW: ClassVar[dict[str, int]] = {name: i for i, name in enumerate(NAMES)}

    def __init__(self, n: int) -> None:
        self.data = np.zeros((len(self.NAMES), n))

    def get(self, name: str) -> FloatArray:
        row: FloatArray = self.data[self.ROW[name]]
        return row


def state_at(path: PathSegments, ts: FloatArray) -> State:
    """Exact state at times ``ts`` (s). In blend mode, segments still slowing down add the part
    of their motion still to come on top of the segment that has started last."""
    k_max = path.starts.shape[0] - 1
    idx = np.clip(np.searchsorted(path.starts, ts, side="right") - 1, 0, k_max)
    out = State(ts.shape[0])
    _add_segment(out, path, ts, idx, remaining=False)
    for name, base in (
        ("x", path.wp[:, 0]),
        ("y", path.wp[:, 1]),
        ("th", path.wp[:, 2]),
        ("dist", path.cum_len),
        ("ang", path.cum_ang),
    ):
        out.get(name)[:] += base[idx]
    for sel, prev in _live_earlier(path, ts, idx):
        part = State(sel.shape[0])
        _add_segment(part, path, ts[sel], prev, remaining=True)
        out.data[:, sel] += part.data
    return out


def _live_earlier(path: PathSegments, ts: FloatArray, idx: IntArray) -> Iterator[tuple[IntArray, IntArray]]:
    """In blend mode, (samples, segment) pairs of segments before the base one still moving.

    A short segment can end before an earlier, longer one has finished slowing down, so the
    search goes back until no segment at or before ``prev`` ends after ``t`` (the running
    maximum of the end times), not just until the first finished one.
    """
    if not path.blend:
        return
    latest_end = np.maximum.accumulate(path.ends)
    back = 1
    while True:
        prev = idx - back
        safe = np.maximum(prev, 0)
        maybe = (prev >= 0) & (ts < latest_end[safe])
        if not maybe.any():
            return
        sel = np.nonzero(maybe & (ts < path.ends[safe]))[0]
        if sel.shape[0]:
            yield sel, prev[sel]
        back += 1


def _add_segment(out: State, path: PathSegments, t: FloatArray, k: IntArray, *, remaining: bool) -> None:
    """Add segment ``k[i]``'s motion at time ``t[i]``. With ``remaining`` add only the part
    still to come (negative), for segments the base waypoint already counts as finished."""
    tau = t - path.starts[k]
    s, v, a = _eval(path.lin, k, tau)
    r, w, al = _eval(path.ang, k, tau)
    if remaining:
        s = s - path.length[k]
        r = r - path.angle[k]
    ux, uy, sg = path.u[k, 0], path.u[k, 1], path.turn[k]
    # Same order as State.NAMES.
    out.data += np.stack(
        [ux * s, ux * v, ux * a, uy * s, uy * v, uy * a, sg * r, sg * w, sg * al, s, v, a, r, w, al]
    )


def _eval(p: ProfileArrays, k: IntArray, tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    return evaluate(
        tau, p.distance[k], p.v0[k], p.v_peak[k], p.v_final[k], p.a1[k], p.a3[k], p.t1[k], p.t2[k], p.t3[k]
    )


def breakpoints(path: PathSegments) -> FloatArray:
    """Sorted times (s) where any DOF of any segment changes phase, from 0 to the end."""
    lp, ap = path.lin, path.ang
    rel = np.empty((path.starts.shape[0], 8))
    rel[:, 0] = 0.0
    rel[:, 1] = lp.t1
    rel[:, 2] = lp.t1 + lp.t2
    rel[:, 3] = lp.duration
    rel[:, 4] = ap.t1
    rel[:, 5] = ap.t1 + ap.t2
    rel[:, 6] = ap.duration
    rel[:, 7] = path.durations
    total = path.total
    # A DOF stretched to the segment time ends within an ulp of it: snap such ends onto the
    # segment end (= the next start in stop mode), so that the exact de-duplication below
    # removes them and segment starts stay breakpoints of their own.
    tol = 8.0 * np.finfo(np.float64).eps * max(1.0, total)
    inner = rel[:, 1:7]
    seg_end = rel[:, 7:8]
    np.copyto(inner, np.broadcast_to(seg_end, inner.shape), where=np.abs(inner - seg_end) <= tol)
    rel += path.starts[:, None]
    b = np.concatenate([[0.0], rel.ravel(), [total]])
    np.clip(b, 0.0, total, out=b)
    b.sort()
    keep = np.empty(b.shape[0], dtype=np.bool_)
    keep[0] = True
    np.not_equal(b[1:], b[:-1], out=keep[1:])
    b = b[keep]
    if b.shape[0] < 2:
        return np.array([0.0, total])
    return b


@dataclass(frozen=True, slots=True)
class Samples:
    """Per-sample arrays of a plan, one element per sample (SI, unit in every name).

    ``t_s`` is the sample time (s); ``x_m, y_m`` and ``heading_rad`` (unwrapped) the world
    pose; ``vx_m_s, vy_m_s`` and ``wz_rad_s`` the body twist; ``vx_world_m_s, vy_world_m_s``
    and ``ax_world_m_s2, ay_world_m_s2``, ``alpha_rad_s2`` world-frame rates; ``distance_m``
    and ``angle_rad`` the linear and angular displacement travelled so far; ``duty`` (N, n)
    the motor duty in [-1, 1], ``saturated`` where it was scaled down to fit, and
    ``segment_index`` the segment each sample belongs to.
    """

    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    heading_rad: FloatArray
    vx_m_s: FloatArray
    vy_m_s: FloatArray
    wz_rad_s: FloatArray
    vx_world_m_s: FloatArray
    vy_world_m_s: FloatArray
    ax_world_m_s2: FloatArray
    ay_world_m_s2: FloatArray
    alpha_rad_s2: FloatArray
    distance_m: FloatArray
    angle_rad: FloatArray
    duty: FloatArray
    saturated: BoolArray
    segment_index: IntArray

    def pose(self, k: int) -> Pose2D:
        """The planned world pose at sample ``k`` (negative counts from the end)."""
        return Pose2D(float(self.x_m[k]), float(self.y_m[k]), float(self.heading_rad[k]))


#: Rows of a piece table: the value, rate and second rate of x, y, θ, distance and angle
#: (the order of :attr:`State.NAMES`).
_SIGNS = np.array([1.0, -1.0])


def piece_table(path: PathSegments) -> tuple[FloatArray, FloatArray]:
    """The plan as pieces of constant second rate: their start times (s) and the state (15, P)
    there (rows as :attr:`State.NAMES`; the second-rate rows hold each piece's constant value).
    The last piece starts at the end of the plan: the last waypoint exactly, every rate 0.

    Each DOF of each segment changes its acceleration at four times (its start, ``t1``,
    ``t1 + t2`` and its end), by ``+a1, −a1, +a3, −a3``. Every world quantity is a sum of such
    profiles, so the pieces start where any of these changes happens and a piece's second rate
    is the running sum of the changes sorted by time; value and rate at each piece start are
    evaluated exactly (:func:`state_at`). A few dozen numpy calls whatever the segment count.
    """
    k = path.starts.shape[0]
    lp, ap = path.lin, path.ang
    rel = np.empty((8, k))
    rel[0] = 0.0
    rel[1] = lp.t1
    np.add(lp.t1, lp.t2, out=rel[2])
    np.add(rel[2], lp.t3, out=rel[3])
    rel[4] = 0.0
    rel[5] = ap.t1
    np.add(ap.t1, ap.t2, out=rel[6])
    np.add(rel[6], ap.t3, out=rel[7])
    total = path.total
    # A DOF stretched to the segment time ends within an ulp of it: snap such times onto the
    # segment end (= the next start in stop mode), so that the pieces between them vanish.
    tol = 8.0 * np.finfo(np.float64).eps * max(1.0, total)
    np.copyto(rel, path.durations, where=np.abs(rel - path.durations) <= tol)
    rel += path.starts
    np.clip(rel, 0.0, total, out=rel)
    # Second-rate changes per event, rows ax, ay, α, linear and angular (as State rows 2, 5, …).
    jumps = np.zeros((5, 8, k))
    np.multiply(_SIGNS[:, None], lp.a1, out=jumps[3, 0:2])
    np.multiply(_SIGNS[:, None], lp.a3, out=jumps[3, 2:4])
    np.multiply(_SIGNS[:, None], ap.a1, out=jumps[4, 4:6])
    np.multiply(_SIGNS[:, None], ap.a3, out=jumps[4, 6:8])
    np.multiply(jumps[3], path.u[:, 0], out=jumps[0])
    np.multiply(jumps[3], path.u[:, 1], out=jumps[1])
    np.multiply(jumps[4], path.turn, out=jumps[2])
    times = rel.ravel()
    order = np.argsort(times, kind="stable")
    times = times[order]
    acc = np.cumsum(jumps.reshape(5, -1)[:, order], axis=1)
    # The last event of each group of equal times gives the second rate from then on.
    last = np.flatnonzero(np.append(times[1:] != times[:-1], True))
    starts = times[last]
    # Values and rates at the piece starts: the exact sum of every live segment's profile (an
    # integration of the pieces would be as exact per piece, but its rounding adds up over
    # thousands of pieces: 5e-10 m after 1000 moves, against 1e-13 this way).
    state = state_at(path, starts).data
    acc = acc[:, last]
    acc[:, -1] = 0.0  # at rest after the end (the sums are 0 up to rounding)
    state[2::3] = acc
    # Every profile is rest to rest: the end is the last waypoint at rest (the exact values
    # make the last sample land on the target).
    state[0::3, -1] = (path.wp[-1, 0], path.wp[-1, 1], path.wp[-1, 2], path.cum_len[-1], path.cum_ang[-1])
    state[1::3, -1] = 0.0
    return starts, state


def sample(
    path: PathSegments, t: FloatArray, table: MixTable, pieces: tuple[FloatArray, FloatArray] | None = None
) -> Samples:
    """Expand the plan onto the sorted time grid ``t`` (s), ending at ``path.total``, from its
    ``pieces`` (:func:`piece_table`, computed here if not given). The last sample (at the end)
    falls in the last piece: the last waypoint at rest."""
    starts, state = piece_table(path) if pieces is None else pieces
    n = t.shape[0]
    piece = starts[1:].searchsorted(t, side="right")
    if path.starts.shape[0] == 1:
        segment_index = np.zeros(n, dtype=np.int64)
    else:
        seg_of_piece = path.starts.searchsorted(starts, side="right") - 1
        if seg_of_piece.shape[0] > 1:
            # The end belongs to the segment of the piece before it (the end of that segment).
            seg_of_piece[-1] = seg_of_piece[-2]
        np.maximum(seg_of_piece, 0, out=seg_of_piece)
        segment_index = seg_of_piece.astype(np.int64).take(piece)
    # One buffer for every float output: value and rate rows of x, y, θ, distance and angle,
    # then the second rates of x, y, θ, then the body twist. It is made read-only before the
    # row views are taken, so the views are read-only too (one flag instead of sixteen).
    out = np.empty((16, n))
    duty = np.empty((n, table.duty_matrix.shape[0]))
    saturated = np.empty(n, dtype=np.bool_)
    scratch = np.empty((4, min(BLOCK, n)))
    if n <= BLOCK:  # one block: no slicing
        _expand(starts, state, t, piece, out, duty, saturated, scratch, table)
    else:
        for i0 in range(0, n, BLOCK):
            i1 = min(n, i0 + BLOCK)
            part = (out[:, i0:i1], duty[i0:i1], saturated[i0:i1], scratch[:, : i1 - i0])
            _expand(starts, state, t[i0:i1], piece[i0:i1], *part, table)
    for a in (out, t, duty, saturated, segment_index):
        a.setflags(write=False)
    return Samples(
        t_s=t,
        x_m=out[0],
        y_m=out[1],
        heading_rad=out[2],
        vx_m_s=out[13],
        vy_m_s=out[14],
        wz_rad_s=out[15],
        vx_world_m_s=out[5],
        vy_world_m_s=out[6],
        ax_world_m_s2=out[10],
        ay_world_m_s2=out[11],
        alpha_rad_s2=out[12],
        distance_m=out[3],
        angle_rad=out[4],
        duty=duty,
        saturated=saturated,
        segment_index=segment_index,
    )


def _expand(
    starts: FloatArray,
    state: FloatArray,
    t: FloatArray,
    p: IntArray,
    out: FloatArray,
    duty: FloatArray,
    saturated: BoolArray,
    scratch: FloatArray,
    table: MixTable,
) -> None:
    """One block of :func:`sample`: the samples at times ``t`` in pieces ``p`` into ``out``
    (16 rows, see there), ``duty`` and ``saturated``; ``scratch`` is (4, len(t))."""
    tau, c, s, scale = scratch
    starts.take(p, out=tau)
    np.subtract(t, tau, out=tau)
    # take(axis=1) keeps the rows contiguous: gathering (m, 15) rows and transposing is 4x
    # faster to gather but the strided arithmetic after it costs more (measured 1.15-1.3x).
    g = state.take(p, axis=1)
    v0, r0, a0 = g[0::3], g[1::3], g[2::3]
    # value = v0 + τ·(r0 + ½·a0·τ); rate = r0 + a0·τ
    h = a0 * tau
    vel = out[5:10]
    np.add(r0, h, out=vel)
    h *= 0.5
    h += r0
    h *= tau
    np.add(v0, h, out=out[0:5])
    out[10:13] = a0[:3]
    # World velocity → body twist at the planned heading, then mix to duty.
    th = out[2]
    if t.shape[0] <= NUMPY_SINCOS_MAX:
        np.sin(th, out=s)
        np.cos(th, out=c)
    else:
        sincos(th, s, c)
    # (vx, vy)_body = c·(vx, vy)_world + s·(vy, −vx)_world
    vb, vw, swap = out[13:15], vel[0:2], h[:2]
    np.multiply(vw, c, out=vb)
    np.multiply(vw[::-1], s, out=swap)
    vb[0] += swap[0]
    vb[1] -= swap[1]
    out[15] = vel[2]
    mix_twist_into(table, out[13:16], duty, saturated, scale)
