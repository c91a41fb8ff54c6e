"""Absolute-deadline ticks at a fixed period, and the period error of each (for benchmarks)."""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Callable

#: Period errors kept (ticks); the oldest half is dropped when full.
_KEEP = 20000


class Ticker:
    """Sleeps to each deadline ``start + k * period_s`` on ``clock`` (s); deadlines do not
    drift with the work done between ticks. Thread-safe reads of the recent period errors."""

    def __init__(self, period_s: float, clock: Callable[[], float]) -> None:
        self.period_s = period_s
        self._clock = clock
        self._next: float | None = None
        self._lock = threading.Lock()
        self._errors: list[float] = []

    def wait(self) -> tuple[float, float]:
        """Sleep to the next deadline; returns ``(now, lateness)`` in s (lateness >= 0 but for
        clock granularity). Far behind (suspend, debugger), it resyncs rather than bursts."""
        clock, period = self._clock, self.period_s
        next_t = (clock() if self._next is None else self._next) + period
        delay = next_t - clock()
        if delay > 0:
            time.sleep(delay)
        now = clock()
        lateness = now - next_t
        self._next = now if lateness > 5 * period else next_t
        with self._lock:
            errs = self._errors
            errs.append(abs(lateness))
            if len(errs) > _KEEP:
                del errs[: _KEEP // 2]
        return now, lateness

    def errors_s(self) -> list[float]:
        """Absolute period errors of the recent ticks (s), oldest first."""
        with self._lock:
            return list(self._errors)


class IdleCollector:
    """The garbage collector of a process that is the loop's own. :meth:`take_over` at start
    freezes the heap built so far (it lives as long as the process: out of every later
    collection) and disables automatic collection, so none lands inside a tick; the loop calls
    :meth:`idle_tick` after each tick's work while no run is active, which collects when a run
    has ended since the last collection (:meth:`due`) or every ``every_s`` (s)."""

    def __init__(self, every_s: float = 10.0) -> None:
        self.every_s = every_s
        self._at: float | None = None  # when it last collected; None: due now

    def take_over(self) -> None:
        gc.collect()
        gc.freeze()
        gc.disable()

    def due(self) -> None:
        self._at = None

    def idle_tick(self, now: float) -> None:
        if self._at is None or now - self._at >= self.every_s:
            gc.collect()
            self._at = now
