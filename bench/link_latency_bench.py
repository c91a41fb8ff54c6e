"""Byte-path latency under CPU load: a pty against a Unix socket pair (docs/architecture.md,
"Real time and the tty layer").

One process at ``SCHED_RR`` 50 (when allowed) writes a 24-byte frame into one end and waits for
it at the other, every 5 ms, while ``--hogs`` normal-priority processes spin. A pty hands its
bytes over through the tty layer's kernel worker, at normal priority, so its worst case grows
with the load; a socket pair's does not. Both are measured in the same run, alternately.

    .venv/bin/python bench/link_latency_bench.py [--seconds 10] [--hogs 6]
"""

from __future__ import annotations

import argparse
import os
import select
import socket
import subprocess
import sys
import time
import tty
from pathlib import Path

FRAME = b"x" * 24
TARGET_MS = 20.0


def _pair(kind: str) -> tuple[int, int, list[object]]:
    if kind == "pty":
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        return slave, master, [master, slave]
    a, b = socket.socketpair()
    return a.fileno(), b.fileno(), [a, b]


def _round_trip_s(write_fd: int, read_fd: int) -> float:
    t0 = time.monotonic()
    os.write(write_fd, FRAME)
    got = 0
    while got < len(FRAME):
        ready, _, _ = select.select([read_fd], [], [], 2.0)
        if not ready:
            return 2.0
        got += len(os.read(read_fd, 4096))
    return time.monotonic() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--seconds", type=float, default=10.0, help="measuring time (default 10)")
    ap.add_argument("--hogs", type=int, default=6, help="CPU-bound processes (default 6)")
    args = ap.parse_args()
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(50))
        sched = "SCHED_RR 50"
    except (OSError, AttributeError):
        sched = "normal priority (SCHED_RR not permitted)"
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.hogs)]
    lat: dict[str, list[float]] = {"pty": [], "socket": []}
    ends = {kind: _pair(kind) for kind in lat}
    try:
        time.sleep(0.5)
        t_end = time.monotonic() + args.seconds
        while time.monotonic() < t_end:
            for kind, (w, r, _) in ends.items():
                lat[kind].append(_round_trip_s(w, r))
            time.sleep(0.005)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
        for _, _, keep in ends.values():
            for end in keep:
                if isinstance(end, int):
                    os.close(end)
                elif isinstance(end, socket.socket):
                    end.close()
    print(f"{args.hogs} CPU hogs, measuring thread at {sched}, load average "
          f"{Path('/proc/loadavg').read_text().split()[:3]}")
    for kind, xs in lat.items():
        xs.sort()
        n = len(xs)
        print(f"{kind:>6}: {n} round trips, p50 {xs[n // 2] * 1e3:.2f} ms, p99 "
              f"{xs[int(n * 0.99)] * 1e3:.2f} ms, max {xs[-1] * 1e3:.1f} ms, "
              f"> {TARGET_MS:.0f} ms: {sum(x * 1e3 > TARGET_MS for x in xs)}")
    worst = max(lat["socket"]) * 1e3
    print(f"{'MET' if worst <= TARGET_MS else 'NOT MET'}: the simulated controller's socket path "
          f"stays within {TARGET_MS:.0f} ms under the load (worst {worst:.1f} ms; the pty's "
          f"{max(lat['pty']) * 1e3:.1f} ms)")


if __name__ == "__main__":
    main()
