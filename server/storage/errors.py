"""Exceptions raised by the storage layer. Every error says what was wrong and which rule broke."""

from __future__ import annotations


class StorageError(Exception):
    """Base class of every storage error (also wraps unexpected ``sqlite3.Error``)."""


class NotFound(StorageError):
    """A record referenced by id does not exist. ``kind`` is the record type, e.g. ``"run"``."""

    def __init__(self, kind: str, id: object) -> None:
        self.kind = kind
        self.id = id
        super().__init__(f"{kind} {id!r} not found")


class Conflict(StorageError):
    """The request contradicts the stored state (a second running run, deleting an active set)."""


class InvalidRecord(StorageError, ValueError):
    """A value entering the storage layer breaks a rule.

    ``field`` is a dotted path such as ``name``, ``params.linear.accel_m_s2`` or ``waypoints[2]``.
    """

    def __init__(self, field: str, value: object, rule: str) -> None:
        self.field = field
        self.value = value
        self.rule = rule
        shown = repr(value)
        if len(shown) > 120:
            shown = shown[:117] + "..."
        super().__init__(f"{field} = {shown}: {rule}")
