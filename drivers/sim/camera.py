"""Simulated overhead camera (paper §VI): watches a :class:`SimulatedRobot` (or anything with
its ``true_pose()``, such as the pose the simulator process shares) and implements
:class:`omniball.drivers.pose_source.PoseSource`.

Frames are captured on a fixed schedule, ``first update + k / rate_hz``, and each is delivered
``latency_s`` after its capture with independent Gaussian noise on x, y (``sigma_m`` per axis)
and heading (``sigma_deg``; the measured heading is wrapped to (-π, π]). The camera has no
clock of its own: whoever owns the time calls ``update(now_s)``. The pose captured is the
robot's pose at that call, so for exact capture times call ``update`` at ``next_capture_s``
(``LockstepLink`` does); a call that comes later captures then, stamped with the call's time,
and frames whose slot passed entirely are dropped, as a camera that cannot keep up would.
"""

from __future__ import annotations

import math
import random
from collections import deque
from typing import NoReturn, Protocol

from omniball.drivers.pose_source import PoseSample
from omniball.drivers.sim.truth import CameraSpec
from omniball.planner.errors import InvalidParameter
from omniball.planner.state import Pose2D, wrap_angle

_SLOT_EPS_S = 1e-9  # a call within 1 ns of a slot is at that slot (float time bases)


class TruePoseSource(Protocol):
    """What the camera watches: the plant's world pose now (m, m, rad)."""

    def true_pose(self) -> Pose2D: ...


class SimulatedCamera:
    """A camera over ``robot``; see the module docstring. Seeded: same calls, same noise."""

    def __init__(
        self,
        robot: TruePoseSource,
        *,
        rate_hz: float = 30.0,
        latency_s: float = 0.05,
        sigma_m: float = 0.005,
        sigma_deg: float = 0.5,
        seed: int = 0,
    ) -> None:
        spec = CameraSpec(rate_hz=rate_hz, latency_s=latency_s, sigma_m=sigma_m, sigma_deg=sigma_deg)
        self._robot = robot
        self._period_s = 1.0 / spec.rate_hz
        self._latency_s = spec.latency_s
        self._sigma_m = spec.sigma_m
        self._sigma_rad = math.radians(spec.sigma_deg)
        self._rng = random.Random(seed)
        self._t0: float | None = None
        self._slot = 0
        self._now_s = -math.inf
        self._in_flight: deque[tuple[float, PoseSample]] = deque()
        self._delivered: list[PoseSample] = []
        self._latest: PoseSample | None = None
        self._closed = False
        self.frames_dropped = 0

    @staticmethod
    def from_spec(robot: TruePoseSource, spec: CameraSpec, *, seed: int = 0) -> SimulatedCamera:
        return SimulatedCamera(
            robot,
            rate_hz=spec.rate_hz,
            latency_s=spec.latency_s,
            sigma_m=spec.sigma_m,
            sigma_deg=spec.sigma_deg,
            seed=seed,
        )

    @property
    def next_capture_s(self) -> float | None:
        """When the next frame is due (s), None before the first ``update``."""
        if self._t0 is None:
            return None
        return self._t0 + self._slot * self._period_s

    def update(self, now_s: float) -> None:
        """Capture any frame due by ``now_s`` and deliver those whose latency has passed."""
        # One chained comparison admits the per-tick case (a finite number, not going back);
        # _refuse names the rule broken.
        try:
            ok = -math.inf < now_s < math.inf and now_s >= self._now_s
        except TypeError:
            ok = False
        if not ok:
            self._refuse(now_s)
        self._now_s = float(now_s)
        if self._closed:
            return
        if self._t0 is None:
            self._t0 = float(now_s)
        due = self._t0 + self._slot * self._period_s
        if now_s + _SLOT_EPS_S >= due:
            self._capture(now_s)
            # Skip every slot that has already passed; one capture per call at most.
            slot = math.floor((now_s + _SLOT_EPS_S - self._t0) / self._period_s) + 1
            self.frames_dropped += slot - self._slot - 1
            self._slot = slot
        while self._in_flight and self._in_flight[0][0] <= now_s + _SLOT_EPS_S:
            sample = self._in_flight.popleft()[1]
            self._delivered.append(sample)
            self._latest = sample

    def _refuse(self, now_s: object) -> NoReturn:
        if not (isinstance(now_s, int | float) and math.isfinite(now_s)):
            raise InvalidParameter("now_s", now_s, "must be a finite number")
        raise InvalidParameter("now_s", now_s, f"must not go back (last {self._now_s!r})")

    def latest(self) -> PoseSample | None:
        """The newest delivered sample; None before the first delivery or after ``close``."""
        return None if self._closed else self._latest

    def drain(self) -> list[PoseSample]:
        """Every sample delivered since the last ``drain``, oldest first."""
        out, self._delivered = self._delivered, []
        return out

    def close(self) -> None:
        """Stop capturing; ``latest`` returns None from now on. Idempotent."""
        self._closed = True
        self._in_flight.clear()

    def _capture(self, t_s: float) -> None:
        true = self._robot.true_pose()
        gauss = self._rng.gauss
        sm, sr = self._sigma_m, self._sigma_rad
        pose = Pose2D(
            true.x_m + (gauss(0.0, sm) if sm > 0.0 else 0.0),
            true.y_m + (gauss(0.0, sm) if sm > 0.0 else 0.0),
            wrap_angle(true.heading_rad + (gauss(0.0, sr) if sr > 0.0 else 0.0)),
        )
        self._in_flight.append((t_s + self._latency_s, PoseSample(float(t_s), pose)))
