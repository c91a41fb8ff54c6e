"""Planner benchmark: ``plan_path`` vs a plain-Python per-sample loop vs Ruckig ``at_time``.

Plans N = 1, 100 and 1000 moves (N + 1 waypoints: random steps of up to 0.3 m in a random
direction and up to ±0.3 rad of heading, seeded) at dt = 10 ms and 1 ms, in stop and blend
mode. In the same run it times

* ``omniball.planner.plan.plan_path`` (numpy, the full pipeline: profiles, time sync, sampling, body
  rotation, mixing to duty);
* ``reference_plan`` below, the same algorithm in plain Python with one loop iteration per
  output sample, and checks that both produce the same pose, twist and duty (max |diff|);
* if ``ruckig`` is importable, a comparable 3-DOF (x, y, θ) trapezoidal trajectory per
  segment (infinite jerk, accel/decel set per direction of travel) and ``Trajectory.at_time``
  called once per output sample. Only ``at_time`` is timed; ``calculate`` is reported apart.

Figures are medians over repetitions (``--reps``) of wall time (and of this process's CPU
time, which on a loaded machine leaves out the time spent waiting for a core), and µs per
output sample (from the wall time). Targets:
1000 moves at 10 ms in ≤ 25 ms; 1 move (2 waypoints) at 10 ms in ≤ 0.1 ms; ≥ 10× the Python
loop; per sample no slower than at_time.

Usage: ``.venv/bin/python bench/plan_bench.py [--reps N] [--quick]``
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import itertools

from omniball.planner.geometry import DriveGeometry, preset
from omniball.planner.params import ATOM_GEN2, DofLimits, MotionParams
from omniball.planner.plan import Plan, WaypointMode, plan_path
from omniball.planner.waypoints import Waypoint

TARGET_MS_1000_AT_10MS = 25.0
TARGET_SPEEDUP_VS_PYTHON = 10.0
TARGET_MS_SINGLE_MOVE_AT_10MS = 0.1  # issue 18: no fixed cost


def random_waypoints(moves: int, seed: int = 7) -> list[Waypoint]:
    """``moves + 1`` waypoints from the origin: steps ≤ 0.3 m (random direction), ±0.3 rad."""
    rng = np.random.default_rng(seed)
    step = rng.uniform(0.0, 0.3, moves)
    bearing = rng.uniform(-math.pi, math.pi, moves)
    turn = rng.uniform(-0.3, 0.3, moves)
    x = np.concatenate([[0.0], np.cumsum(step * np.cos(bearing))])
    y = np.concatenate([[0.0], np.cumsum(step * np.sin(bearing))])
    th = np.concatenate([[0.0], np.cumsum(turn)])
    return [Waypoint(float(a), float(b), float(c)) for a, b, c in zip(x, y, th, strict=True)]


# --- plain-Python reference -------------------------------------------------------------------


@dataclass
class _Prof:
    d: float
    vp: float
    t1: float
    t2: float
    t3: float
    acc: float
    dec: float


def _rest_profile(d: float, lim: DofLimits) -> _Prof:
    vmax, acc, dec = lim.max_speed, lim.accel, lim.decel
    if d <= 1e-12:
        return _Prof(0.0, 0.0, 0.0, 0.0, 0.0, acc, dec)
    d1, d3 = vmax * vmax / (2.0 * acc), vmax * vmax / (2.0 * dec)
    if d1 + d3 < d:
        return _Prof(d, vmax, vmax / acc, (d - (d1 + d3)) / vmax, vmax / dec, acc, dec)
    vp = math.sqrt(2.0 * acc * dec * d / (acc + dec))
    return _Prof(d, vp, vp / acc, 0.0, vp / dec, acc, dec)


def _stretch(p: _Prof, T: float) -> _Prof:
    dur = p.t1 + p.t2 + p.t3
    if p.d <= 0.0 or dur * (1.0 + 1e-12) + 1e-12 >= T:
        return p
    A = (p.acc + p.dec) / (2.0 * p.acc * p.dec)
    v = min(2.0 * p.d / (T + math.sqrt(max(T * T - 4.0 * A * p.d, 0.0))), p.vp)
    t1, t3 = v / p.acc, v / p.dec
    return _Prof(p.d, v, t1, max(p.d / v - 0.5 * t1 - 0.5 * t3, 0.0), t3, p.acc, p.dec)


def _at(p: _Prof, tau: float) -> tuple[float, float, float]:
    T = p.t1 + p.t2 + p.t3
    if tau >= T:
        return p.d, 0.0, 0.0
    if tau < p.t1:
        return 0.5 * p.acc * tau * tau, p.acc * tau, p.acc
    if tau <= p.t1 + p.t2:
        return 0.5 * p.acc * p.t1 * p.t1 + p.vp * (tau - p.t1), p.vp, 0.0
    r = T - tau
    return p.d - 0.5 * p.dec * r * r, p.dec * r, -p.dec


def reference_plan(
    wps: Sequence[Waypoint], params: MotionParams, geometry: DriveGeometry, dt: float, blend: Sequence[bool]
) -> dict[str, list[float] | list[list[float]]]:
    """The planner's algorithm in plain Python, one loop iteration per output sample.

    ``blend[k]`` says whether segment k blends into k + 1; the planner decides that (it stops
    at corners that would exceed a limit), the reference reproduces the sampling."""
    segs = []
    start = 0.0
    heading = wps[0].heading_rad
    for k, (a, b) in enumerate(itertools.pairwise(wps)):
        dx, dy = b.x_m - a.x_m, b.y_m - a.y_m
        length = math.hypot(dx, dy)
        ux, uy = (dx / length, dy / length) if length > 0.0 else (0.0, 0.0)
        raw = b.heading_rad - a.heading_rad
        dth = (raw + math.pi) % (2.0 * math.pi) - math.pi
        if abs(dth + math.pi) <= 1e-15 and raw > 0.0:
            dth = math.pi
        lin, ang = _rest_profile(length, params.linear), _rest_profile(abs(dth), params.angular)
        T = max(lin.t1 + lin.t2 + lin.t3, ang.t1 + ang.t2 + ang.t3)
        lin, ang = _stretch(lin, T), _stretch(ang, T)
        if blend[k]:
            go = [p.t1 + p.t2 for p in (lin, ang) if p.d > 0.0]
            advance = max(go) if go else 0.0
        else:
            advance = T
        sg = (dth > 0.0) - (dth < 0.0)
        segs.append((start, start + T, a.x_m, a.y_m, heading, ux, uy, sg, lin, ang))
        heading += dth
        start += advance
    total = max(s[1] for s in segs)
    latest_end = list(itertools.accumulate((s[1] for s in segs), max))
    n = math.floor(total / dt * (1.0 + 1e-12))
    times = [i * dt for i in range(n + 1)]
    if total - n * dt > 1e-9 * dt:
        times.append(total)
    times[-1] = total if len(times) > 1 else 0.0

    # Duty per unit twist, and 1/(1 − deadband), per motor.
    rows = [
        (g * b.dir_x, g * b.dir_y, g * (b.dir_y * b.px_m - b.dir_x * b.py_m), 1.0 / (1.0 - b.deadband_duty))
        for b, g in ((b, b.gain_duty_per_m_s * b.sign) for b in geometry.balls)
    ]
    dead = [b.deadband_duty for b in geometry.balls]
    any_dead = any(dead)
    xs: list[float] = []
    ys: list[float] = []
    ths: list[float] = []
    vxs: list[float] = []
    vys: list[float] = []
    wzs: list[float] = []
    duty_rows: list[list[float]] = []
    k = 0
    last = len(segs) - 1
    cos, sin = math.cos, math.sin
    for t in times:
        while k < last and segs[k + 1][0] <= t:
            k += 1
        s0, _, x, y, th, ux, uy, sg, lin, ang = segs[k]
        s, v, _a = _at(lin, t - s0)
        r, w, _al = _at(ang, t - s0)
        x, y, th = x + ux * s, y + uy * s, th + sg * r
        vxw, vyw, wz = ux * v, uy * v, sg * w
        j = k - 1
        # Earlier segments still slowing down; a short one may end before a longer one.
        while any(blend) and j >= 0 and t < latest_end[j]:
            p0, p_end, _, _, _, pux, puy, psg, plin, pang = segs[j]
            if t < p_end:
                s, v, _a = _at(plin, t - p0)
                r, w, _al = _at(pang, t - p0)
                x, y, th = x + pux * (s - plin.d), y + puy * (s - plin.d), th + psg * (r - pang.d)
                vxw, vyw, wz = vxw + pux * v, vyw + puy * v, wz + psg * w
            j -= 1
        c, sn = cos(th), sin(th)
        vx, vy = c * vxw + sn * vyw, c * vyw - sn * vxw
        duty = [m0 * vx + m1 * vy + m2 * wz for m0, m1, m2, _ in rows]
        need = 0.0
        for d, (_, _, _, inv) in zip(duty, rows, strict=True):
            mag = abs(d) * inv
            if mag > need:
                need = mag
        if need > 1.0 or any_dead:
            scale = 1.0 / need if need > 1.0 else 1.0
            for i, db in enumerate(dead):
                d = duty[i] * scale
                d = d + math.copysign(db, d) if abs(d) > 1e-9 else 0.0
                duty[i] = min(1.0, max(-1.0, d))
        xs.append(x)
        ys.append(y)
        ths.append(th)
        vxs.append(vx)
        vys.append(vy)
        wzs.append(wz)
        duty_rows.append(duty)
    return {"x": xs, "y": ys, "theta": ths, "vx": vxs, "vy": vys, "wz": wzs, "duty": duty_rows}


def max_difference(plan: Plan, ref: dict[str, list[float] | list[list[float]]]) -> float:
    if len(ref["x"]) != plan.sample_count:
        return math.inf
    err = 0.0
    smp = plan.samples
    mine = {"x": smp.x_m, "y": smp.y_m, "theta": smp.heading_rad, "vx": smp.vx_m_s, "vy": smp.vy_m_s}
    mine |= {"wz": smp.wz_rad_s, "duty": smp.duty}
    for key, value in mine.items():
        err = max(err, float(np.abs(np.asarray(ref[key]) - value).max()))
    return err


# --- Ruckig ------------------------------------------------------------------------------------


def ruckig_at_time(
    wps: Sequence[Waypoint], params: MotionParams, dt: float
) -> tuple[float, float, int] | None:
    """(calculate s, at_time s, samples) for one 3-DOF rest-to-rest trajectory per segment."""
    try:
        from ruckig import InputParameter, Result, Ruckig, Trajectory
    except ImportError:
        return None
    otg, inp = Ruckig(3), InputParameter(3)
    lim, ang = params.linear, params.angular
    inp.max_velocity = [lim.max_speed, lim.max_speed, ang.max_speed]
    inp.max_jerk = [math.inf] * 3
    trajectories = []
    t_calc = 0.0
    for a, b in itertools.pairwise(wps):
        cur, tgt = [a.x_m, a.y_m, a.heading_rad], [b.x_m, b.y_m, b.heading_rad]
        inp.current_position, inp.target_position = cur, tgt
        inp.current_velocity = inp.current_acceleration = [0.0] * 3
        inp.target_velocity = inp.target_acceleration = [0.0] * 3
        # Ruckig's limits are by sign; make them accel/decel for this move's direction.
        up = [tgt[i] >= cur[i] for i in range(3)]
        acc = [lim.accel, lim.accel, ang.accel]
        dec = [lim.decel, lim.decel, ang.decel]
        inp.max_acceleration = [acc[i] if up[i] else dec[i] for i in range(3)]
        inp.min_acceleration = [-dec[i] if up[i] else -acc[i] for i in range(3)]
        traj = Trajectory(3)
        t0 = time.perf_counter()
        result = otg.calculate(inp, traj)
        t_calc += time.perf_counter() - t0
        if result not in (Result.Working, Result.Finished):
            raise RuntimeError(f"ruckig: {result}")
        trajectories.append(traj)
    samples = 0
    t0 = time.perf_counter()
    for traj in trajectories:
        duration = traj.duration
        at = traj.at_time
        n = int(duration / dt) + 1
        for i in range(n):
            at(i * dt)
        samples += n
    return t_calc, time.perf_counter() - t0, samples


# --- driver ------------------------------------------------------------------------------------


def median_time(fn: Callable[[], object], reps: int) -> float:
    return median_times(fn, reps)[0]


def median_times(fn: Callable[[], object], reps: int) -> tuple[float, float]:
    """Median wall time and median CPU time of this process (s). On a loaded machine the
    CPU time shows the cost without the time spent waiting for a core."""
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - t0)
    return statistics.median(wall), statistics.median(cpu)


@dataclass
class Row:
    moves: int
    dt: float
    mode: WaypointMode
    samples: int
    t_plan: float
    cpu_plan: float
    t_python: float = math.nan
    max_diff: float = math.nan
    ruckig_us: float = math.nan
    ruckig_calc_us: float = math.nan

    @property
    def us_plan(self) -> float:
        return self.t_plan / self.samples * 1e6

    @property
    def speedup(self) -> float:
        return self.t_python / self.t_plan

    def line(self) -> str:
        py = f"{'-':>9} {'-':>6} {'-':>7} {'-':>9}"
        if not math.isnan(self.t_python):
            py = (
                f"{self.t_python * 1e3:9.1f} {self.t_python / self.samples * 1e6:6.2f} "
                f"{self.speedup:6.1f}× {self.max_diff:9.1e}"
            )
        rk = f"{'-':>11} {'-':>7} {'-':>6}"
        if not math.isnan(self.ruckig_us):
            rk = f"{self.ruckig_us:11.3f} {self.ruckig_calc_us:7.2f} {self.ruckig_us / self.us_plan:5.1f}×"
        return (
            f"{self.moves:>5} {self.dt * 1e3:>5g} {self.mode.value:>5} {self.samples:>8} | "
            f"{self.t_plan * 1e3:10.2f} {self.cpu_plan * 1e3:7.2f} {self.us_plan:6.3f} | {py} | {rk}"
        )


HEADER = (
    f"{'moves':>5} {'dt ms':>5} {'mode':>5} {'samples':>8} | {'planner ms':>10} {'cpu ms':>7} {'µs/s':>6} | "
    f"{'python ms':>9} {'µs/s':>6} {'speedup':>7} {'max|diff|':>9} | "
    f"{'ruckig µs/s':>11} {'calc µs':>7} {'ratio':>6}"
)


def bench_case(moves: int, dt: float, mode: WaypointMode, reps: int, with_python: bool) -> Row:
    geometry, params = preset("diamond-4"), ATOM_GEN2
    wps = random_waypoints(moves)
    plan = plan_path(wps, params, geometry, dt, mode)
    n = plan.sample_count
    t_plan, cpu_plan = median_times(
        lambda: plan_path(wps, params, geometry, dt, mode), reps if n < 200_000 else max(3, reps // 2)
    )
    row = Row(moves, dt, mode, n, t_plan, cpu_plan)
    if with_python:
        blend = [bool(b) for b in plan.table.blended]
        ref = reference_plan(wps, params, geometry, dt, blend)
        row.max_diff = max_difference(plan, ref)
        row.t_python = median_time(
            lambda: reference_plan(wps, params, geometry, dt, blend), 3 if n < 200_000 else 1
        )
    if mode is WaypointMode.STOP:
        rk = ruckig_at_time(wps, params, dt)
        if rk is not None:
            row.ruckig_us = rk[1] / rk[2] * 1e6
            row.ruckig_calc_us = rk[0] / moves * 1e6
    return row


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--reps", type=int, default=9, help="repetitions of the planner (median)")
    ap.add_argument("--quick", action="store_true", help="skip the Python reference above 200k samples")
    args = ap.parse_args(argv)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} CPUs, load {load}")
    print("medians; µs per output sample")
    print("ruckig: at_time µs per sample, calc µs per segment (calculate), ratio = at_time / planner")
    print(HEADER)
    print("-" * len(HEADER))
    rows = []
    for moves in (1, 100, 1000):
        for dt in (0.01, 0.001):
            for mode in (WaypointMode.STOP, WaypointMode.BLEND):
                with_python = not (args.quick and moves * 0.001 / dt > 200)
                row = bench_case(moves, dt, mode, args.reps, with_python)
                print(row.line(), flush=True)
                if row.max_diff > 1e-9:
                    print(f"MISMATCH: planner and reference differ by {row.max_diff:.3g}", file=sys.stderr)
                    return 1
                rows.append(row)
    print()
    for row in rows:
        if row.moves == 1 and row.dt == 0.01:
            verdict = "MET" if row.t_plan * 1e3 <= TARGET_MS_SINGLE_MOVE_AT_10MS else "NOT MET"
            print(
                f"target: 1 move (2 waypoints) @10 ms ({row.mode.value}) "
                f"≤ {TARGET_MS_SINGLE_MOVE_AT_10MS:g} ms: "
                f"{row.t_plan * 1e3:.3f} ms wall {verdict} (CPU {row.cpu_plan * 1e3:.3f} ms)"
            )
        if row.moves == 1000 and row.dt == 0.01:
            verdict = "MET" if row.t_plan * 1e3 <= TARGET_MS_1000_AT_10MS else "NOT MET"
            print(
                f"target: 1000 moves @10 ms ({row.mode.value}) ≤ {TARGET_MS_1000_AT_10MS:g} ms: "
                f"{row.t_plan * 1e3:.2f} ms wall {verdict} (CPU {row.cpu_plan * 1e3:.2f} ms)"
            )
    timed = [r for r in rows if not math.isnan(r.t_python)]
    met = [r for r in timed if r.speedup >= TARGET_SPEEDUP_VS_PYTHON]
    print(
        f"target: ≥ {TARGET_SPEEDUP_VS_PYTHON:g}× the Python loop in every row: "
        f"{'MET' if len(met) == len(timed) else 'NOT MET'} ({len(met)}/{len(timed)} rows)"
        + "".join(
            f"\n  missed: {r.moves} moves @{r.dt * 1e3:g} ms {r.mode.value}: {r.speedup:.1f}×"
            for r in timed
            if r not in met
        )
    )
    print("load average at the end: " + ", ".join(f"{v:.1f}" for v in os.getloadavg()))
    rk_rows = [r for r in rows if not math.isnan(r.ruckig_us)]
    if rk_rows:
        ok = [r for r in rk_rows if r.us_plan <= r.ruckig_us]
        print(
            f"target: per sample ≤ ruckig at_time in every row: "
            f"{'MET' if len(ok) == len(rk_rows) else 'NOT MET'} ({len(ok)}/{len(rk_rows)} rows)"
            + "".join(
                f"\n  missed: {r.moves} moves @{r.dt * 1e3:g} ms: {r.us_plan:.3f} vs {r.ruckig_us:.3f} µs"
                for r in rk_rows
                if r not in ok
            )
        )
    else:
        print("target: per sample ≤ ruckig at_time: NOT MET (ruckig not importable: pip install '.[bench]')")
    return 0


if __name__ == "__main__":
    sys.exit(main())
