"""Markdown text of the page: segment table, status bar, run metrics, run list, parameter diffs.

Pure functions of planner/service values, so they are unit-tested without a browser. Linear
quantities are shown in m, m/s, m/s²; angular ones in degrees (deg, deg/s, deg/s²).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence

from omniball.planner.params import MotionParams
from omniball.planner.plan import DofSegment, Plan
from omniball.planner.profile import ProfileCase
from omniball.web.service import ConsoleStatus, OwnerInfo, ParamSetInfo, RunSummary, Takeover

_CASE_TEXT = {
    ProfileCase.TRAPEZOID: "I",
    ProfileCase.TRIANGLE: "II",
    ProfileCase.NONE: "–",
    ProfileCase.BRAKE: "brake",
}


def _dof_cells(d: DofSegment, *, angular: bool) -> str:
    k = math.degrees(1.0) if angular else 1.0
    if d.case is ProfileCase.NONE:
        return "– | | | | |"
    return (
        f"{_CASE_TEXT[d.case]} | {d.t1_s:.2f} | {d.t2_s:.2f} | {d.t3_s:.2f} | "
        f"{d.peak * k:.3g} | {d.waypoint_radius * k:.3g}"
    )


def segment_table_md(plan: Plan) -> str:
    """One row per segment and DOF: case (I trapezoid, II triangle), t1/t2/t3 (s), peak speed
    (m/s or deg/s) and waypoint radius (m or deg), then the total time."""
    rows = [
        "| seg | DOF | case | t1 s | t2 s | t3 s | peak m/s or °/s | WR m or ° |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in plan.segments:
        rows.append(f"| {s.from_index}→{s.to_index} | lin m | {_dof_cells(s.linear, angular=False)} |")
        rows.append(f"| | ang ° | {_dof_cells(s.angular, angular=True)} |")
    saturated = int(plan.samples.saturated.sum())
    sat = f", **{saturated} saturated samples**" if saturated else ", no saturation"
    rows.append("")
    rows.append(
        f"**Total time {plan.duration_s:.2f} s** ({plan.mode.value} mode, "
        f"{len(plan.waypoints)} waypoints, max |duty| {plan.max_abs_duty:.2f}{sat})"
    )
    return "\n".join(rows)


def waypoint_table_md(
    waypoints: Sequence[tuple[float, float, float]], selected: int | None
) -> str:
    """Waypoints as (x m, y m, heading deg) rows; the selected row is bold."""
    if not waypoints:
        return "_No waypoints: click the ground to add one, or load a preset._"
    rows = ["| # | x m | y m | heading ° |", "|---|---|---|---|"]
    for i, (x, y, h) in enumerate(waypoints):
        cells = f"{i} | {x:.3f} | {y:.3f} | {h:.1f}"
        if i == selected:
            cells = " | ".join(f"**{c.strip()}**" for c in cells.split("|"))
        rows.append(f"| {cells} |")
    return "\n".join(rows)


def _fmt_opt(value: float | None, fmt: str, unit: str) -> str:
    return "–" if value is None else f"{value:{fmt}} {unit}"


def clock_hms(t_s: float) -> str:
    """UNIX time ``t_s`` (s) as local wall-clock ``HH:MM:SS``."""
    return time.strftime("%H:%M:%S", time.localtime(t_s))


def _code(text: str) -> str:
    # A client-supplied name is shown verbatim, never as markdown.
    return "`" + text.replace("`", "'") + "`"


def holder_text(owner: OwnerInfo) -> str:
    """``browser 2 (127.0.0.1) holds control since 10:31:02``."""
    return f"{owner.client.label} holds control since {clock_hms(owner.since_s)}"


def taken_text(taken: Takeover) -> str:
    """``Control taken by API client curl/8.5 (127.0.0.1) at 10:31:02``."""
    return f"Control taken by {taken.by.label} at {clock_hms(taken.at_s)}"


def status_md(status: ConsoleStatus, mine: bool, taken: Takeover | None = None) -> str:
    """The status block shown above the tabs: link health, controller, mode, owner. ``mine``:
    this page holds control; ``taken``: the takeover that took it from this page."""
    since = f" since {clock_hms(status.owner_since_s)}" if status.owner_since_s is not None else ""
    if status.owner is None:
        owner = "nobody (take control to operate)"
    elif mine:
        owner = f"**you**{since}"
    else:
        owner = f"{_code(status.owner)}{since} (read-only here)"
    estop = " — **E-STOPPED**" if status.estopped else ""
    pose = "–"
    if status.pose is not None:
        p = status.pose
        pose = f"({p.x_m:.3f}, {p.y_m:.3f}) m, {math.degrees(p.heading_rad):.1f}°"
    lines = [
        f"**Link** {status.link} · RTT {_fmt_opt(status.rtt_ms, '.1f', 'ms')} · "
        f"CRC errors {status.crc_errors} · frames {status.frames_sent}/{status.frames_received}",
        f"**Controller** {status.controller or '–'} · **mode** {status.mode}{estop}",
        f"**Pose** {pose} · **owner** {owner}",
    ]
    if taken is not None and not mine:
        lines.append(f"**Control taken by {_code(taken.by.label)} at {clock_hms(taken.at_s)}**")
    if status.message:
        lines.append(f"_{status.message}_")
    return "  \n".join(lines)


def progress_text(elapsed_s: float, planned_s: float) -> tuple[float, str]:
    """Progress bar value (0–100) and an "elapsed / remaining" caption."""
    if planned_s <= 0.0 or not math.isfinite(planned_s):
        return 100.0, f"elapsed {elapsed_s:.1f} s"
    frac = min(max(elapsed_s / planned_s, 0.0), 1.0)
    remaining = max(planned_s - elapsed_s, 0.0)
    return 100.0 * frac, f"elapsed {elapsed_s:.1f} s · remaining {remaining:.1f} s of {planned_s:.1f} s"


_UNITS = {"_m": "m", "_mm": "mm", "_deg": "°", "_rad": "rad", "_s": "s", "_m_s": "m/s", "_pct": "%"}


def metric_label(key: str) -> tuple[str, str]:
    """``final_position_error_m`` → ("final position error", "m"): the unit comes from the suffix."""
    for suffix in sorted(_UNITS, key=len, reverse=True):
        if key.endswith(suffix):
            return key[: -len(suffix)].replace("_", " "), _UNITS[suffix]
    return key.replace("_", " "), ""


#: Metrics already shown as the duration rows of the summary.
_SHOWN_AS_DURATION = frozenset({"duration_s", "planned_duration_s", "planned_s"})


def _metric_value(key: str, value: float) -> str:
    unit = metric_label(key)[1]
    if unit == "rad":
        return f"{math.degrees(value):.2f} °"
    if unit == "m" and key.endswith("error_m"):
        return f"{value * 1000.0:.1f} mm"
    if key in ("samples", "lost_samples", "sample_gaps"):
        return f"{value:.0f}"
    return f"{value:.4g} {unit}".rstrip()


def is_jog(run: RunSummary) -> bool:
    """A jog session: driven by hand, so it has no plan and no error against one."""
    return run.kind == "jog"


def _summary_rows(run: RunSummary) -> list[tuple[str, str]]:
    rows = [("status", run.status), ("duration", _fmt_opt(run.duration_s, ".2f", "s"))]
    if not is_jog(run):
        rows.append(("planned", _fmt_opt(run.planned_s, ".2f", "s")))
        if run.duration_s is not None and run.planned_s:
            rows.append(("duration − plan", f"{run.duration_s - run.planned_s:+.2f} s"))
    for key in sorted(set(run.metrics) - _SHOWN_AS_DURATION):
        if is_jog(run) and "error" in key:  # measured against the jog's own pose: meaningless
            continue
        rows.append((metric_label(key)[0], _metric_value(key, run.metrics[key])))
    return rows


def metrics_md(run: RunSummary) -> str:
    """The finished run's metrics table (duration vs plan, errors, RMS)."""
    title = f"**Run #{run.run_id}** ({run.kind}, {run.path_name or 'unsaved path'})"
    rows = [title, "", "| | |", "|---|---|"]
    rows += [f"| {k} | {v} |" for k, v in _summary_rows(run)]
    return "\n".join(rows)


