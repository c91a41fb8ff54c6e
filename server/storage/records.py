"""Enums and frozen records returned by the storage layer.

Timestamps are float UNIX seconds (``time.time()``). JSON columns are stored as text and handed
out parsed: every read returns fresh dicts/lists, so mutating them never changes the database.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
import numpy.typing as npt


class Provenance(StrEnum):
    """Where a parameter set came from."""

    MANUAL = "manual"
    IMPORTED = "imported"
    CALIBRATION = "calibration"
    FACTORY = "factory"


class RunKind(StrEnum):
    """What a run was for."""

    PLAN = "plan"
    JOG = "jog"
    CALIBRATION = "calibration"
    EXPERIMENT = "experiment"


class RunStatus(StrEnum):
    """Lifecycle state of a run; every state but RUNNING is terminal."""

    RUNNING = "running"
    COMPLETED = "completed"
    #: Completed, but the sample writer could not store some rows (see ``sample_gaps``).
    COMPLETED_WITH_GAPS = "completed_with_gaps"
    ABORTED = "aborted"
    ESTOPPED = "estopped"
    FAULTED = "faulted"
    INTERRUPTED = "interrupted"


class CalibrationStatus(StrEnum):
    """Lifecycle state of a calibration session."""

    RUNNING = "running"
    COMPLETED = "completed"
    ABORTED = "aborted"
    FAILED = "failed"


class EventKind(StrEnum):
    """Kinds of entries in the operator event log."""

    ESTOP = "estop"
    ESTOP_CLEAR = "estop_clear"
    FAULT = "fault"
    LINK_UP = "link_up"
    LINK_DOWN = "link_down"
    OWNERSHIP = "ownership"
    RUN = "run"


@dataclass(frozen=True, slots=True)
class ParamSet:
    """One immutable version of the robot parameters; exactly one set is active."""

    id: int
    name: str
    params: dict[str, Any]
    provenance: Provenance
    calibration_id: int | None
    parent_id: int | None
    created_at: float
    active: bool


@dataclass(frozen=True, slots=True)
class Geometry:
    """A stored drive geometry (wheel layout), as the JSON the drivers/planner produce."""

    id: int
    name: str
    geometry: dict[str, Any]
    created_at: float


@dataclass(frozen=True, slots=True)
class PathVersion:
    """One version of a named path. ``deleted`` is the path's soft-delete flag (all versions)."""

    path_id: int
    version: int
    name: str
    waypoints: list[Any]
    created_at: float
    deleted: bool


@dataclass(frozen=True, slots=True)
class Run:
    """One run. ``ended_at`` is None while running; for an interrupted run it is the time of
    its last stored sample.

    ``sample_columns`` are fixed at start; the first column is the sample time axis (finite);
    the others may hold NaN for a missing value.
    """

    id: int
    kind: RunKind
    status: RunStatus
    started_at: float
    ended_at: float | None
    path_id: int | None
    path_version: int | None
    param_set_id: int | None
    geometry_id: int | None
    calibration_session_id: int | None
    sample_columns: tuple[str, ...]
    metrics: dict[str, Any]
    meta: dict[str, Any]


@dataclass(frozen=True, slots=True)
class CalibrationSession:
    """A calibration session and, once done, the parameter set it produced."""

    id: int
    created_at: float
    status: CalibrationStatus
    config: dict[str, Any]
    result_param_set_id: int | None
    report: dict[str, Any]


@dataclass(frozen=True, slots=True)
class Event:
    """One entry of the operator event log; ``t`` is UNIX seconds."""

    id: int
    t: float
    kind: EventKind
    run_id: int | None
    detail: dict[str, Any]


@dataclass(frozen=True, slots=True)
class SampleGap:
    """Sample rows of a run that were never stored: ``rows`` rows with times ``from_t_s`` to
    ``to_t_s`` (the run's time axis, s), dropped when the database stayed unwritable longer
    than the writer's memory budget lasted."""

    run_id: int
    from_t_s: float
    to_t_s: float
    rows: int


@dataclass(frozen=True, slots=True)
class SampleChunkInfo:
    """Index entry of one stored chunk: ``t0`` is the first row's value of the first column."""

    chunk_index: int
    t0: float
    n: int


@dataclass(frozen=True, slots=True, eq=False)
class SampleTable:
    """All samples of a run: ``data`` is a read-only float64 array of shape (N, len(columns))."""

    columns: tuple[str, ...]
    data: npt.NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def column(self, name: str) -> npt.NDArray[np.float64]:
        """The read-only view of one column; KeyError if the run has no such column."""
        try:
            index = self.columns.index(name)
        except ValueError:
            raise KeyError(name) from None
        return self.data[:, index]
