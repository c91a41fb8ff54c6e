"""Edge form of a plan: the segment table of ``omniball plan --json`` and ``POST /api/plan``,
and the sampled CSV. Degrees appear here and nowhere inside."""

from __future__ import annotations

import csv
import io
import math
from typing import Any

from omniball.planner.plan import DofSegment, Plan


def _linear(d: DofSegment) -> dict[str, Any]:
    return {
        "case": d.case.value,
        "t1_s": d.t1_s,
        "t2_s": d.t2_s,
        "t3_s": d.t3_s,
        "peak_m_s": d.peak,
        "distance_m": d.distance,
        "waypoint_radius_m": d.waypoint_radius,
    }


def _angular(d: DofSegment) -> dict[str, Any]:
    return {
        "case": d.case.value,
        "t1_s": d.t1_s,
        "t2_s": d.t2_s,
        "t3_s": d.t3_s,
        "peak_deg_s": math.degrees(d.peak),
        "angle_deg": math.degrees(d.distance),
        "waypoint_radius_deg": math.degrees(d.waypoint_radius),
    }


def plan_summary(plan: Plan) -> dict[str, Any]:
    """``{"duration_s", "samples", "max_abs_pwm", "mode", "dt_s", "saturated_samples", "segments"}``."""
    return {
        "duration_s": plan.duration_s,
        "samples": plan.sample_count,
        "max_abs_pwm": plan.max_abs_duty,
        "saturated_samples": int(plan.samples.saturated.sum()),
        "mode": plan.mode.value,
        "dt_s": plan.dt_s,
        "segments": [
            {
                "from": s.from_index,
                "to": s.to_index,
                "start_s": s.start_s,
                "duration_s": s.duration_s,
                "linear": _linear(s.linear),
                "angular": _angular(s.angular),
            }
            for s in plan.segments
        ],
    }


def csv_columns(plan: Plan) -> list[str]:
    cols = [
        "t_s",
        "x_m",
        "y_m",
        "heading_deg",
        "vx_m_s",
        "vy_m_s",
        "wz_deg_s",
        "distance_m",
        "angle_deg",
        "segment",
        "saturated",
    ]
    cols += [f"duty_{b.name}" for b in plan.geometry.balls]
    return cols


def plan_csv(plan: Plan) -> str:
    """The sampled plan as CSV, one column per quantity, units in the headers."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(csv_columns(plan))
    deg = 180.0 / math.pi
    for i in range(plan.sample_count):
        row: list[object] = [
            f"{plan.samples.t_s[i]:.6f}",
            f"{plan.samples.x_m[i]:.9f}",
            f"{plan.samples.y_m[i]:.9f}",
            f"{plan.samples.heading_rad[i] * deg:.6f}",
            f"{plan.samples.vx_m_s[i]:.9f}",
            f"{plan.samples.vy_m_s[i]:.9f}",
            f"{plan.samples.wz_rad_s[i] * deg:.6f}",
            f"{plan.samples.distance_m[i]:.9f}",
            f"{plan.samples.angle_rad[i] * deg:.6f}",
            int(plan.samples.segment_index[i]),
            int(plan.samples.saturated[i]),
        ]
        row += [f"{d:.6f}" for d in plan.samples.duty[i]]
        w.writerow(row)
    return buf.getvalue()


def format_table(plan: Plan) -> str:
    """Human-readable segment table."""
    lines = [
        f"plan: {len(plan.waypoints)} waypoints, {len(plan.table.start_s)} segments, "
        f"{plan.duration_s:.3f} s, {plan.sample_count} samples at {plan.dt_s * 1000:g} ms, "
        f"mode {plan.mode.value}, max |duty| {plan.max_abs_duty:.3f}"
        + (
            f", {int(plan.samples.saturated.sum())} saturated samples" if plan.samples.saturated.any() else ""
        ),
        "",
        f"{'seg':>5} {'start s':>8} {'dur s':>7} | {'lin':>4} {'dist m':>7} {'peak m/s':>8} "
        f"{'t1':>6} {'t2':>6} {'t3':>6} {'WR m':>6} | {'ang':>4} {'deg':>7} {'peak °/s':>8} "
        f"{'t1':>6} {'t2':>6} {'t3':>6} {'WR °':>6}",
    ]
    for s in plan.segments:
        li, an = s.linear, s.angular
        lines.append(
            f"{s.from_index:>2}→{s.to_index:<2} {s.start_s:8.3f} {s.duration_s:7.3f} | "
            f"{li.case.value:>4} {li.distance:7.3f} {li.peak:8.3f} {li.t1_s:6.3f} {li.t2_s:6.3f} "
            f"{li.t3_s:6.3f} {li.waypoint_radius:6.3f} | {an.case.value:>4} "
            f"{math.degrees(an.distance):7.2f} {math.degrees(an.peak):8.2f} {an.t1_s:6.3f} "
            f"{an.t2_s:6.3f} {an.t3_s:6.3f} {math.degrees(an.waypoint_radius):6.2f}"
        )
    return "\n".join(lines)
