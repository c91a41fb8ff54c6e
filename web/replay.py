"""Replay of a stored run (pure): the planned and measured pose at any time of its trace, the
playback clock (speed, loop), the waypoint stops to step to, and the colour legend."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from omniball.planner.state import Pose2D
from omniball.web.service import RunTrace

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ReplayFrame:
    """Poses at time ``t_s`` (s since the run started); headings in rad."""

    t_s: float
    planned: Pose2D
    measured: Pose2D


def trace_duration_s(trace: RunTrace) -> float:
    """Length of the trace (s); 0 for an empty or one-sample trace."""
    return float(trace.t[-1] - trace.t[0]) if trace.t.size > 1 else 0.0


def _at(t: FloatArray, t_s: float, x: FloatArray, y: FloatArray, th: FloatArray) -> Pose2D:
    # Headings are interpolated unwrapped so a ±π crossing does not spin the model.
    return Pose2D(
        float(np.interp(t_s, t, x)), float(np.interp(t_s, t, y)), float(np.interp(t_s, t, np.unwrap(th)))
    )


def frame_at(trace: RunTrace, t_s: float) -> ReplayFrame:
    """Planned and measured pose at ``t_s`` after the first sample, clamped to the trace."""
    if trace.t.size == 0:
        zero = Pose2D(0.0, 0.0, 0.0)
        return ReplayFrame(0.0, zero, zero)
    t_rel = min(max(float(t_s), 0.0), trace_duration_s(trace))
    t_abs = float(trace.t[0]) + t_rel
    return ReplayFrame(
        t_rel,
        _at(trace.t, t_abs, trace.planned_x, trace.planned_y, trace.planned_theta),
        _at(trace.t, t_abs, trace.measured_x, trace.measured_y, trace.measured_theta),
    )


def planned_xy(trace: RunTrace) -> FloatArray:
    """(N, 2) planned positions (m)."""
    return np.column_stack([trace.planned_x, trace.planned_y]).astype(np.float64)


def measured_xy(trace: RunTrace) -> FloatArray:
    """(N, 2) measured positions (m), NaN samples dropped."""
    xy = np.column_stack([trace.measured_x, trace.measured_y]).astype(np.float64)
    return xy[np.isfinite(xy).all(axis=1)]


#: Replay speeds offered (× real time).
SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
#: A planned stop is a local minimum of the normalised planned speed below this fraction.
_REST_FRACTION = 0.05
#: Two stops closer than this (s) are one.
_MIN_STOP_GAP_S = 0.2


def speed_label(speed: float) -> str:
    """``0.25×``, ``1×``, ``8×``."""
    return f"{speed:g}×"


SPEED_BY_LABEL = {speed_label(s): s for s in SPEEDS}


def advance(t_s: float, dt_s: float, speed: float, duration_s: float, loop: bool) -> tuple[float, bool]:
    """Replay time after ``dt_s`` of wall time at ``speed``: (new time, still playing). At the
    end it stops there, or with ``loop`` wraps round to the start."""
    t = t_s + dt_s * speed
    if duration_s <= 0.0:
        return 0.0, False
    if t < duration_s:
        return t, True
    return (math.fmod(t, duration_s), True) if loop else (duration_s, False)


def waypoint_times(trace: RunTrace) -> FloatArray:
    """Times (s after the first sample) the plan comes to rest at a waypoint, and the end.

    A stop is a local minimum of the planned speed (linear and angular, each relative to its
    peak) below 5 % of the peak, after the plan has moved; in blend mode the plan does not
    stop on the way, so only the end is left.
    """
    n = trace.t.size
    if n < 2:
        return np.zeros(0)
    t = np.asarray(trace.t, dtype=np.float64) - float(trace.t[0])
    dt = np.maximum(np.diff(t), 1e-9)
    v = np.hypot(np.diff(trace.planned_x), np.diff(trace.planned_y)) / dt
    w = np.abs(np.diff(np.unwrap(trace.planned_theta))) / dt
    speed = np.zeros_like(v)
    for x in (v, w):
        if x.size and x.max() > 0:
            speed = speed + x / x.max()
    moving = np.flatnonzero(speed > _REST_FRACTION)
    stops: list[float] = []
    if moving.size:
        first = int(moving[0])
        for i in range(first + 1, speed.size - 1):
            if speed[i] <= _REST_FRACTION and speed[i] < speed[i - 1] and speed[i] <= speed[i + 1]:
                ts = float(t[i + 1])
                if not stops or ts - stops[-1] >= _MIN_STOP_GAP_S:
                    stops.append(ts)
    end = float(t[-1])
    if not stops or end - stops[-1] >= _MIN_STOP_GAP_S:
        stops.append(end)
    return np.array(stops, dtype=np.float64)


def next_waypoint_time(times: FloatArray, t_s: float) -> float:
    """The first waypoint time after ``t_s`` (the last one if none is after it)."""
    later = times[times > t_s + 1e-6]
    if later.size:
        return float(later[0])
    return float(times[-1]) if times.size else 0.0


def step_to_next(times: FloatArray, t_s: float, step_s: float, end_s: float) -> float:
    """Where *Next waypoint* puts a slider of step ``step_s`` showing ``t_s``: the next stop
    more than half a step after it, rounded up to the step (so the slider reaches it),
    at most ``end_s``."""
    target = next_waypoint_time(times, t_s + 0.5 * step_s)
    return min(math.ceil(target / step_s - 1e-9) * step_s, end_s)


def stops_passed(times: FloatArray, t_s: float, step_s: float) -> int:
    """How many stops a slider of step ``step_s`` showing ``t_s`` has reached."""
    return int((times <= t_s + 0.5 * step_s).sum())


@dataclass(frozen=True, slots=True)
class LegendEntry:
    """One line of a colour legend: what is drawn, its RGB colour."""

    label: str
    colour: tuple[int, int, int]

    @property
    def hex(self) -> str:
        return "#{:02x}{:02x}{:02x}".format(*self.colour)


def replay_legend(
    run_id: int, overlay_id: int | None, colours: dict[str, tuple[int, int, int]], jog: bool = False
) -> tuple[LegendEntry, ...]:
    """The legend of a replay: ``colours`` maps ``planned``, ``measured``, ``overlay`` to RGB.
    A jog session has no plan, so no planned line."""
    entries = [] if jog else [LegendEntry(f"planned, run #{run_id}", colours["planned"])]
    entries.append(LegendEntry(f"measured, run #{run_id}", colours["measured"]))
    if overlay_id is not None:
        entries.append(LegendEntry(f"measured, run #{overlay_id} (overlay)", colours["overlay"]))
    return tuple(entries)


def swatch_md(entry: LegendEntry) -> str:
    """A colour square before the label (raw HTML: viser's markdown renders it)."""
    return f'<span style="color:{entry.hex}">■</span> {entry.label}'
