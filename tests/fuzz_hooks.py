"""schemathesis hooks for ``tests/test_contract.py`` and ``make fuzz`` (loaded through
``SCHEMATHESIS_HOOKS=tests.fuzz_hooks``): the control lease as the API's auth, taken again
when a case released it, and every calibration the fuzzer starts cancelled at once (a job
would keep the robot busy and load the machine for minutes)."""

from __future__ import annotations

import os
from typing import Any

import httpx
import schemathesis

#: The server under test, set by the caller.
BASE = os.environ.get("OMNIBALL_FUZZ_BASE", "http://127.0.0.1:8000")
LEASE = "X-Control-Lease"


def take_lease() -> str:
    r = httpx.post(BASE + "/api/control", json={"takeover": True, "name": "schemathesis"}, timeout=10.0)
    r.raise_for_status()
    return str(r.json()["lease"])


@schemathesis.auth(retry_on=[403])
class ControlLease:
    """Header ``X-Control-Lease``: a lease holding control, taken again after a 403 (a case
    that closed the session with ``DELETE /api/control``)."""

    def get(self, case: Any, context: Any) -> str:
        return take_lease()

    def set(self, case: Any, data: str, context: Any) -> None:
        case.headers = case.headers or {}
        case.headers[LEASE] = data


@schemathesis.hook
def after_call(context: Any, case: Any, response: Any) -> None:
    if case.method.upper() == "POST" and case.path == "/api/calibrations" and response.status_code == 202:
        job = response.json()["id"]
        lease = {LEASE: case.headers[LEASE]}
        httpx.post(f"{BASE}/api/calibrations/{job}/cancel", headers=lease, timeout=10.0)
