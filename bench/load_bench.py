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
  after the last message was sent (bracketed: see :class:`JogResult`).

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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from websockets.sync.client import connect

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.serverproc import ServerProc, start_server  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"
]
L_PATH = ROOT / "examples" / "l_path_3x3.json"
LOOP_PERIOD_S = 0.01  # the default loop_hz = 100
DEADMAN_TARGET_S = 0.25
JOG_HZ = 20.0


# -- load ------------------------------------------------------------------------------------


@dataclass
class Pollers:
    """``n`` threads each polling /api/status at ``hz`` on absolute deadlines."""

    base: str
    n: int
    hz: float
    stop: threading.Event = field(default_factory=threading.Event)
    threads: list[threading.Thread] = field(default_factory=list)
    requests: int = 0
    errors: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self) -> None:
        for i in range(self.n):
            t = threading.Thread(target=self._poll, name=f"poller-{i}", daemon=True)
            t.start()
            self.threads.append(t)

    def _poll(self) -> None:
        period = 1.0 / self.hz
        with httpx.Client(base_url=self.base, timeout=5.0) as c:
            due = time.monotonic()
            while not self.stop.is_set():
                ok = True
                try:
                    ok = c.get("/api/status").status_code == 200
                except httpx.HTTPError:
                    ok = False
                with self._lock:
                    self.requests += 1
                    self.errors += 0 if ok else 1
                due += period
                self.stop.wait(max(0.0, due - time.monotonic()))

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=10)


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


# -- console API -----------------------------------------------------------------------------


class PatientClient(httpx.Client):
    """An httpx client whose GETs are retried on a timeout (a starved web server is a figure
    to report, not a reason to abandon the bench); ``timeouts`` counts them."""

    timeouts = 0

    def request(self, method: str, url: Any, *args: Any, **kw: Any) -> httpx.Response:
        for attempt in range(5):
            try:
                return super().request(method, url, *args, **kw)
            except httpx.TimeoutException:
                PatientClient.timeouts += 1
                if method.upper() != "GET" or attempt == 4:
                    raise
        raise AssertionError("unreachable")


def take_control(c: httpx.Client) -> dict[str, str]:
    """Acquire the lease; the server-issued one as the X-Control-Lease header if the route
    returns ``lease``, else no header (the client is then the default ``api``)."""
    r = c.post("/api/control", json={})
    if r.status_code >= 400:
        r = c.post("/api/control", json={"takeover": True})
    r.raise_for_status()
    lease = r.json().get("lease")
    return {"X-Control-Lease": str(lease)} if lease else {}


def last_event_id(c: httpx.Client) -> int:
    events = c.get("/api/events", params={"limit": 1}).json()
    return int(events[0]["id"]) if events else 0


def events_since(c: httpx.Client, first_id: int) -> list[dict[str, Any]]:
    events: list[dict[str, Any]] = c.get("/api/events", params={"limit": 10000}).json()
    return [e for e in events if int(e["id"]) > first_id]


def samples(c: httpx.Client, run_id: int) -> dict[str, np.ndarray[Any, np.dtype[np.float64]]]:
    data = c.get(f"/api/runs/{run_id}/samples", timeout=60.0).json()["data"]
    return {k: np.array([math.nan if v is None else v for v in vals], dtype=np.float64)
            for k, vals in data.items()}


def run_reason(c: httpx.Client, run_id: int) -> str:
    """The reason logged with the run's end event ('' if none)."""
    for e in c.get("/api/events", params={"limit": 200}).json():
        if e.get("run_id") == run_id and e["kind"] in ("run", "fault") and isinstance(e.get("detail"), dict):
            reason = e["detail"].get("reason") or e["detail"].get("detail")
            if reason:
                return f"({reason})"
    return ""


