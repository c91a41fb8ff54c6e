"""Start the real ``omniball serve`` in a subprocess on free loopback ports (test helper)."""

from __future__ import annotations

import functools
import os
import signal
import socket
import ssl
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
#: The header that carries the server-issued control lease.
LEASE = "X-Control-Lease"


@functools.cache
def tls() -> ssl.SSLContext:
    """One TLS context for every test client (``verify=tls()``). Without it httpx builds a new
    one for each ``Client`` and each ``httpx.get``, loading the CA bundle: 60-90 ms of CPU
    each (seconds of wall time on a loaded 2-core machine), which polling loops paid every
    0.1 s. These clients speak plain HTTP to loopback, so the context is never used."""
    return httpx.create_ssl_context()


_HANDED_OUT: set[int] = set()


def free_port() -> int:
    """A loopback port nothing listens on now, never one this process handed out before.

    A server binds it seconds later, so under pytest-xdist worker k of n takes only ports with
    ``(port // 2) % n == k`` (the kernel gives ``bind`` odd ports): two workers never race
    for one port."""
    k = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw"))
    n = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if (port // 2) % n == k and port not in _HANDED_OUT:
            _HANDED_OUT.add(port)
            return port


@dataclass
class ServerProc:
    proc: subprocess.Popen[str]
    base: str
    http_port: int
    viser_port: int
    db: Path
    log: Path

    def client(self, *, lease: bool = False, name: str | None = None, **kw: object) -> httpx.Client:
        """An HTTP client of the server. ``lease=True``: it first takes the control lease
        (``POST /api/control`` with takeover, named ``name``) and sends header
        ``X-Control-Lease`` with every request; the secret is ``client.headers[LEASE]``."""
        kw.setdefault("timeout", 10.0)
        kw.setdefault("verify", tls())
        c = httpx.Client(base_url=self.base, **kw)  # type: ignore[arg-type]
        if lease:
            body: dict[str, object] = {"takeover": True}
            if name is not None:
                body["name"] = name
            # A client cannot be used before its ``with`` opens it: take the lease with another.
            with httpx.Client(base_url=self.base, **kw) as first:  # type: ignore[arg-type]
                r = first.post("/api/control", json=body)
            if r.status_code != 200:
                raise RuntimeError(f"POST /api/control: {r.status_code} {r.text}")
            c.headers[LEASE] = r.json()["lease"]
        return c

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    @property
    def token(self) -> str | None:
        """The access token (off loopback; the file next to the database), else None."""
        return _read_token(self.db)


def _read_token(db: Path) -> str | None:
    path = db.with_suffix(".token")
    return path.read_text().strip() if path.exists() else None


def start_server(
    tmp: Path,
    *extra: str,
    db: Path | None = None,
    host: str = "127.0.0.1",
    viser: bool = False,
    timeout_s: float = 120.0,
) -> ServerProc:
    """Start ``serve`` and wait until it answers with the link connected. ``timeout_s`` is a
    readiness bound, not a speed check: on a 2-core machine shared with other test runs a
    start has taken over 60 s (30 s made the tests that kept the default fail)."""
    http_port, viser_port = free_port(), free_port()
    db = db or tmp / "console.db"
    log = tmp / f"server-{http_port}.log"
    args = [
        sys.executable,
        "-m",
        "omniball.server.cli",
        "serve",
        "--db",
        str(db),
        "--host",
        host,
        "--http-port",
        str(http_port),
        "--viser-port",
        str(viser_port),
        *extra,
    ]
    if not viser:
        args.append("--no-viser")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    fh = log.open("w")
    proc = subprocess.Popen(args, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, text=True, env=env)
    base = f"http://127.0.0.1:{http_port}"
    deadline = time.monotonic() + timeout_s
    with httpx.Client(timeout=1.0, verify=tls()) as poll:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                raise RuntimeError(f"server exited with {proc.returncode}: {log.read_text()}")
            try:
                # Off loopback every request needs the token (written at start next to the DB).
                token = _read_token(db)
                auth = {"Authorization": f"Bearer {token}"} if token else {}
                r = poll.get(base + "/api/status", headers=auth)
                if r.status_code == 200 and r.json()["link"] == "connected":
                    return ServerProc(proc, base, http_port, viser_port, db, log)
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"server did not become ready: {log.read_text()}")


def wait_for(predicate: object, timeout_s: float, interval_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    fn = predicate  # callable
    while time.monotonic() < deadline:
        if fn():  # type: ignore[operator]
            return True
        time.sleep(interval_s)
    return False
