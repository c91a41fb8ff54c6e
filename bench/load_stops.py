"""The stop paths under load (``bench/load_bench.py``): the jog dead-man and the e-stop answer.

Both run against the real console while the load is on. The dead-man is timed from the
stored jog run's samples against when the bench sent the last message; the e-stop from the
bench's ``POST /api/estop`` round trip and the handler's own ``answered_ms``.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np
from websockets.sync.client import connect

from bench.load_client import PatientClient, samples, wait_idle
from tests.serverproc import ServerProc

JOG_HZ = 20.0


@dataclass
class JogResult:
    """When the commanded speed starts to fall and reaches zero after the last message (s).

    The jog run's start ``t0`` is not sent out, so it is bracketed on ``CLOCK_MONOTONIC``:
    no earlier than the first message was sent, no later than the reply to it came back (the
    server answers after the loop has begun the run) nor than any status poll's receive time
    less its ``elapsed_s``. ``*_hi`` take the latest t0 and are upper bounds, ``*_lo`` the
    earliest and are lower bounds."""

    run_id: int
    reply_ms: list[float]
    """Each accepted reply's time since the newest message sent before it (the web server's
    latency under the load, as the page sees it: it sends at 20 Hz without waiting)."""
    sent: int
    start_lo: float
    start_hi: float
    zero_lo: float
    zero_hi: float


def _ramp_times(s: dict[str, np.ndarray[Any, np.dtype[np.float64]]], t_last: float) -> tuple[float, float]:
    """(start, zero) of the final stop after ``t_last`` (s, run time): the tick from which the
    command stays zero, and the start of the decrease that led there. The final one, because on
    a host loaded enough to delay input past the dead-man, it also fired while input flowed."""
    t, vx = s["t_s"], np.nan_to_num(s["cmd_vx_m_s"])
    moving = np.nonzero(np.abs(vx) > 1e-9)[0]
    if not len(moving) or moving[-1] + 1 >= len(vx):
        return math.nan, math.nan  # never moved, or never came back to zero
    i_zero = int(moving[-1]) + 1
    i_down = i_zero
    while i_down > 0 and vx[i_down - 1] > vx[i_down] and t[i_down - 1] > t_last:
        i_down -= 1
    return float(t[i_down] - t_last), float(t[i_zero] - t_last)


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
    sends: list[float] = []
    replies: list[tuple[float, bool]] = []  # (receive time, ok)

    def read_replies(ws: Any) -> None:  # the page does not wait for replies either
        with contextlib.suppress(Exception):
            while True:
                text = str(ws.recv(timeout=10.0))
                replies.append((time.monotonic(), '"ok":true' in text))

    with connect(url, additional_headers=headers or None) as ws:
        reader = threading.Thread(target=read_replies, args=(ws,), daemon=True)
        reader.start()
        due = time.monotonic()
        end = due + 2.0
        while time.monotonic() < end:
            ws.send(json.dumps({"vx": 1.0, "vy": 0.0, "wz": 0.0}))
            sends.append(time.monotonic())
            due += 1.0 / JOG_HZ
            time.sleep(max(0.0, due - time.monotonic()))
        time.sleep(2.0)  # silence: the dead-man must stop the robot; the socket stays open
    reader.join(timeout=15.0)
    refused = sum(not ok for _, ok in replies)
    accepted = [t for t, ok in replies if ok]
    first_sent, last_sent = sends[0], sends[-1]
    first_reply = accepted[0] if accepted else math.nan
    # A reply answers the newest message received before it; each against the last send before it.
    reply_ms = [(t - max(x for x in sends if x <= t)) * 1e3 for t in accepted if t >= first_sent]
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
    return JogResult(run_id, reply_ms, len(sends), start_lo, start_hi, zero_lo, zero_hi)


@dataclass
class EstopResult:
    """``POST /api/estop`` under load: the bench's round trip and the handler's ``answered_ms``."""

    round_trip_ms: list[float]
    answered_ms: list[float]
    zero_duty: int
    """Presses after which the status showed zero applied duty."""


def estop_latency(c: httpx.Client, headers: dict[str, str], presses: int) -> EstopResult:
    """Press the e-stop ``presses`` times while idle-armed, clearing it after each."""
    trips: list[float] = []
    answered: list[float] = []
    zero = 0
    for _ in range(presses):
        wait_idle(c)
        t0 = time.monotonic()
        r = c.post("/api/estop", json={}, headers=headers)
        trips.append((time.monotonic() - t0) * 1e3)
        r.raise_for_status()
        if r.json().get("answered_ms") is not None:
            answered.append(float(r.json()["answered_ms"]))
        st = c.get("/api/status").json()
        zero += bool(st["estopped"]) and all(abs(d) < 1e-9 for d in st["applied_duty"])
        c.post("/api/estop/clear", json={}, headers=headers).raise_for_status()
        time.sleep(0.3)
    return EstopResult(trips, answered, zero)
