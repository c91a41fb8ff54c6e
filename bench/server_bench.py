"""Server benchmark: control-loop period error (idle and loaded), jog latency (websocket
message → the emulator applying the duty), sample ingest and the load time of a 360k-sample run.

Runs the real console in-process (uvicorn on 127.0.0.1, simulated robot behind the firmware
emulator on a pty, a real SQLite file in a temp dir). Figures are printed; nothing is
asserted, because these shared machines are noisy: compare ratios within one run.

    .venv/bin/python bench/server_bench.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import uvicorn
from omniball.server.app import create_app
from omniball.server.settings import Settings
from omniball.server.storage import RunKind, open_database
from websockets.sync.client import connect


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def start(tmp: Path) -> tuple[uvicorn.Server, threading.Thread, Settings, object]:
    s = Settings(
        db=str(tmp / "bench.db"), http_port=free_port(), viser_port=free_port(), viser=False
    ).validated()
    app = create_app(s, announce=False)
    server = uvicorn.Server(uvicorn.Config(app, host=s.host, port=s.http_port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    return server, th, s, app


def loop_errors(app: object, seconds: float) -> list[float]:
    host = app.state.service.host  # type: ignore[attr-defined]
    before = len(host.period_errors_s())
    time.sleep(seconds)
    errs: list[float] = host.period_errors_s()[before:]
    return [e * 1e3 for e in errs]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    root = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        server, th, s, app = start(tmp)
        base = f"http://127.0.0.1:{s.http_port}"
        idle = loop_errors(app, args.seconds)
        print(
            f"control loop @ {s.loop_hz:.0f} Hz, idle:   period error p50 {pct(idle, 50):.3f} ms, "
            f"p99 {pct(idle, 99):.3f} ms, max {max(idle):.3f} ms ({len(idle)} ticks)"
        )

        stop = threading.Event()
        rng = np.random.default_rng(0)
        wps = [
            {"x_m": float(x), "y_m": float(y), "heading_deg": float(h)}
            for x, y, h in zip(
                rng.uniform(-3, 3, 50), rng.uniform(-3, 3, 50), rng.uniform(-180, 180, 50), strict=True
            )
        ]

        def planner_load() -> None:
            with httpx.Client(base_url=base, timeout=10) as c:
                while not stop.is_set():
                    c.post("/api/plan", json={"waypoints": wps, "dt_ms": 1.0})

        def telemetry_client() -> None:
            with connect(f"ws://127.0.0.1:{s.http_port}/api/telemetry") as ws:
                while not stop.is_set():
                    ws.recv()

        threads = [threading.Thread(target=planner_load), threading.Thread(target=telemetry_client)]
        for t in threads:
            t.start()
        loaded = loop_errors(app, args.seconds)
        stop.set()
        for t in threads:
            t.join()
        print(
            f"control loop @ {s.loop_hz:.0f} Hz, loaded: period error p50 {pct(loaded, 50):.3f} ms, "
            f"p99 {pct(loaded, 99):.3f} ms, max {max(loaded):.3f} ms "
            "(telemetry websocket client + back-to-back 50-waypoint 1 ms plans)"
        )
        p99 = pct(loaded, 99)
        print(f"control loop loaded p99 {p99:.3f} ms <= 0.5 ms: {'MET' if p99 <= 0.5 else 'NOT MET'}")

        # Jog latency: websocket message (client send time) → the control process writing the
        # first non-zero setpoint to the serial port (both on CLOCK_MONOTONIC).
        host = app.state.service.host  # type: ignore[attr-defined]
        lat: list[float] = []
        with httpx.Client(base_url=f"http://127.0.0.1:{s.http_port}") as c:
            lease = c.post("/api/control", json={"name": "server_bench"}).json()["lease"]
        with connect(f"ws://127.0.0.1:{s.http_port}/api/jog?lease={lease}") as ws:
            for i in range(60):
                ws.send(json.dumps({"vx": 0, "vy": 0, "wz": 0}))
                ws.recv()
                time.sleep(0.05 + (i % 10) * 0.001)  # spread over the loop phase
                before = len(host.jog_write_times_s())
                t0 = time.monotonic()
                ws.send(json.dumps({"vx": 1.0, "vy": 0, "wz": 0}))
                ws.recv()
                deadline = time.monotonic() + 1.0
                while time.monotonic() < deadline:
                    writes = host.jog_write_times_s()
                    if len(writes) > before:
                        lat.append((writes[-1] - t0) * 1e3)
                        break
                    time.sleep(0.002)
        print(
            f"jog latency (ws message → first non-zero setpoint written): p50 {pct(lat, 50):.2f} ms, "
            f"p99 {pct(lat, 99):.2f} ms ({len(lat)} steps; includes up to one 10 ms loop period)"
        )
        server.should_exit = True
        th.join(timeout=10)

        db = open_database(tmp / "ingest.db")
        cols = [f"c{i}" for i in range(23)]
        run = db.start_run(RunKind.EXPERIMENT, sample_columns=cols)
        n = 360_000
        block = np.random.default_rng(1).standard_normal((n, len(cols)))
        block[:, 0] = np.arange(n) * 0.01
        t0 = time.perf_counter()
        for i in range(0, n, 100):
            db.append_samples(run.id, block[i : i + 100])
        db.flush_samples()
        ingest = n / (time.perf_counter() - t0)
        loads = []
        for _ in range(5):
            t0 = time.perf_counter()
            table = db.load_samples(run.id)
            loads.append((time.perf_counter() - t0) * 1e3)
        ok = bool(np.array_equal(table.data, block))
        db.close()
        print(f"ingest: {ingest:,.0f} samples/s (23 columns, blocks of 100 through the writer thread)")
        print(
            f"load 360k-sample run: median {statistics.median(loads):.1f} ms "
            f"(min {min(loads):.1f}), bit-exact {ok}"
        )
        print(
            f"targets: loop p99 <= 0.5 ms, jog p99 <= 15 ms, ingest >= 100k/s, load <= 30 ms  [{root.name}]"
        )


if __name__ == "__main__":
    main()
