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
from omniball.planner.geometry import MixTable, mix_into
from omniball.planner.profile import ProfileArrays, evaluate
from omniball.planner.state import Pose2D

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

#: Samples per block: ~10 temporaries of this many floats stay in L2 cache.
BLOCK = 16384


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


def accel_at(path: PathSegments, ts: FloatArray) -> FloatArray:
    """Second rates at times ``ts``: rows ax, ay, α (world) and the unsigned linear and angular
    accelerations, summed over the live segments like :func:`state_at` (a fraction of its work)."""
    k_max = path.starts.shape[0] - 1
    idx = np.clip(np.searchsorted(path.starts, ts, side="right") - 1, 0, k_max)
    out = _segment_accel(path, ts, idx)
    for sel, prev in _live_earlier(path, ts, idx):
        out[:, sel] += _segment_accel(path, ts[sel], prev)
    return out


def _segment_accel(path: PathSegments, t: FloatArray, k: IntArray) -> FloatArray:
    tau = t - path.starts[k]
    rows = []
    for p in (path.lin, path.ang):
        t1 = p.t1[k]
        t12 = t1 + p.t2[k]
        # evaluate()'s rule: a1 in phase 1, a3 from t1 + t2 on, 0 before the start and after the end.
        a = (tau < t1) * p.a1[k] + ((tau >= t12) & (tau < t12 + p.t3[k])) * p.a3[k]
        a *= tau >= 0.0
        rows.append(a)
    a_lin, a_ang = rows
    return np.stack([path.u[k, 0] * a_lin, path.u[k, 1] * a_lin, path.turn[k] * a_ang, a_lin, a_ang])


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


def sample(path: PathSegments, t: FloatArray, table: MixTable) -> Samples:
    """Expand the plan onto the sorted time grid ``t`` (s), ending at ``path.total``."""
    b = breakpoints(path)
    p_starts = b[:-1]
    n_pieces = p_starts.shape[0]
    # Values and rates are continuous: take them exactly at each piece start. The second rate
    # is constant on a piece but jumps at its ends: take it in the middle.
    st = state_at(path, p_starts)
    acc = accel_at(path, 0.5 * (p_starts + b[1:]))
    # Row layout: piece start, then (value, rate, second rate) of x, y, th, dist, ang.
    coef = np.empty((16, n_pieces))
    coef[0] = p_starts
    coef[1:] = st.data
    coef[3::3] = acc
    # Every profile is rest to rest and the last sample is at or after every segment's end:
    # it is the last waypoint at rest (the exact evaluation agrees to rounding).
    end = dict.fromkeys(State.NAMES, 0.0)
    end |= {"x": path.wp[-1, 0], "y": path.wp[-1, 1], "th": path.wp[-1, 2]}
    end |= {"dist": path.cum_len[-1], "ang": path.cum_ang[-1]}
    n = t.shape[0]
    bounds = np.searchsorted(t, b[1:-1], side="left")
    counts = np.diff(bounds, prepend=0, append=n)
    piece = np.repeat(np.arange(n_pieces, dtype=np.intp), counts)
    seg_of_piece = np.clip(np.searchsorted(path.starts, p_starts, side="right") - 1, 0, None)

    out = {name: np.empty(n) for name in ("x", "y", "theta", "vx", "vy", "wz", "vx_world", "vy_world")}
    out |= {name: np.empty(n) for name in ("ax_world", "ay_world", "alpha", "distance_m", "angle_rad")}
    duty = np.empty((n, table.duty_matrix.shape[0]))
    saturated = np.empty(n, dtype=np.bool_)
    # (output value, output rate, output second rate, coef row of the value, end-state name)
    triples = (
        (out["x"], out["vx_world"], out["ax_world"], 1, "x"),
        (out["y"], out["vy_world"], out["ay_world"], 4, "y"),
        (out["theta"], out["wz"], out["alpha"], 7, "th"),
    )
    singles = ((out["distance_m"], 10, "dist"), (out["angle_rad"], 13, "ang"))
    m_max = min(BLOCK, n)
    tau_b, h_b, g_b, c_b, s_b, scale_b = (np.empty(m_max) for _ in range(6))
    for i0 in range(0, n, BLOCK):
        i1 = min(n, i0 + BLOCK)
        m = i1 - i0
        p = piece[i0:i1]
        tau, h, g = tau_b[:m], h_b[:m], g_b[:m]
        np.take(coef[0], p, out=tau, mode="wrap")
        np.subtract(t[i0:i1], tau, out=tau)
        for pos_a, vel_a, acc_a, row, _ in triples:
            pos, vel, acc = pos_a[i0:i1], vel_a[i0:i1], acc_a[i0:i1]
            np.take(coef[row], p, out=pos, mode="wrap")
            np.take(coef[row + 1], p, out=vel, mode="wrap")
            np.take(coef[row + 2], p, out=acc, mode="wrap")
            # pos += τ·(vel + ½·acc·τ); vel += acc·τ
            np.multiply(acc, tau, out=h)
            np.multiply(h, 0.5, out=g)
            g += vel
            g *= tau
            pos += g
            vel += h
        for pos_a, row, _ in singles:
            pos = pos_a[i0:i1]
            np.take(coef[row + 2], p, out=h, mode="wrap")
            h *= tau
            h *= 0.5
            np.take(coef[row + 1], p, out=g, mode="wrap")
            h += g
            h *= tau
            np.take(coef[row], p, out=pos, mode="wrap")
            pos += h
        if i1 == n:
            for pos_a, vel_a, acc_a, row, name in triples:
                pos_a[-1] = end[name]
                vel_a[-1] = end[State.NAMES[row]]
                acc_a[-1] = end[State.NAMES[row + 1]]
            for pos_a, _, name in singles:
                pos_a[-1] = end[name]
        # World velocity → body twist at the planned heading, then mix to duty.
        th, vxw, vyw = out["theta"][i0:i1], out["vx_world"][i0:i1], out["vy_world"][i0:i1]
        c, s = c_b[:m], s_b[:m]
        sincos(th, s, c)
        vxb, vyb = out["vx"][i0:i1], out["vy"][i0:i1]
        np.multiply(c, vxw, out=vxb)
        np.multiply(s, vyw, out=h)
        vxb += h
        np.multiply(c, vyw, out=vyb)
        np.multiply(s, vxw, out=h)
        vyb -= h
        mix_into(table, vxb, vyb, out["wz"][i0:i1], duty[i0:i1], saturated[i0:i1], scale_b[:m])
    return Samples(
        t_s=t,
        x_m=out["x"],
        y_m=out["y"],
        heading_rad=out["theta"],
        vx_m_s=out["vx"],
        vy_m_s=out["vy"],
        wz_rad_s=out["wz"],
        vx_world_m_s=out["vx_world"],
        vy_world_m_s=out["vy_world"],
        ax_world_m_s2=out["ax_world"],
        ay_world_m_s2=out["ay_world"],
        alpha_rad_s2=out["alpha"],
        distance_m=out["distance_m"],
        angle_rad=out["angle_rad"],
        duty=duty,
        saturated=saturated,
        segment_index=np.repeat(seg_of_piece.astype(np.int64), counts),
    )
