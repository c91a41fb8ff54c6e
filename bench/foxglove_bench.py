"""Foxglove benchmark: the MCAP export of a 10 min run (time and size) and the live bridge
(message rate, latency, and what it costs the control loop).

* export: a synthetic stored run (tests/foxglove_util.synthetic_run, 100 Hz) exported with
  ``run_mcap``; median of ``--rounds``. Targets: <= 15 s of CPU and <= 50 MB for 10 min (the
  wall time is printed too: on a loaded host it is the CPU time times the load).
* live: the real console in-process (uvicorn on 127.0.0.1, simulated robot, control loop in its
  own process) with the bridge on; a headless client subscribed to every channel while a jog
  runs. Message rate per topic; latency read → socket (the message's log time, taken at the
  status read, to its arrival; same clock); pose change → socket (the loop tick whose stored
  sample first has the pose a ``/tf`` message carries, to that message's arrival: includes
  the bridge's poll wait). Targets: ``/tf`` base_link >= 45 msg/s, read → socket p99 <= 20 ms,
  pose change → socket p50 <= 40 ms.
* loop: the control loop's period error with no Foxglove client against one client streaming
  everything, measured back to back in the same run (the ratio is what counts on a noisy host).
  Target: p99 with the client <= 1.5x p99 without (+0.2 ms).

    .venv/bin/python bench/foxglove_bench.py [--minutes 10] [--seconds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import httpx
import uvicorn
from omniball.server.app import create_app
from omniball.server.foxglove.export import run_mcap
from omniball.server.settings import Settings
from omniball.server.storage import open_database
from websockets.sync.client import connect

from tests.foxglove_util import LiveClient, synthetic_run
from tests.serverproc import ServerProc, free_port, start_server


def met(ok: bool) -> str:
    return "MET" if ok else "NOT MET"


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def bench_export(tmp: Path, minutes: float, rounds: int) -> None:
    db = open_database(tmp / "export.db")
    run = synthetic_run(db, minutes * 60.0)
    table = db.load_samples(run.id)
    times, cpu, size = [], [], 0
    for _ in range(rounds):
        t0, c0 = time.perf_counter(), time.process_time()
        blob = run_mcap(db, run, table, arena_half_size_m=10.0)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        size = len(blob)
    db.close()
    t, c = statistics.median(times), statistics.median(cpu)
    scale = 10.0 / minutes
    print(
        f"export {minutes:g} min @ 100 Hz ({len(table)} samples): {t:.2f} s "
        f"({c:.2f} s CPU), "
        f"{size / 1e6:.1f} MB "
        f"(median of {rounds}); per 10 min: {c * scale:.2f} s CPU {met(c * scale <= 15.0)} (<= 15 s), "
        f"{size * scale / 1e6:.1f} MB {met(size * scale <= 50e6)} (<= 50 MB)"
    )


def start(tmp: Path) -> tuple[uvicorn.Server, threading.Thread, Settings, Any]:
    s = Settings(
        db=str(tmp / "loop.db"), http_port=free_port(), viser=False, foxglove=True, foxglove_port=free_port()
    ).validated()
    app = create_app(s, announce=False)
    server = uvicorn.Server(uvicorn.Config(app, host=s.host, port=s.http_port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    deadline = time.monotonic() + 120
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    return server, th, s, app


def jog(base: str, port: int, stop: threading.Event) -> None:
    """Jog forward and turning at 20 Hz until ``stop``."""
    with httpx.Client(base_url=base, timeout=30) as c:
        lease = c.post("/api/control", json={"name": "foxglove_bench", "takeover": True}).json()["lease"]
    with connect(f"ws://127.0.0.1:{port}/api/jog?lease={lease}") as ws:
        while not stop.wait(0.05):
            ws.send(json.dumps({"vx": 0.2, "vy": 0.0, "wz": 0.3}))


def stream(
    url: str, seconds: float
) -> tuple[dict[str, int], list[float], list[tuple[float, float, int]], float]:
    """Subscribe to everything for ``seconds``: counts per topic, read → socket latencies (ms),
    base_link arrivals (x, y, receive ns), elapsed s."""
    counts: dict[str, int] = defaultdict(int)
    latency: list[float] = []
    arrivals: list[tuple[float, float, int]] = []
    with LiveClient(url) as fx:
        fx.read_advertised(8)
        fx.subscribe()
        t0 = time.monotonic()
        while time.monotonic() < t0 + seconds:
            topic, log_ns, msg, received = fx.message()
            counts[topic] += 1
            latency.append((received - log_ns) / 1e6)
            if topic == "/tf" and msg.child_frame_id == "base_link":
                counts["/tf base_link"] += 1
                arrivals.append((msg.translation.x, msg.translation.y, received))
        return counts, latency, arrivals, time.monotonic() - t0


def bench_live(tmp: Path, seconds: float) -> None:
    """The console as ``omniball serve --foxglove-port`` runs it (its own process)."""
    port = free_port()
    srv = start_server(tmp, "--foxglove-port", str(port))
    stop = threading.Event()
    try:
        jogger = threading.Thread(target=jog, args=(srv.base, srv.http_port, stop), daemon=True)
        jogger.start()
        time.sleep(1.0)  # the jog is under way
        counts, latency, arrivals, elapsed = stream(f"ws://127.0.0.1:{port}", seconds)
        stop.set()
        jogger.join(10)
        change = _pose_change_latency_ms(srv, arrivals)
    finally:
        stop.set()
        srv.stop()
    rates = {t: n / elapsed for t, n in sorted(counts.items())}
    print("live message rate (msg/s): " + ", ".join(f"{t} {r:.1f}" for t, r in rates.items()))
    tf_rate = rates.get("/tf base_link", 0.0)
    print(f"live /tf world→base_link: {tf_rate:.1f} msg/s {met(tf_rate >= 45.0)} (>= 45)")
    p99 = pct(latency, 99)
    print(
        f"live latency read → socket: p50 {pct(latency, 50):.2f} ms, p99 {p99:.2f} ms "
        f"{met(p99 <= 20.0)} (<= 20 ms; {len(latency)} messages)"
    )
    p50c = pct(change, 50)
    print(
        f"live latency pose change (loop tick) → socket: p50 {p50c:.1f} ms, p99 {pct(change, 99):.1f} ms "
        f"{met(p50c <= 40.0)} (p50 <= 40 ms; {len(change)} poses; includes the 20 ms poll)"
    )


def _pose_change_latency_ms(srv: ServerProc, arrivals: list[tuple[float, float, int]]) -> list[float]:
    """For each received base_link pose, its arrival minus the loop time whose sample first held
    that pose (the run's start, UNIX s, plus the sample's t_s)."""
    with srv.client(timeout=60) as c:
        runs = c.get("/api/runs", params={"kind": "jog"}).json()
        if not runs or not arrivals:
            return []
        started = float(runs[0]["started_at"])
        data = c.get(f"/api/runs/{runs[0]['id']}/samples").json()["data"]
    first: dict[tuple[float, float], float] = {}
    for ts, x, y in zip(data["t_s"], data["meas_x_m"], data["meas_y_m"], strict=True):
        if x is not None and y is not None:
            first.setdefault((x, y), started + ts)
    return [received / 1e6 - first[(x, y)] * 1e3 for x, y, received in arrivals if (x, y) in first]


def bench_loop(tmp: Path, seconds: float) -> None:
    """In-process (the loop's period errors are read from its host): no Foxglove client, then
    one client subscribed to everything, back to back, the robot jogging in both."""
    server, th, s, app = start(tmp)
    host = app.state.service.host
    stop = threading.Event()
    jogger = threading.Thread(
        target=jog, args=(f"http://127.0.0.1:{s.http_port}", s.http_port, stop), daemon=True
    )
    try:
        jogger.start()
        time.sleep(1.0)
        before = len(host.period_errors_s())
        time.sleep(seconds)
        idle = [e * 1e3 for e in host.period_errors_s()[before:]]
        before = len(host.period_errors_s())
        stream(f"ws://127.0.0.1:{s.foxglove_port}", seconds)
        streaming = [e * 1e3 for e in host.period_errors_s()[before:]]
    finally:
        stop.set()
        jogger.join(10)
        server.should_exit = True
        th.join(timeout=30)
    pi, ps = pct(idle, 99), pct(streaming, 99)
    print(
        f"control loop @ {s.loop_hz:.0f} Hz period error p99: no client {pi:.3f} ms, one client streaming "
        f"{ps:.3f} ms (max {max(idle):.3f} / {max(streaming):.3f} ms) {met(ps <= 1.5 * pi + 0.2)} "
        "(<= 1.5x + 0.2 ms)"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the exported run")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each live phase")
    args = ap.parse_args()
    try:
        os.nice(-5)  # the measuring client at the console's own priority (serve raises itself to -5)
    except OSError:
        pass
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (wall times scale with it)")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        bench_export(tmp, args.minutes, args.rounds)
        bench_live(tmp, args.seconds)
        bench_loop(tmp, args.seconds)


if __name__ == "__main__":
    main()
