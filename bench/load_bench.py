"""Load benchmark (issue 11, "faults under load"): the paper's L path run N times in a row,
and the jog dead-man, while the console is under the load that made runs fault.

The real ``omniball serve --robot sim`` runs in a subprocess on free loopback ports
(``tests/serverproc.py``). Load, all at once: the operator page open in headless Chromium
(``/usr/bin/chromium`` at the same priority as the server: no ``nice``), 20 clients polling
``GET /api/status`` at 20 Hz, and two CPU-bound processes. Then:

- ``--runs`` open-loop runs of ``examples/l_path_3x3.json`` one after another (from the
  second on, each starts with the lead-in from the measured pose back to the first
  waypoint), counting completed against faulted runs, the tick gaps in each run's stored
  samples (one row per control tick, so a gap above the period is a late tick) and the
  telemetry age, and the ``link_down``/``fault`` events logged meanwhile;
- the jog dead-man: ``/api/jog`` at 20 Hz with full ``vx`` for 2 s, then silence; from the
  stored jog run's samples, when the commanded speed starts to fall and when it reaches zero
  after the last message was sent (bracketed: see :class:`JogResult`), and each message's
  send-to-reply time;
- the e-stop: ``POST /api/estop`` ten times, each round trip against the promised 100 ms, and
  whether the applied duty was zero after it (``bench/load_stops.py``).

Figures are printed with MET / NOT MET; nothing is asserted. Say with them whether the
machine was shared (the load average is printed before and after).

    .venv/bin/python bench/load_bench.py [--runs 20] [--pollers 20] [--cpu 2] [--no-browser]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.load_client import (  # noqa: E402
    PatientClient,
    events_since,
    last_event_id,
    run_reason,
    samples,
    take_control,
    wait_idle,
    wait_run,
)
from bench.load_stops import EstopResult, JogResult, estop_latency, jog_deadman  # noqa: E402
from tests.serverproc import ServerProc, start_server  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"
]
L_PATH = ROOT / "examples" / "l_path_3x3.json"
LOOP_PERIOD_S = 0.01  # the default loop_hz = 100
DEADMAN_TARGET_S = 0.25
ESTOP_TARGET_MS = 100.0
ESTOP_PRESSES = 10


# -- load ------------------------------------------------------------------------------------


@dataclass
class Pollers:
    """``n`` threads each polling /api/status at ``hz`` on absolute deadlines, in a process of
    their own: in the bench's process their GIL would delay the bench's own timings."""

    base: str
    n: int
    hz: float
    requests: int = 0
    errors: int = 0
    _proc: subprocess.Popen[str] | None = None

    def start(self) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, __file__, "--poll-only", self.base, str(self.n), str(self.hz)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )

    def close(self) -> None:
        if self._proc is None:
            return
        out, _ = self._proc.communicate("stop\n", timeout=60)  # stdin closed: stop and count
        self.requests, self.errors = (int(v) for v in out.split())


def _poll_forever(base: str, n: int, hz: float) -> None:
    """The pollers' process: poll until stdin closes, then print ``requests errors``."""
    stop = threading.Event()
    counts = [0, 0]
    lock = threading.Lock()

    def poll() -> None:
        with httpx.Client(base_url=base, timeout=5.0) as c:
            due = time.monotonic()
            while not stop.is_set():
                try:
                    ok = c.get("/api/status").status_code == 200
                except httpx.HTTPError:
                    ok = False
                with lock:
                    counts[0] += 1
                    counts[1] += 0 if ok else 1
                due += 1.0 / hz
                stop.wait(max(0.0, due - time.monotonic()))

    threads = [threading.Thread(target=poll, daemon=True) for _ in range(n)]
    for t in threads:
        t.start()
    sys.stdin.read()
    stop.set()
    for t in threads:
        t.join(timeout=10)
    print(counts[0], counts[1])


