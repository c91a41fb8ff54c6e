"""The operator's jog input as the control loop holds it: the target twist, the dead-man on
its receive stamp, the end of an idle jog, and the arena bound on the jog command."""

from __future__ import annotations

import math
from collections.abc import Callable

from omniball.drivers.pose_source import PoseSample
from omniball.planner.arena import DECEL_HEADROOM, REACTION_S, Arena, bound_twist
from omniball.planner.params import DofLimits, MotionParams
from omniball.planner.state import Pose2D, Twist2D, propagate

JOG_DEADMAN_S = 0.2
"""Jog input older than this (from its receive stamp) stops the robot: the command steps to zero,
on the first tick after, so at most 0.21 s after the last message was received at 100 Hz: inside
the 0.25 s promised from the last message sent, leaving 40 ms for delivery (the page sends at
20 Hz, so four lost messages in a row stop it). It steps to zero as an e-stop's zero duty does
but without latching, so the robot stops at the deceleration its drive gives with zero duty (the
hardest stop there is), not at the ordinary decel ramp."""
JOG_IDLE_END_S = 2.0
"""A jog at rest with no input for this long (s) ends."""
MAX_POSE_AGE_S = 0.3
"""The arena bound carries a measured pose forward by its age, up to this (s)."""
_ZERO = Twist2D(0.0, 0.0, 0.0)


class JogInput:
    """The jog input of the active session. Not locked: the loop calls it under its own lock.
    ``limits`` scale the normalised input (max speeds in m/s and rad/s)."""

    def __init__(self, limits: MotionParams) -> None:
        self.limits = limits
        self.target = _ZERO
        self.last_msg_s = -math.inf
        self._zero_since: float | None = None
        #: Set when a jog from rest asks for motion; cleared by :meth:`note_write`.
        self._probe = False
        self._writes: list[float] = []

    def begin(self) -> None:
        self._zero_since = None

    def set(self, vx: float, vy: float, wz: float, received_s: float | None, now: float) -> None:
        """The normalised input (each in [-1, 1]; the linear part clipped to the unit disc),
        received at ``received_s`` (None or a future stamp: ``now``)."""
        n = math.hypot(vx, vy)
        if n > 1.0:
            vx, vy = vx / n, vy / n
        wz = max(-1.0, min(1.0, wz))
        lim = self.limits
        was_zero = self.target == _ZERO
        v_max, w_max = lim.linear.max_speed, lim.angular.max_speed
        self.target = Twist2D(vx * v_max, vy * v_max, wz * w_max)
        self.last_msg_s = now if received_s is None else min(received_s, now)
        if was_zero and self.target != _ZERO:
            self._probe = True

    def release(self) -> None:
        """Stop now, as the dead-man does."""
        self.target = _ZERO
        self.last_msg_s = -math.inf

    def quiet(self, now: float) -> bool:
        """The operator's input is gone (older than JOG_DEADMAN_S)."""
        return now - self.last_msg_s > JOG_DEADMAN_S

    def idle_too_long(self, moving: bool, quiet: bool, now: float) -> bool:
        """True once the command has been zero with no input for JOG_IDLE_END_S."""
        if moving or not quiet:
            self._zero_since = None
        elif self._zero_since is None:
            self._zero_since = now
        elif now - self._zero_since > JOG_IDLE_END_S:
            return True
        return False

    def note_write(self, duty: tuple[float, ...], clock: Callable[[], float]) -> None:
        """Latency probe for the benchmark: when (on ``clock``) a jog from rest first reaches
        the wire."""
        if self._probe and any(d != 0.0 for d in duty):
            self._probe = False
            self._writes.append(clock())
            del self._writes[:-1000]

    def write_times_s(self) -> list[float]:
        """Clock times (s) at which a jog from rest first wrote a non-zero setpoint."""
        return list(self._writes)

    def params(self, run: MotionParams) -> MotionParams:
        """The jog's limits: its own max speeds with the accel and decel of ``run``."""
        lim = self.limits
        return MotionParams(
            linear=DofLimits(lim.linear.max_speed, run.linear.accel, run.linear.decel),
            angular=DofLimits(lim.angular.max_speed, run.angular.accel, run.angular.decel),
        )


def arena_bound(
    cmd: Twist2D,
    sample: PoseSample | None,
    estimate: Pose2D,
    now: float,
    arena: Arena,
    radius_m: float,
    params: MotionParams,
    period_s: float,
) -> Twist2D:
    """``cmd`` bounded at the arena's walls (``omniball.planner.arena.bound_twist``: decel limit
    times DECEL_HEADROOM, ``radius_m`` off the boundary, REACTION_S) on the measured pose carried
    forward over its age (up to MAX_POSE_AGE_S) with ``cmd``; without one, on ``estimate``."""
    if sample is not None:
        pose = propagate(sample.pose, cmd, min(max(now - sample.t_s, 0.0), MAX_POSE_AGE_S))
    else:
        pose = estimate
    decel = DECEL_HEADROOM * params.linear.decel
    return bound_twist(pose, cmd, arena, radius_m, decel, period_s, REACTION_S)
