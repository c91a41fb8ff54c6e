"""Server benchmark: control-loop period error (idle and loaded), jog latency (websocket
message → the emulator applying the duty), sample ingest and the load time of a 360k-sample run.

Runs the real console in-process (uvicorn on 127.0.0.1, simulated robot behind the firmware
emulator on a pty, a real SQLite file in a temp dir). Figures are printed; nothing is
asserted, because these shared machines are noisy: compare ratios within one run.

``--browser`` also serves the viser page and, with runs kept in progress back to back, measures
the loop's period error first with no page open, then with the page open in a headless
Chromium (Debian's /usr/bin/chromium through Playwright, the browser tests' helper) drawing the
live run, against 1 ms; a screenshot from the middle of it goes to
build/server_bench_browser.png. Chromium runs at ``--browser-nice`` (default 0: the priority
everything else on the host has; the browser tests lower it to 10).

    .venv/bin/python bench/server_bench.py [--seconds 5] [--browser]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import uvicorn
from omniball.server.app import create_app
from omniball.server.settings import Settings
from omniball.server.storage import RunKind, open_database
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parent.parent
#: Browser-mode target: the loop's period error p99 with a headless Chromium showing the page (ms).
TARGET_BROWSER_P99_MS = 1.0
#: The runs kept in progress in browser mode: a 2 m square one way, then back (m, deg).
SQUARES = (
    [(0.0, 0.0, 0.0), (2.0, 0.0, 90.0), (2.0, 2.0, 180.0), (0.0, 2.0, -90.0), (0.0, 0.0, 0.0)],
    [(0.0, 0.0, 0.0), (0.0, 2.0, -90.0), (2.0, 2.0, 180.0), (2.0, 0.0, 90.0), (0.0, 0.0, 0.0)],
)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def start(tmp: Path, viser: bool = False) -> tuple[uvicorn.Server, threading.Thread, Settings, object]:
    s = Settings(
        db=str(tmp / "bench.db"), http_port=free_port(), viser_port=free_port(), viser=viser
    ).validated()
    app = create_app(s, announce=False)
    server = uvicorn.Server(uvicorn.Config(app, host=s.host, port=s.http_port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    # A readiness bound, not a speed check: a start on the loaded 2-core machine has taken 40 s.
    deadline = time.monotonic() + 120
    while not server.started and th.is_alive() and time.monotonic() < deadline:
        time.sleep(0.05)
    if not server.started:
        raise SystemExit("the console did not start within 120 s")
    return server, th, s, app


def loop_errors(app: object, seconds: float, midway: Callable[[], object] | None = None) -> list[float]:
    """The period errors (ms) of the ticks in the next ``seconds``; ``midway`` is called half-way."""
    host = app.state.service.host  # type: ignore[attr-defined]
    before = len(host.period_errors_s())
    if midway is None:
        time.sleep(seconds)
    else:
        time.sleep(seconds / 2)
        midway()
        time.sleep(seconds / 2)
    errs: list[float] = host.period_errors_s()
    # The loop keeps its last 20000 errors and drops the oldest half when full: count from the end.
    new = len(errs) - before if len(errs) > before else round(seconds * host_hz(app))
    return [e * 1e3 for e in errs[-new:]]


def host_hz(app: object) -> float:
    return float(app.state.service.settings.loop_hz)  # type: ignore[attr-defined]


def figure(name: str, errs: list[float]) -> str:
    return (
        f"control loop, {name}: period error p50 {pct(errs, 50):.3f} ms, p99 {pct(errs, 99):.3f} ms, "
        f"max {max(errs, default=float('nan')):.3f} ms ({len(errs)} ticks)"
    )


class RunsInProgress:
    """Keeps a run in progress (the two squares in turn, a new one when the last has ended) on a
    thread, holding the control lease, until :meth:`stop`; counts the status polls (every
    0.1 s) that saw a run active since the last :meth:`active_share`."""

    def __init__(self, base: str) -> None:
        self.started = 0
        self.refusals: list[str] = []  # a start refused (409: the loop still busy), retried
        self._polls = [0, 0]  # [polls, polls with a run active]
        self._base = base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._go, name="bench-runs", daemon=True)
        self._thread.start()

    def active_share(self) -> float:
        """The share of polls that saw a run active since the last call (0..1); resets."""
        polls, active = self._polls
        self._polls = [0, 0]
        return active / polls if polls else 0.0

    def _go(self) -> None:
        with httpx.Client(base_url=self._base, timeout=10) as c:
            r = c.post("/api/control", json={"name": "server_bench runs", "takeover": True})
            c.headers["X-Control-Lease"] = r.json()["lease"]
            while not self._stop.is_set():
                active = c.get("/api/status").json()["active_run"] is not None
                self._polls = [self._polls[0] + 1, self._polls[1] + active]
                if not active:
                    path = SQUARES[self.started % 2]
                    wps = [{"x_m": x, "y_m": y, "heading_deg": h} for x, y, h in path]
                    r = c.post("/api/runs", json={"waypoints": wps})
                    if r.status_code == 409:
                        self.refusals.append(r.text)
                    else:
                        r.raise_for_status()
                        self.started += 1
                self._stop.wait(0.1)
            c.delete("/api/control")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=15)


ROBOT_X_JS = "() => window.__viserMutable.nodePoseData['/robot']?.position?.[0] ?? null"
FPS_JS = """() => new Promise(resolve => {
  let n = 0; const t0 = performance.now();
  const step = () => (performance.now() - t0 >= 1000 ? resolve(n) : (n++, requestAnimationFrame(step)));
  requestAnimationFrame(step);
})"""


def browser_figures(
    app: object, s: Settings, seconds: float, shot: Path, nice: int
) -> tuple[list[float], list[float]]:
    """Period errors (ms) with a run in progress: no page open, then the page open in Chromium
    with every Chromium process at ``nice``."""
    sys.path.insert(0, str(ROOT))
    from tests.test_browser import Browser, deprioritise_browsers, playwright_sync

    runs = RunsInProgress(f"http://127.0.0.1:{s.http_port}")
    deadline = time.monotonic() + 30
    while runs.started == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    runs.active_share()
    no_page = loop_errors(app, seconds)
    active = [runs.active_share()]
    with playwright_sync.sync_playwright() as pw:
        browser = Browser(pw)  # the browser tests' Chromium (it sets nice 10, as the tests run it)
        try:
            page = browser.open_console(s, 300_000)  # type: ignore[arg-type]  # uses only .viser_port
            page.get_by_role("tab", name="Run", exact=True).click()  # the live run view, its charts
            deprioritise_browsers(nice)
            # Drawing the live stream: the robot node's position changes on the page.
            x0 = page.evaluate(ROBOT_X_JS)
            page.wait_for_function(f"() => ({ROBOT_X_JS})() !== {json.dumps(x0)}", timeout=30_000)
            shot.parent.mkdir(exist_ok=True)
            runs.active_share()
            with_page = loop_errors(app, seconds, midway=lambda: page.screenshot(path=str(shot)))
            active.append(runs.active_share())
            fps = page.evaluate(FPS_JS)
        finally:
            browser.close()
    runs.stop()
    print(
        f"runs: {runs.started} started, {len(runs.refusals)} starts refused and retried; a run active "
        f"in {active[0]:.0%} (no page) and {active[1]:.0%} (page) of the status polls"
        + (f"; first refusal: {runs.refusals[0]}" if runs.refusals else "")
    )
    print(f"page: {fps} frames/s drawn while the run streamed; screenshot {shot.relative_to(ROOT)}")
    return no_page, with_page


def print_browser_figures(app: object, s: Settings, seconds: float, nice: int) -> None:
    target = f"<= {TARGET_BROWSER_P99_MS:g} ms"
    if not Path("/usr/bin/chromium").exists():
        print(f"control loop with a headless Chromium showing the page p99 {target}: NOT MET "
              "(no /usr/bin/chromium: run .ci/ensure-chromium)")  # fmt: skip
        return
    for line in app.state.service.host.scheduling:  # type: ignore[attr-defined]
        print(line)
    shot = ROOT / "build" / "server_bench_browser.png"
    no_page, with_page = browser_figures(app, s, seconds, shot, nice)
    print(figure("run in progress, no page open", no_page))
    print(figure(f"run in progress, page open in headless Chromium at nice {nice}", with_page))
    p99 = pct(with_page, 99)
    verdict = "MET" if p99 <= TARGET_BROWSER_P99_MS else "NOT MET"
    print(f"control loop with a headless Chromium showing the page p99 {p99:.3f} ms {target}: {verdict}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--browser", action="store_true", help="also the loop with the page open in Chromium")
    ap.add_argument("--browser-nice", type=int, default=0, help="Chromium's nice value (the tests set 10)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        server, th, s, app = start(tmp, viser=args.browser)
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
        if args.browser:
            print_browser_figures(app, s, args.seconds, args.browser_nice)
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
            f"targets: loop p99 <= 0.5 ms, jog p99 <= 15 ms, ingest >= 100k/s, load <= 30 ms  [{ROOT.name}]"
        )


if __name__ == "__main__":
    main()
