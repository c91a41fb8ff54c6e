"""Independent virtual runs on every core: an ordered map over forked worker processes.

``fork_map(fn, items, jobs)`` yields ``fn(item)`` for every item, in the items' order, computed
by ``jobs`` worker processes forked from this one (so they start with everything imported and
take only their item and ``fn`` through a pipe). The caller consumes the results in order and
does all the storage itself: a worker never touches the database it inherited (it leaves with
``os._exit``, so not even a finaliser runs there).

An exception in a worker is raised here as the same class with the same arguments and
attributes (so the same one-line CLI error), with the worker's traceback as a note. Workers
ignore SIGINT: Ctrl-C interrupts the parent, which cancels the runs not yet started and waits
for the ones in flight (one per worker).
"""

from __future__ import annotations

import gc
import os
import signal
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")


@dataclass(frozen=True, slots=True)
class _Failed:
    """What a worker raised, in a form that crosses the pipe whatever the exception's
    ``__init__`` takes: its class, ``args``, attributes and traceback text."""

    cls: type[BaseException]
    args: tuple[Any, ...]
    attrs: dict[str, Any]
    where: str

    def exception(self) -> BaseException:
        exc = self.cls.__new__(self.cls)  # not __init__: its signature is the class's own
        exc.args = self.args
        exc.__dict__.update(self.attrs)
        exc.add_note(f"raised in a worker process:\n{self.where}")
        return exc


@dataclass(frozen=True, slots=True)
class _Guarded(Generic[T, R]):
    """``fn`` as a worker runs it: an exception comes back as a value (``_Failed``)."""

    fn: Callable[[T], R]

    def __call__(self, item: T) -> R | _Failed:
        try:
            return self.fn(item)
        except Exception as exc:
            attrs = dict(getattr(exc, "__dict__", {}))
            return _Failed(type(exc), exc.args, attrs, traceback.format_exc())


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def default_jobs() -> int:
    """Worker processes by default: one per core (``os.cpu_count``; 1 if unknown)."""
    return os.cpu_count() or 1


def fork_map(fn: Callable[[T], R], items: Sequence[T], jobs: int) -> Iterator[R]:
    """``fn(item)`` for each of ``items`` in order, on ``min(jobs, len(items))`` forked
    workers; with one worker (or one item), here in this process, one at a time. The first
    item that fails raises its exception (see the module doc); the items after it are not
    waited for."""
    workers = min(jobs, len(items))
    if workers <= 1:
        yield from map(fn, items)
        return
    # Imported here: a single run (and the serial path) does not pay for them at start-up.
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=multiprocessing.get_context("fork"), initializer=_ignore_sigint
    )
    # What the workers inherit is left out of their collector's passes, so it stays shared
    # with this process instead of being copied page by page as the passes touch it.
    gc.freeze()
    try:
        for out in pool.map(_Guarded(fn), items):
            if isinstance(out, _Failed):
                raise out.exception()
            yield out
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        gc.unfreeze()
