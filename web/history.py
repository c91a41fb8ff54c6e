"""Undo/redo of the edited path: a bounded stack of (state before, what the edit did).

Pure Python (no viser). Every entry carries the line the page shows for it ("moved waypoint
3: heading 90.0° → 86.7°"), so undo and redo say what they undo or redo.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")

#: Undo depth; older edits are forgotten.
MAX_UNDO = 200


@dataclass(frozen=True, slots=True)
class Step(Generic[T]):
    """One recorded edit: the state before it and the operator-facing line saying what it did."""

    before: T
    label: str


class History(Generic[T]):
    """Undo and redo stacks of states. :meth:`record` clears the redo stack (a new edit
    forks the history); :meth:`undo` / :meth:`redo` swap the current state for a stored one
    and return the step's label, or None if there is nothing to undo / redo."""

    def __init__(self, depth: int = MAX_UNDO) -> None:
        if depth < 1:
            raise ValueError(f"depth = {depth!r}: must be >= 1")
        self._depth = depth
        self._undo: list[Step[T]] = []
        self._redo: list[Step[T]] = []

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    @property
    def undo_label(self) -> str | None:
        """What :meth:`undo` would undo."""
        return self._undo[-1].label if self._undo else None

    @property
    def redo_label(self) -> str | None:
        """What :meth:`redo` would redo."""
        return self._redo[-1].label if self._redo else None

    @property
    def last_before(self) -> T | None:
        """The state the newest step started from."""
        return self._undo[-1].before if self._undo else None

    def record(self, before: T, label: str) -> None:
        """Remember ``before`` (the state the edit started from) under ``label``."""
        self._undo.append(Step(before, label))
        del self._undo[: -self._depth]
        self._redo.clear()

    def relabel(self, label: str) -> None:
        """Rename the newest step (a drag learns what it did only when it ends)."""
        if self._undo:
            self._undo[-1] = Step(self._undo[-1].before, label)

    def drop_last(self) -> None:
        """Forget the newest step (a drag that ended where it started changed nothing)."""
        if self._undo:
            self._undo.pop()

    def undo(self, current: T) -> tuple[T, str] | None:
        """(the state before the newest step, its label); ``current`` becomes redoable."""
        if not self._undo:
            return None
        step = self._undo.pop()
        self._redo.append(Step(current, step.label))
        return step.before, step.label

    def redo(self, current: T) -> tuple[T, str] | None:
        """(the state the newest undone step produced, its label); ``current`` becomes undoable."""
        if not self._redo:
            return None
        step = self._redo.pop()
        self._undo.append(Step(current, step.label))
        del self._undo[: -self._depth]
        return step.before, step.label
