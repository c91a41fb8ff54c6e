"""The console's HTTP API as the load benchmarks use it (``bench/load_bench.py``)."""

from __future__ import annotations

import math
import time
from typing import Any

import httpx
import numpy as np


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
