"""The coupling between a controller emulator and the physics it drives: the ``Plant``
protocol, ``step_plant`` (how every emulator holds a duty for a span) and ``NullPlant``, a
trivial plant for tests. Shared by the omniball firmware emulator and the RoboClaw emulator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

from omniball.drivers.protocol import MAX_MOTORS

MAX_SUBSTEP_S = 0.001
"""Longest single plant.step; step_plant splits longer spans into equal sub-steps."""


class Plant(Protocol):
    """The physical system driven by the controller's duty outputs."""

    @property
    def motor_count(self) -> int: ...

    def step(self, duty: Sequence[float], dt_s: float) -> None:
        """Advance the physics by dt_s seconds with duty in [-1, 1] per motor."""
        ...

    def encoder_counts(self) -> tuple[int, ...]:
        """Cumulative encoder counts per motor."""
        ...


class NullPlant:
    """Integrates duty into fake encoder counts: full duty = counts_per_s_at_full_duty."""

    def __init__(self, motor_count: int = 4, *, counts_per_s_at_full_duty: float = 10_000.0):
        if not (isinstance(motor_count, int) and 1 <= motor_count <= MAX_MOTORS):
            raise ValueError(f"motor_count={motor_count!r}: must be an int in 1..{MAX_MOTORS}")
        cps = counts_per_s_at_full_duty
        if not (math.isfinite(cps) and cps > 0):
            raise ValueError(f"counts_per_s_at_full_duty={cps!r}: must be > 0 and finite")
        self._n = motor_count
        self._cps = float(cps)
        self._pos = [0.0] * motor_count

    @property
    def motor_count(self) -> int:
        return self._n

    def step(self, duty: Sequence[float], dt_s: float) -> None:
        for i, d in enumerate(duty):
            self._pos[i] += d * self._cps * dt_s

    def encoder_counts(self) -> tuple[int, ...]:
        return tuple(round(p) for p in self._pos)


def step_plant(plant: Plant, duty: Sequence[float], span_s: float) -> None:
    """Drive ``plant`` with ``duty`` for ``span_s`` seconds in equal sub-steps of at most
    MAX_SUBSTEP_S: the plant coupling every controller emulator shares. A plant whose
    ``step`` is exact for a span of any length (class attribute ``steps_any_span = True``,
    e.g. the event-driven SimulatedRobot) gets the whole span, between two duty changes or
    observations, in one call."""
    if getattr(plant, "steps_any_span", False):
        plant.step(duty, span_s)
        return
    steps = max(1, math.ceil(span_s / MAX_SUBSTEP_S - 1e-9))
    for _ in range(steps):
        plant.step(duty, span_s / steps)
