"""The control loop's states and the snapshot it reports: the vocabulary its hosts, the
console and the control channel share (no threads, no I/O here)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from omniball.planner.state import Pose2D, Twist2D


class LoopMode(StrEnum):
    IDLE = "idle"
    RUN = "run"
    JOG = "jog"
    ABORTING = "aborting"


class EndStatus(StrEnum):
    COMPLETED = "completed"
    ABORTED = "aborted"
    ESTOPPED = "estopped"
    FAULTED = "faulted"


class LoopBusy(Exception):
    """A run or jog is active, or the robot is e-stopped."""


@dataclass(frozen=True, slots=True)
class LoopSnapshot:
    """What the loop is doing now. Times in s, poses in m and rad, duty in [-1, 1]."""

    mode: LoopMode
    estopped: bool
    run_id: int | None
    run_kind: str | None
    elapsed_s: float
    planned_s: float
    planned_pose: Pose2D | None
    measured_pose: Pose2D | None
    command: Twist2D
    duty: tuple[float, ...]
    tick: int
    last_fault: str | None
