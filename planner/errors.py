"""Exceptions raised by the planner. Every error names the offending field, its value and the rule."""

from __future__ import annotations


class PlannerError(Exception):
    """Base class of every planner error."""


class InvalidParameter(PlannerError, ValueError):
    """A value entering the planner breaks a rule.

    ``field`` is a dotted path such as ``linear.accel_m_s2`` or ``waypoints[2].x_m``.
    """

    def __init__(self, field: str, value: object, rule: str) -> None:
        self.field = field
        self.value = value
        self.rule = rule
        super().__init__(f"{field} = {value!r}: {rule}")


class InfeasibleProfile(PlannerError):
    """A profile cannot meet its constraints (for example a duration shorter than the minimum)."""
