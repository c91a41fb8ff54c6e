"""Closed-loop tracking of a plan: feedforward from the plan plus PI feedback on the pose error.

Each control step (the caller owns the clock and passes ``now_s``):

1. **Latency compensation.** The newest measured pose was captured at ``measured_t_s``
   (``latency_s`` more for a source whose stamps are late); it is carried forward to ``now_s``
   with the body twists commanded since (each setpoint interval at the mean of its two ends,
   as the robot ramps between them), with ``state.propagate``.
2. **Error.** World-frame error ``e = p_ref(now) − p̂`` and heading error ``wrap(θ_ref − θ̂)``.
3. **Command.** Feedforward: the plan's world velocity rotated into the *measured* body frame
   (so a heading error does not bend the path) and its yaw rate. Feedback:
   ``R(−θ̂)·(kp·e + ki·∫e dt)`` and ``kp_ang·eθ + ki_ang·∫eθ dt``; the integral is kept in the
   world frame, so it does not smear while the robot turns.
4. **Limits.** The sum goes through ``omniball.planner.limiter.limit_twist`` (accel while speeding up,
   decel while slowing down, max speeds) and ``geometry.mix`` (common desaturation).
5. **Anti-windup.** When the limiter or the mixer changed the command, an integral component
   integrates only if that shrinks it (conditional integration); each integral's contribution
   is also clamped (``MAX_INTEGRAL_M_S``, ``MAX_INTEGRAL_RAD_S``).

Pure: no clock, no I/O. The state is an immutable :class:`TrackerState`, returned anew each step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import DriveGeometry, mix
from omniball.planner.limiter import limit_twist
from omniball.planner.params import MotionParams, require_finite
from omniball.planner.plan import Plan
from omniball.planner.state import Pose2D, Twist2D, propagate, wrap_angle

MAX_INTEGRAL_M_S = 0.25
"""Largest speed (m/s) the linear integral may add."""
MAX_INTEGRAL_RAD_S = 0.5
"""Largest yaw rate (rad/s) the angular integral may add."""
_REST = Twist2D(0.0, 0.0, 0.0)
_GAIN_KEYS = ("kp_lin_1_s", "ki_lin_1_s2", "kp_ang_1_s", "ki_ang_1_s2")


@dataclass(frozen=True, slots=True)
class TrackingGains:
    """PI gains: linear kp (1/s) and ki (1/s²) on the position error (m), angular kp (1/s)
    and ki (1/s²) on the heading error (rad). All within [0, 50]; zeros give open loop."""

    kp_lin_1_s: float = 2.0
    ki_lin_1_s2: float = 0.5
    kp_ang_1_s: float = 2.5
    ki_ang_1_s2: float = 0.8

    def __post_init__(self) -> None:
        for key in _GAIN_KEYS:
            v = require_finite(f"tracking.{key}", getattr(self, key))
            if not 0.0 <= v <= 50.0:
                raise InvalidParameter(f"tracking.{key}", v, "must be within [0, 50]")

    def to_json(self) -> dict[str, float]:
        return {key: float(getattr(self, key)) for key in _GAIN_KEYS}

    @staticmethod
    def from_json(data: object) -> TrackingGains:
        """Parse ``{"kp_lin_1_s", "ki_lin_1_s2", "kp_ang_1_s", "ki_ang_1_s2"}`` (all required)."""
        if not isinstance(data, Mapping):
            raise InvalidParameter("tracking", data, "must be an object")
        for k in data:
            if k not in _GAIN_KEYS:
                expected = f"unknown field; expected {list(_GAIN_KEYS)}"
                raise InvalidParameter(f"tracking.{k}", data[k], expected)
        for k in _GAIN_KEYS:
            if k not in data:
                raise InvalidParameter(f"tracking.{k}", None, "is required")
        return TrackingGains(**{k: data[k] for k in _GAIN_KEYS})


@dataclass(frozen=True, slots=True)
class Reference:
    """The plan at one instant: world pose (m, m, rad) and world velocity (m/s) and yaw rate (rad/s)."""

    x_m: float
    y_m: float
    heading_rad: float
    vx_world_m_s: float
    vy_world_m_s: float
    wz_rad_s: float


def reference_at(plan: Plan, t_s: float) -> Reference:
    """The plan at ``t_s`` (linear interpolation between samples); after its end, the last
    waypoint at rest; before its start, the first."""
    smp = plan.samples
    if t_s >= plan.duration_s:
        return Reference(float(smp.x_m[-1]), float(smp.y_m[-1]), float(smp.heading_rad[-1]), 0.0, 0.0, 0.0)
    t = max(float(t_s), 0.0)
    ts = smp.t_s
    i = min(int(np.searchsorted(ts, t, side="right")) - 1, ts.shape[0] - 2)
    f = (t - float(ts[i])) / float(ts[i + 1] - ts[i])

    def at(a: np.ndarray) -> float:  # type: ignore[type-arg]
        return float(a[i] + f * (a[i + 1] - a[i]))

    pose = (at(smp.x_m), at(smp.y_m), at(smp.heading_rad))
    return Reference(*pose, at(smp.vx_world_m_s), at(smp.vy_world_m_s), at(smp.wz_rad_s))


@dataclass(frozen=True, slots=True)
class TrackerState:
    """The last command sent, the world-frame error integrals (m·s, m·s, rad·s) and the recent
    commands ``(t_s, vx, vy, wz)``, oldest first, for latency compensation."""

    command: Twist2D = _REST
    integral_x: float = 0.0
    integral_y: float = 0.0
    integral_th: float = 0.0
    history: tuple[tuple[float, float, float, float], ...] = ()


@dataclass(frozen=True, slots=True)
class TrackingOutput:
    """One step: the body twist sent (m/s, m/s, rad/s) and its duty; whether the mixer
    saturated or the limiter cut the command; the predicted pose (None without a fresh
    measurement) and the body-frame error (m, m, rad) fed back."""

    twist: Twist2D
    duty: tuple[float, ...]
    saturated: bool
    limited: bool
    predicted: Pose2D | None
    error_body: tuple[float, float, float]


def predict_pose(
    measured: Pose2D,
    measured_t_s: float,
    history: tuple[tuple[float, float, float, float], ...],
    now_s: float,
    latency_s: float = 0.0,
) -> Pose2D:
    """``measured`` (captured at ``measured_t_s − latency_s``) carried forward to ``now_s``
    with the commands in ``history``: command k, sent at t_k, is the speed the robot ramps to
    by t_(k+1), so the interval runs at the mean of commands k−1 and k; the last command
    holds until ``now_s``."""
    pose = measured
    t = measured_t_s - latency_s
    # The oldest command's predecessor is unknown: it counts as held (the history keeps two
    # steps before the measurement, so this only matters at the very start).
    prev = history[0][1:] if history else (0.0, 0.0, 0.0)
    for k, (tk, vx, vy, wz) in enumerate(history):
        t_next = history[k + 1][0] if k + 1 < len(history) else now_s
        lo, hi = max(t, tk), min(now_s, t_next)
        if hi > lo:
            mean = Twist2D(0.5 * (prev[0] + vx), 0.5 * (prev[1] + vy), 0.5 * (prev[2] + wz))
            pose = propagate(pose, mean, hi - lo)
        prev = (vx, vy, wz)
    return pose


def track_step(
    state: TrackerState,
    *,
    now_s: float,
    dt_s: float,
    reference: Reference,
    feedforward: Reference,
    measured: Pose2D | None,
    measured_t_s: float,
    gains: TrackingGains,
    limits: MotionParams,
    geometry: DriveGeometry,
    latency_s: float = 0.0,
    max_age_s: float = 0.5,
    compensate_latency: bool = True,
) -> tuple[TrackerState, TrackingOutput]:
    """One control step of ``dt_s``: the command to send now (see the module doc).

    ``reference`` is the plan at ``now_s`` (the error's target), ``feedforward`` the plan at
    the end of this step (the speed to reach by then). A measurement older than ``max_age_s``
    (or None) gives feedforward and the held integral only. ``compensate_latency=False`` uses
    the measurement as if it were taken now (for comparison only).
    """
    fresh = measured is not None and now_s - (measured_t_s - latency_s) <= max_age_s
    ix, iy, ith = state.integral_x, state.integral_y, state.integral_th
    ex = ey = eth = 0.0
    predicted = None
    if measured is not None and fresh:
        predicted = (
            predict_pose(measured, measured_t_s, state.history, now_s, latency_s)
            if compensate_latency
            else measured
        )
        ex, ey = reference.x_m - predicted.x_m, reference.y_m - predicted.y_m
        eth = wrap_angle(reference.heading_rad - predicted.heading_rad)
        heading = predicted.heading_rad
    else:
        heading = reference.heading_rad
    new_i = (ix + ex * dt_s, iy + ey * dt_s, ith + eth * dt_s)
    c, s = math.cos(heading), math.sin(heading)

    def command(i: tuple[float, float, float]) -> Twist2D:
        fx = gains.kp_lin_1_s * ex + _clamp(gains.ki_lin_1_s2 * i[0], MAX_INTEGRAL_M_S)
        fy = gains.kp_lin_1_s * ey + _clamp(gains.ki_lin_1_s2 * i[1], MAX_INTEGRAL_M_S)
        wx, wy = feedforward.vx_world_m_s + fx, feedforward.vy_world_m_s + fy
        fw = gains.kp_ang_1_s * eth + _clamp(gains.ki_ang_1_s2 * i[2], MAX_INTEGRAL_RAD_S)
        w = feedforward.wz_rad_s + fw
        return Twist2D(c * wx + s * wy, -s * wx + c * wy, w)

    target = command(new_i)
    limited = limit_twist(state.command, target, limits, dt_s)
    vx, vy, wz = _tw(limited)
    mixed = mix(geometry, np.array([vx]), np.array([vy]), np.array([wz]))
    scale = float(mixed.scale[0])
    saturated = bool(mixed.saturated[0])
    sent = Twist2D(limited.vx_m_s * scale, limited.vy_m_s * scale, limited.wz_rad_s * scale)
    cut = saturated or _differs(limited, target)
    old = (ix, iy, ith)
    if not fresh:
        new_i = old
    elif cut:
        # Conditional integration: a component keeps its new value only if that shrinks it.
        new_i = (_shrink(new_i[0], ix), _shrink(new_i[1], iy), _shrink(new_i[2], ith))
    lin_cap = MAX_INTEGRAL_M_S / gains.ki_lin_1_s2 if gains.ki_lin_1_s2 > 0.0 else math.inf
    ang_cap = MAX_INTEGRAL_RAD_S / gains.ki_ang_1_s2 if gains.ki_ang_1_s2 > 0.0 else math.inf
    new_i = (_clamp(new_i[0], lin_cap), _clamp(new_i[1], lin_cap), _clamp(new_i[2], ang_cap))
    # Keep the commands a later measurement (never older than this one) may need.
    since = (measured_t_s - latency_s if fresh else now_s - max_age_s) - 2.0 * dt_s
    history = (*[h for h in state.history if h[0] >= since], (now_s, *_tw(sent)))
    new_state = TrackerState(sent, new_i[0], new_i[1], new_i[2], history)
    ebx, eby = c * ex + s * ey, -s * ex + c * ey
    duty = tuple(float(d) for d in mixed.duty[0])
    return new_state, TrackingOutput(sent, duty, saturated, cut, predicted, (ebx, eby, eth))


def _shrink(new: float, old: float) -> float:
    return new if abs(new) < abs(old) else old


def _clamp(v: float, lim: float) -> float:
    return lim if v > lim else (-lim if v < -lim else v)


def _differs(a: Twist2D, b: Twist2D) -> bool:
    return abs(a.vx_m_s - b.vx_m_s) + abs(a.vy_m_s - b.vy_m_s) + abs(a.wz_rad_s - b.wz_rad_s) > 1e-9


def _tw(t: Twist2D) -> tuple[float, float, float]:
    return (t.vx_m_s, t.vy_m_s, t.wz_rad_s)