def wait_run(c: httpx.Client, run_id: int, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        run: dict[str, Any] = c.get(f"/api/runs/{run_id}").json()
        if run["status"] != "running" or time.monotonic() > deadline:
            return run
        time.sleep(0.2)


def wait_idle(c: httpx.Client, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = c.get("/api/status").json()
        if st["active_run"] is None and st["mode"] == "idle":
            return
        time.sleep(0.1)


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


@dataclass
class JogResult:
    """When the commanded speed starts to fall and reaches zero after the last message (s).

    The jog run's start ``t0`` is not sent out, so it is bracketed on ``CLOCK_MONOTONIC``:
    no earlier than the first message was sent, no later than the reply to it came back (the
    server answers after the loop has begun the run) nor than any status poll's receive time
    less its ``elapsed_s``. ``*_hi`` take the latest t0 and are upper bounds, ``*_lo`` the
    earliest and are lower bounds."""

    run_id: int
    start_lo: float
    start_hi: float
    zero_lo: float
    zero_hi: float


def _ramp_times(s: dict[str, np.ndarray[Any, np.dtype[np.float64]]], t_last: float) -> tuple[float, float]:
    t, vx = s["t_s"], s["cmd_vx_m_s"]
    after = t > t_last
    peak = float(np.nanmax(vx[~after])) if (~after).any() else float(np.nanmax(vx))
    falling = np.nonzero(after & (vx < peak - 1e-9))[0]
    zero = np.nonzero(after & (np.abs(vx) < 1e-9))[0]
    start = float(t[falling[0]] - t_last) if len(falling) else math.nan
    stopped = float(t[zero[0]] - t_last) if len(zero) else math.nan
    return start, stopped


def jog_deadman(srv: ServerProc, c: httpx.Client, headers: dict[str, str]) -> JogResult:
    """20 Hz full-speed jog input for 2 s, then silence with the socket open."""
    wait_idle(c)
    offsets: list[float] = []
    stop = threading.Event()

    def watch() -> None:  # receive time - elapsed_s >= t0
        with PatientClient(base_url=srv.base, timeout=30.0) as wc:
            while not stop.is_set():
                st = wc.get("/api/status").json()
                t_recv = time.monotonic()
                run = st.get("active_run")
                if run and run["kind"] == "jog":
                    offsets.append(t_recv - float(run["elapsed_s"]))
                stop.wait(0.01)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    url = f"ws://127.0.0.1:{srv.http_port}/api/jog"
    lease = headers.get("X-Control-Lease")
    if lease:
        url += f"?lease={lease}"
    first_sent = first_reply = last_sent = math.nan
    refused = 0
    with connect(url, additional_headers=headers or None) as ws:
        due = time.monotonic()
        end = due + 2.0
        while time.monotonic() < end:
            ws.send(json.dumps({"vx": 1.0, "vy": 0.0, "wz": 0.0}))
            last_sent = time.monotonic()
            ok = '"ok":true' in str(ws.recv(timeout=60.0))
            refused += not ok
            if ok and math.isnan(first_sent):  # the run starts with the first accepted input
                first_sent, first_reply = last_sent, time.monotonic()
            due += 1.0 / JOG_HZ
            time.sleep(max(0.0, due - time.monotonic()))
        time.sleep(2.0)  # silence: the dead-man must stop the robot; the socket stays open
    if refused:
        print(f"  jog: {refused} input messages refused (lease lost?)")
    wait_idle(c, timeout_s=60.0)
    stop.set()
    watcher.join(timeout=60)
    runs = c.get("/api/runs", params={"kind": "jog", "limit": 1}).json()
    run_id = int(runs[0]["id"])
    s = samples(c, run_id)
    t0_hi = min([first_reply, *offsets])
    start_hi, zero_hi = _ramp_times(s, last_sent - t0_hi)
    start_lo, zero_lo = _ramp_times(s, last_sent - first_sent)
    return JogResult(run_id, start_lo, start_hi, zero_lo, zero_hi)


# -- report ----------------------------------------------------------------------------------


def verdict(ok: bool) -> str:
    return "MET" if ok else "NOT MET"


def report(args: argparse.Namespace, runs: list[RunResult], events: list[dict[str, Any]],
           jog: JogResult, pollers: Pollers, elapsed_s: float) -> None:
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
    print(f"{verdict(done == len(runs) == args.runs)}: {args.runs} of {args.runs} L-path runs complete "
          f"with no fault ({done} of {len(runs)})")
    print(f"{verdict(math.isfinite(start) and start <= DEADMAN_TARGET_S)}: dead-man ramp starts "
          f"<= 250 ms after the last message (upper bound {start * 1e3:.0f} ms)")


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
                finally:
                    pollers.close()
                report(args, runs, events, jog, pollers, time.monotonic() - t_start)
                print(f"load average after {Path('/proc/loadavg').read_text().split()[:3]}")
        finally:
            srv.stop()
            log = srv.output().splitlines()
            sched = [ln for ln in log if "sched" in ln.lower() or "priority" in ln.lower()]
            print("server log, scheduling:", *(sched or ["(no line)"]), sep="\n  ")


if __name__ == "__main__":
    main()