def metrics_summary_md(run: RunSummary) -> str:
    """Two lines for the Run tab: outcome and duration vs plan, then the error metrics."""
    m = run.metrics
    timing = _fmt_opt(run.duration_s, ".2f", "s")
    if run.duration_s is not None and run.planned_s:
        timing += f" (plan {run.planned_s:.2f} s, {run.duration_s - run.planned_s:+.2f} s)"
    parts = []
    if "final_position_error_m" in m:
        final = f"final error **{m['final_position_error_m'] * 1000.0:.1f} mm**"
        if "final_heading_error_deg" in m:
            final += f", {m['final_heading_error_deg']:.2f}°"
        parts.append(final)
    for key, label in (("rms_position_error_m", "RMS"), ("max_position_error_m", "max")):
        if key in m:
            parts.append(f"{label} {m[key] * 1000.0:.1f} mm")
    head = f"**Run #{run.run_id}** {run.kind} · **{run.status}** · {timing}"
    return head + ("  \n" + " · ".join(parts) if parts else "")


def metrics_compare_md(a: RunSummary, b: RunSummary, colours: tuple[str, str] | None = None) -> str:
    """Two runs' metrics side by side (rows present in either run); ``colours`` (CSS colours
    of each run's line on the canvas) put the legend's swatch in the column headers."""
    ra, rb = dict(_summary_rows(a)), dict(_summary_rows(b))
    keys = list(ra) + [k for k in rb if k not in ra]
    sw = [f'<span style="color:{c}">■</span> ' for c in colours] if colours else ["", ""]
    rows = [f"| | {sw[0]}run #{a.run_id} | {sw[1]}run #{b.run_id} |", "|---|---|---|"]
    rows += [f"| {k} | {ra.get(k, '–')} | {rb.get(k, '–')} |" for k in keys]
    return "\n".join(rows)


