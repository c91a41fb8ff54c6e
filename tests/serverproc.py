"""Start the real ``omniball serve`` in a subprocess on free loopback ports (test helper)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class ServerProc:
    proc: subprocess.Popen[str]
    base: str
    http_port: int
    viser_port: int
    db: Path
    log: Path

    def client(self, **kw: object) -> httpx.Client:
        kw.setdefault("timeout", 10.0)
        return httpx.Client(base_url=self.base, **kw)  # type: ignore[arg-type]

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


def start_server(
    tmp: Path,
    *extra: str,
    db: Path | None = None,
    host: str = "127.0.0.1",
    viser: bool = False,
    timeout_s: float = 30.0,
) -> ServerProc:
    http_port, viser_port = free_port(), free_port()
    db = db or tmp / "console.db"
    log = tmp / f"server-{http_port}.log"
    args = [
        sys.executable,
        "-m",
        "server.cli",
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
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}: {log.read_text()}")
        try:
            r = httpx.get(base + "/api/status", timeout=1.0)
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
