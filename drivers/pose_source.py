"""Where the console gets the robot's measured pose from: a camera, a motion-capture system or
the simulator. A real OpenCV overhead camera will implement :class:`PoseSource` later.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from omniball.planner.state import Pose2D


@dataclass(frozen=True, slots=True)
class PoseSample:
    """One measured pose. ``t_s``: when the image was captured, on the source's clock (s);
    ``pose``: world pose (m, m, rad; heading wrapped to (-π, π])."""

    t_s: float
    pose: Pose2D


class PoseSource(Protocol):
    """A measured-pose stream.

    ``latest()`` returns the newest delivered sample, or None while there is none (before the
    first delivery, or after ``close()``). A sample is never withdrawn for being old: whether
    it is stale is the caller's judgement, from ``t_s``.
    """

    def latest(self) -> PoseSample | None: ...

    def close(self) -> None: ...