@contextmanager
def cpu_burners(n: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
            p.wait()


@contextmanager
def browser_page(srv: ServerProc, enabled: bool) -> Iterator[str]:
    """The operator page in headless Chromium, kept open (and rendering) until the end."""
    if not enabled:
        yield "no browser"
        return
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.set_default_timeout(60_000)
            page.goto(f"http://127.0.0.1:{srv.viser_port}/")
            # The 3D scene renders from here on (viser also keeps a 0 x 0 canvas).
            page.wait_for_function(
                "() => [...document.querySelectorAll('canvas')].some(c => c.width > 0)", timeout=180_000
            )
            try:
                page.get_by_role("button", name="E-STOP", exact=True).first.wait_for(timeout=30_000)
                panel = "control panel shown"
            except Exception:  # the load is the rendering page; a missing panel is only noted
                panel = "control panel NOT shown within 30 s"
            yield f"page open at {page.url} ({panel})"
        finally:
            browser.close()


# -- measurements ----------------------------------------------------------------------------


@dataclass
class RunResult:
    run_id: int
    status: str
    duration_s: float
    max_gap_ms: float
    late_ticks: int
    max_telemetry_age_ms: float
    reason: str


def l_path_runs(c: httpx.Client, headers: dict[str, str], n: int) -> list[RunResult]:
    body = json.loads(L_PATH.read_text())
    out: list[RunResult] = []
    for i in range(n):
        wait_idle(c)
        try:
            r = c.post("/api/runs", json=body, headers=headers)
            if r.status_code == 403 or (r.status_code == 409 and "control" in r.text):
                headers.update(take_control(c))  # the lease lapsed or the page took it
                r = c.post("/api/runs", json=body, headers=headers)
        except httpx.TimeoutException as exc:  # a starved web server: counted, not fatal
            print(f"  run {i + 1}: no answer ({type(exc).__name__})")
            out.append(RunResult(0, "no answer", 0.0, math.nan, 0, math.nan, type(exc).__name__))
            continue
        if r.status_code != 201:
            print(f"  run {i + 1}: refused {r.status_code} {r.text[:200]}")
            out.append(RunResult(0, f"refused {r.status_code}", 0.0, math.nan, 0, math.nan, r.text[:120]))
            continue
        run = wait_run(c, int(r.json()["id"]), timeout_s=300.0)
        s = samples(c, run["id"])
        gaps = np.diff(s["t_s"]) if "t_s" in s and len(s["t_s"]) > 1 else np.zeros(1)
        age = s.get("telemetry_age_s", np.array([math.nan]))
        res = RunResult(
            run["id"],
            run["status"],
            float(s["t_s"][-1]) if "t_s" in s and len(s["t_s"]) else 0.0,
            float(gaps.max() * 1e3),
            int((gaps > 1.5 * LOOP_PERIOD_S).sum()),
            float(np.nanmax(age) * 1e3) if np.isfinite(age).any() else math.nan,
            run_reason(c, run["id"]),
        )
        print(f"  run {i + 1}/{n} id {res.run_id}: {res.status}, {res.duration_s:.1f} s, "
              f"max tick gap {res.max_gap_ms:.1f} ms, {res.late_ticks} ticks > 15 ms, "
              f"max telemetry age {res.max_telemetry_age_ms:.0f} ms {res.reason}")
        out.append(res)
    return out


# -- report ----------------------------------------------------------------------------------


def verdict(ok: bool) -> str:
    return "MET" if ok else "NOT MET"


def report(args: argparse.Namespace, runs: list[RunResult], events: list[dict[str, Any]],
           jog: JogResult, estop: EstopResult, pollers: Pollers, elapsed_s: float) -> None:
    done = sum(r.status == "completed" for r in runs)
    faulted = sum(r.status == "faulted" for r in runs)
    kinds: dict[str, int] = {}
    for e in events:
        key = e["kind"] + (f" {e['detail'].get('link')}" if isinstance(e.get("detail"), dict)
                           and e["detail"].get("link") else "")
        kinds[key] = kinds.get(key, 0) + 1
    gaps = [r.max_gap_ms for r in runs if math.isfinite(r.max_gap_ms)]
    ages = [r.max_telemetry_age_ms for r in runs if math.isfinite(r.max_telemetry_age_ms)]
    print()
    print(f"load: {'page in headless Chromium, ' if args.browser else ''}{args.pollers} pollers at "
          f"{args.poll_hz:.0f} Hz ({pollers.requests} requests, {pollers.errors} failed), "
          f"{args.cpu} CPU-bound processes; {elapsed_s:.0f} s in all; bench GETs timed out and retried: "
          f"{PatientClient.timeouts}")
    print(f"L path: {done} of {len(runs)} completed, {faulted} faulted, "
          f"{len(runs) - done - faulted} other ({', '.join(sorted({r.status for r in runs}))})")
    if gaps:
        print(f"control ticks (stored sample gaps): worst run max gap {max(gaps):.1f} ms, median of run "
              f"maxima {float(np.median(gaps)):.1f} ms, ticks > 15 ms: {sum(r.late_ticks for r in runs)}")
    if ages:
        print(f"telemetry age: worst {max(ages):.0f} ms (watchdog 200 ms)")
    print(f"events during the runs: {kinds or 'none'}")
    start = jog.start_hi
    print(f"jog dead-man (run {jog.run_id}): ramp starts "
          f"{jog.start_lo * 1e3:.0f}..{jog.start_hi * 1e3:.0f} ms "
          f"and reaches zero {jog.zero_lo * 1e3:.0f}..{jog.zero_hi * 1e3:.0f} ms after the last message "
          "(lower..upper bound)")
    if jog.reply_ms:
        print(f"jog message send-to-reply: median {float(np.median(jog.reply_ms)):.0f} ms, "
              f"max {max(jog.reply_ms):.0f} ms ({len(jog.reply_ms)} replies to {jog.sent} messages sent)")
    worst_trip = max(estop.round_trip_ms, default=math.nan)
    print(f"e-stop ({len(estop.round_trip_ms)} presses): round trip median "
          f"{float(np.median(estop.round_trip_ms)):.0f} ms, max {worst_trip:.0f} ms; handler answered "
          f"in max {max(estop.answered_ms, default=math.nan):.1f} ms; zero duty after "
          f"{estop.zero_duty} of {len(estop.round_trip_ms)}")
    print(f"{verdict(done == len(runs) == args.runs)}: {args.runs} of {args.runs} L-path runs complete "
          f"with no fault ({done} of {len(runs)})")
    print(f"{verdict(math.isfinite(start) and start <= DEADMAN_TARGET_S)}: dead-man ramp starts "
          f"<= 250 ms after the last message (upper bound {start * 1e3:.0f} ms)")
    print(f"{verdict(worst_trip <= ESTOP_TARGET_MS and estop.zero_duty == len(estop.round_trip_ms))}: "
          f"every e-stop answered within 100 ms with the duty zeroed (worst round trip {worst_trip:.0f} ms)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--runs", type=int, default=20, help="L-path runs in a row (default 20)")
    ap.add_argument("--pollers", type=int, default=20, help="status-polling clients (default 20)")
    ap.add_argument("--poll-hz", type=float, default=20.0, help="each poller's rate (default 20)")
    ap.add_argument("--cpu", type=int, default=2, help="CPU-bound processes (default 2)")
    ap.add_argument("--no-browser", dest="browser", action="store_false", help="no headless Chromium")
    ap.add_argument("--serve-arg", action="append", default=[], help="extra `omniball serve` argument")
    args = ap.parse_args()
    load = Path("/proc/loadavg").read_text().split()[:3]
    print(f"[{ROOT}] {time.strftime('%Y-%m-%d %H:%M:%S')}; load average before {load}")
    with tempfile.TemporaryDirectory(prefix="omniball-load-") as d:
        srv = start_server(Path(d), "--robot", "sim", *args.serve_arg, db=Path(d) / "load.db",
                           viser=args.browser, timeout_s=300.0)
        try:
            with PatientClient(base_url=srv.base, timeout=120.0) as c, \
                    browser_page(srv, args.browser) as page_note, cpu_burners(args.cpu):
                print(f"server up ({srv.base}); {page_note}")
                pollers = Pollers(srv.base, args.pollers, args.poll_hz)
                pollers.start()
                t_start = time.monotonic()
                try:
                    headers = take_control(c)
                    first_event = last_event_id(c)
                    runs = l_path_runs(c, headers, args.runs)
                    events = events_since(c, first_event)
                    headers = take_control(c)  # the lease may have lapsed during the runs
                    jog = jog_deadman(srv, c, headers)
                    estop = estop_latency(c, take_control(c), ESTOP_PRESSES)
                finally:
                    pollers.close()
                report(args, runs, events, jog, estop, pollers, time.monotonic() - t_start)
                print(f"load average after {Path('/proc/loadavg').read_text().split()[:3]}")
        finally:
            srv.stop()
            log = srv.output().splitlines()
            sched = [ln for ln in log if "sched" in ln.lower() or "priority" in ln.lower()]
            print("server log, scheduling:", *(sched or ["(no line)"]), sep="\n  ")


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--poll-only":
        _poll_forever(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]))
    else:
        main()