def _when(ts: float) -> str:
    return time.strftime("%m-%d %H:%M", time.localtime(ts))


def run_option(run: RunSummary) -> str:
    """Dropdown label of a run: ``#12 run 05-01 14:03 L-path (completed)``."""
    return f"#{run.run_id} {run.kind} {_when(run.started_at)} {run.path_name or '-'} ({run.status})"


def runs_table_md(runs: Sequence[RunSummary], limit: int = 12) -> str:
    """The run list: plan runs (id, kind, date, path, param set, duration, final error,
    status), then jog sessions apart (id, date, duration, status: no plan, so no error)."""
    if not runs:
        return "_No runs yet._"
    plans = [r for r in runs if not is_jog(r)][:limit]
    jogs = [r for r in runs if is_jog(r)][:limit]
    out: list[str] = []
    if plans:
        out += ["| # | kind | date | path | params | s | final err | status |", "|---" * 8 + "|"]
        for r in plans:
            err = r.metrics.get("final_position_error_m")
            err_txt = "–" if err is None else f"{err * 1000.0:.0f} mm"
            out.append(
                f"| {r.run_id} | {r.kind} | {_when(r.started_at)} | {r.path_name or '–'} | "
                f"{r.param_set_id if r.param_set_id is not None else '–'} | "
                f"{_fmt_opt(r.duration_s, '.1f', '')} | {err_txt} | {_status_cell(r)} |"
            )
    else:
        out.append("_No plan runs yet._")
    if jogs:
        out += ["", "**Jog sessions**", "", "| # | date | s | status |", "|---" * 4 + "|"]
        for r in jogs:
            duration = _fmt_opt(r.duration_s, ".1f", "")
            out.append(f"| {r.run_id} | {_when(r.started_at)} | {duration} | {_status_cell(r)} |")
    return "\n".join(out)


def _status_cell(r: RunSummary) -> str:
    lost = r.metrics.get("lost_samples")  # rows the database could not store
    return r.status if not lost else f"**{r.status}** ({lost:.0f} samples lost)"


def export_links_md(run_id: int, urls: Mapping[str, str]) -> str:
    """Markdown links to a run's exports, e.g. ``{"csv": url, "mcap": url}``."""
    links = " · ".join(f"[{fmt.upper()}]({url})" for fmt, url in urls.items())
    return f"Export run #{run_id}: {links}"


def params_rows(params: MotionParams) -> list[tuple[str, float]]:
    """The edge form of a parameter set as (field, value) rows (m/s, m/s², deg/s, deg/s²)."""
    out: list[tuple[str, float]] = []
    for section, fields in params.to_json().items():
        out += [(f"{section}.{name}", value) for name, value in fields.items()]
    return out


def param_history_md(sets: Sequence[ParamSetInfo]) -> str:
    """Every stored parameter version with provenance; the active one is marked."""
    if not sets:
        return "_No parameter sets._"
    rows = ["| id | name | parent | created | provenance |", "|---|---|---|---|---|"]
    for s in sorted(sets, key=lambda p: -p.param_set_id):
        mark = " ✔" if s.active else ""
        parent = "–" if s.parent_id is None else str(s.parent_id)
        rows.append(
            f"| {s.param_set_id}{mark} | {s.name} | {parent} | {_when(s.created_at)} | {s.provenance} |"
        )
    return "\n".join(rows)


def params_diff_md(a: ParamSetInfo, b: ParamSetInfo) -> str:
    """Field-by-field diff of two parameter versions; unchanged fields are listed as equal."""
    ra, rb = dict(params_rows(a.params)), dict(params_rows(b.params))
    rows = [f"| field | #{a.param_set_id} | #{b.param_set_id} | change |", "|---|---|---|---|"]
    changed = 0
    for key, va in ra.items():
        vb = rb[key]
        if math.isclose(va, vb, rel_tol=1e-9, abs_tol=1e-12):
            continue
        changed += 1
        pct = f"{(vb - va) / va * 100.0:+.1f} %" if va else "new"
        rows.append(f"| {key} | {va:.4g} | {vb:.4g} | {pct} |")
    if not changed:
        return f"_#{a.param_set_id} and #{b.param_set_id} have identical limits._"
    return "\n".join(rows)


def jog_limits_md(limits: MotionParams, scale: float) -> str:
    """The jog limits and what full stick means at the current speed scale."""
    lin, ang = limits.linear, limits.angular
    return (
        f"**Jog limits** (full stick × scale {scale:.2f}): "
        f"{lin.max_speed * scale:.2f} m/s (max {lin.max_speed:.2f}), "
        f"{math.degrees(ang.max_speed) * scale:.0f} °/s (max {math.degrees(ang.max_speed):.0f}); "
        f"accel {lin.accel:.2f} m/s², {math.degrees(ang.accel):.0f} °/s²  \n"
        "Keys (hold): **I/K** forward/back · **J/L** left/right · **U/O** rotate left/right. "
        "Gamepad: hold **LB/RB** (dead-man), left stick moves, right stick rotates. "
        "**Space** = E-STOP."
    )
