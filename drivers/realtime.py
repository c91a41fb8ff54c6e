"""Scheduling priority for the processes that do real-time work (the control loop, and in
simulation the emulated controller).

On a loaded host (a browser rendering the page, CPU-bound jobs) a process at the default
priority can wait hundreds of milliseconds for a CPU, longer than the firmware's 200 ms
watchdog. :func:`raise_priority` asks for a modest real-time round-robin priority
(``SCHED_RR``), and failing that for a lower nice value, and returns one line saying what the
process got, or that it got nothing and why. Threads created afterwards inherit the policy,
and so do child processes. A ``SCHED_RR`` thread that never slept would keep lower-priority
work off its CPU: the loops that call this sleep between ticks, and the priority is kept low
in the real-time range so kernel threads and anything configured above it still preempt it.
"""

from __future__ import annotations

import errno
import os

RT_PRIORITY = 10
"""``SCHED_RR`` priority asked for (1..99 on Linux; low on purpose)."""
NICE = -10
"""Nice value asked for when no real-time policy is allowed."""

_POLICY_NAMES = {
    getattr(os, name): name
    for name in ("SCHED_OTHER", "SCHED_BATCH", "SCHED_IDLE", "SCHED_FIFO", "SCHED_RR")
    if hasattr(os, name)
}


def _why(exc: OSError) -> str:
    if exc.errno in (errno.EPERM, errno.EACCES):
        return "not permitted (needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO/RLIMIT_NICE allowance)"
    return f"{type(exc).__name__}: {exc.strerror or exc}"


def describe_scheduling() -> str:
    """This process's policy, with its real-time priority or its nice value."""
    if not hasattr(os, "sched_getscheduler"):
        return f"nice {os.getpriority(os.PRIO_PROCESS, 0)}"
    policy = os.sched_getscheduler(0)
    name = _POLICY_NAMES.get(policy, f"policy {policy}")
    if policy in (getattr(os, "SCHED_FIFO", None), getattr(os, "SCHED_RR", None)):
        return f"{name} priority {os.sched_getparam(0).sched_priority}"
    return f"{name} nice {os.getpriority(os.PRIO_PROCESS, 0)}"


def raise_priority(rt_priority: int = RT_PRIORITY, nice: int = NICE) -> str:
    """Ask for ``SCHED_RR`` at ``rt_priority``, else for ``nice``; one line on the outcome.

    Never raises: a process that cannot be raised runs at the priority it has.
    """
    notes: list[str] = []
    rr = getattr(os, "SCHED_RR", None)
    if rr is not None and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, rr, os.sched_param(rt_priority))
            return f"scheduling {describe_scheduling()}"
        except OSError as exc:
            notes.append(f"SCHED_RR {rt_priority} {_why(exc)}")
    else:
        notes.append("SCHED_RR not available on this OS")
    current = os.getpriority(os.PRIO_PROCESS, 0)
    if current <= nice:
        return f"scheduling {describe_scheduling()} ({'; '.join(notes)})"
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        return f"scheduling {describe_scheduling()} ({'; '.join(notes)})"
    except OSError as exc:
        notes.append(f"nice {nice} {_why(exc)}")
    return f"cannot raise scheduling priority: {'; '.join(notes)}; running at {describe_scheduling()}"


WEB_NICE = -5
"""Nice value for the web server process (API, e-stop route, page): above the browser and any
batch work on the host, never real-time, because its work per request is unbounded."""


def raise_nice(nice: int = WEB_NICE) -> str:
    """Lower this process's nice value to ``nice`` if it is higher; one line on the outcome.

    For a process that must stay responsive but may also do unbounded work (the web server:
    its e-stop route must not queue behind a loaded host), where ``SCHED_RR`` would let one
    heavy request hold a CPU from everything else. Never raises.
    """
    current = os.getpriority(os.PRIO_PROCESS, 0)
    if current <= nice:
        return f"scheduling {describe_scheduling()}"
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError as exc:
        running = describe_scheduling()
        return f"cannot raise scheduling priority: nice {nice} {_why(exc)}; running at {running}"
    return f"scheduling {describe_scheduling()}"

