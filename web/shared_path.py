"""The path every browser sees: waypoints, selection, waypoint mode, the saved path it came
from, and the throttled preview plan. Thread-safe; no viser, so it is unit-tested directly."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from omniball.planner.errors import PlannerError
from omniball.planner.plan import Plan, WaypointMode
from omniball.planner.waypoints import Waypoint
from omniball.web.editing import WaypointList
from omniball.web.service import PathInfo, ServiceError

#: Minimum time between two preview replans while a waypoint is dragged (s).
REPLAN_MIN_INTERVAL_S = 0.12
NO_PLAN = "add at least 2 waypoints to see the profile"

Planner = Callable[[Sequence[Waypoint], WaypointMode], Plan]


@dataclass(frozen=True, slots=True)
class PathSnapshot:
    """The shared editing state as the panels show it."""

    waypoints: tuple[Waypoint, ...]
    selected: int | None
    mode: WaypointMode
    can_undo: bool
    path: PathInfo | None
    can_redo: bool = False
    #: What Undo / Redo would undo / redo ("moved waypoint 3: heading 90.0° → 86.7°").
    undo_label: str | None = None
    redo_label: str | None = None
    #: The newest edit, undo or redo, as the Path tab shows it.
    last_line: str | None = None


@dataclass(frozen=True, slots=True)
class PlanResult:
    """The current preview: a plan, or the reason there is none."""

    plan: Plan | None
    error: str | None


class Keep:
    """Marker: leave the loaded-path reference as it is."""


KEEP = Keep()


class SharedPath:
    """Edits go through :meth:`edit`; :meth:`replan` recomputes the preview when due."""

    def __init__(self, half_size_m: float, clock: Callable[[], float] = time.monotonic) -> None:
        self._lock = threading.RLock()
        self._clock = clock
        self._editor = WaypointList(half_size_m)
        self._selected: int | None = None
        self._mode = WaypointMode.STOP
        self._path: PathInfo | None = None
        self._plan = PlanResult(None, NO_PLAN)
        self._dirty = True
        self._planned_at = -float("inf")

    @property
    def half_size_m(self) -> float:
        return self._editor.half_size_m

    def snapshot(self) -> PathSnapshot:
        with self._lock:
            ed = self._editor
            return PathSnapshot(
                ed.waypoints, self._selected, self._mode, ed.can_undo, self._path,
                ed.can_redo, ed.undo_label, ed.redo_label, ed.last_line,
            )

    def plan_result(self) -> PlanResult:
        with self._lock:
            return self._plan

    def edit(
        self, change: Callable[[WaypointList], int | None], *, loaded: PathInfo | Keep | None = KEEP
    ) -> PathSnapshot:
        """Apply ``change`` (it returns the index to select, or None to keep the selection).

        ``loaded`` is the saved path now being edited (None: an unsaved path). If ``change``
        raises, nothing changes. The preview is replanned at once on the next :meth:`replan`.
        """
        with self._lock:
            index = change(self._editor)
            if not isinstance(loaded, Keep):
                self._path = loaded
            n = len(self._editor)
            if index is not None:
                self._selected = index
            if self._selected is not None and self._selected >= n:
                self._selected = n - 1 if n else None
            self._dirty = True
            self._planned_at = -float("inf")
            return self.snapshot()

    def drag(self, change: Callable[[WaypointList], int | None]) -> PathSnapshot:
        """Like :meth:`edit` but replans at most every ``REPLAN_MIN_INTERVAL_S`` (a drag)."""
        with self._lock:
            planned_at = self._planned_at
            snap = self.edit(change)
            self._planned_at = planned_at
            return snap

    def select(self, index: int | None) -> PathSnapshot:
        with self._lock:
            n = len(self._editor)
            self._selected = index if index is not None and 0 <= index < n else None
            return self.snapshot()

    def set_mode(self, mode: WaypointMode) -> PathSnapshot:
        with self._lock:
            self._mode = WaypointMode(mode)
            self._dirty = True
            self._planned_at = -float("inf")
            return self.snapshot()

    def set_loaded(self, path: PathInfo | None) -> PathSnapshot:
        with self._lock:
            self._path = path
            return self.snapshot()

    def invalidate(self) -> None:
        """Replan on the next :meth:`replan` (parameters or geometry changed)."""
        with self._lock:
            self._dirty = True
            self._planned_at = -float("inf")

    def replan(self, planner: Planner) -> PlanResult | None:
        """Recompute the preview if it is stale and not throttled; None if nothing changed.

        ``planner`` runs outside the lock; an edit made meanwhile marks the result stale again.
        """
        with self._lock:
            now = self._clock()
            if not self._dirty or now - self._planned_at < REPLAN_MIN_INTERVAL_S:
                return None
            self._dirty = False
            self._planned_at = now
            waypoints, mode = self._editor.waypoints, self._mode
        if len(waypoints) < 2:
            result = PlanResult(None, NO_PLAN)
        else:
            try:
                result = PlanResult(planner(waypoints, mode), None)
            except (ServiceError, PlannerError) as exc:
                result = PlanResult(None, str(exc))
        with self._lock:
            self._plan = result
        return result
