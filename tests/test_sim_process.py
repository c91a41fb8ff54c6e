"""The control process's scheduling priority, and the simulated controller (firmware
emulator + plant) in a process of its own behind a Unix socket, through the real ``omniball serve``.
"""

from __future__ import annotations

import os
import re
import stat
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from omniball.drivers.realtime import WEB_NICE
from omniball.drivers.sim.sim_process import SharedPose
from omniball.planner.state import Pose2D

from tests.serverproc import ROOT, ServerProc, start_server, wait_for

LINE = {
    "waypoints": [
        {"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0},
        {"x_m": 0.4, "y_m": 0.0, "heading_deg": 0.0},
    ]
}
CONTROL_RE = re.compile(r"omniball control process \(pid (\d+)\): (.+)")
SIM_RE = re.compile(r"omniball simulated controller \(emulator \+ plant, pid (\d+), own process\): (.+)")
WEB_RE = re.compile(r"omniball web server \(pid (\d+)\): (.+)")
SETPRIV = "/usr/bin/setpriv"
POLICIES = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_RR: "SCHED_RR", os.SCHED_FIFO: "SCHED_FIFO"}


def _log_pids(srv: ServerProc) -> tuple[int, str, int]:
    logged = wait_for(lambda: SIM_RE.search(srv.output()) and CONTROL_RE.search(srv.output()), 10.0)
    assert logged, srv.output()
    control, sim = CONTROL_RE.search(srv.output()), SIM_RE.search(srv.output())
    assert control is not None and sim is not None
    return int(control.group(1)), control.group(2), int(sim.group(1))


def _fd_targets(pid: int) -> set[str]:
    out = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            out.add(os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:
            continue
    return out


def _ppid(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def _thread_policies(pid: int) -> list[tuple[int, int]]:
    """(policy, rt_priority) of every thread of ``pid`` (fields 41 and 40 of its tasks' stat)."""
    out = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        out.append((int(fields[38]), int(fields[37])))
    return out


def _numpy_pool_threads(pid: int) -> int:
    """Threads numpy's BLAS starts on import in an interpreter with ``pid``'s environment
    (``OPENBLAS_NUM_THREADS`` and the like decide it; the CLI sets it for its children)."""
    environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    env = dict(item.decode().split("=", 1) for item in environ if b"=" in item)
    code = "import os, numpy; print(len(os.listdir('/proc/self/task')) - 1)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    return int(out.stdout)


@pytest.fixture(scope="module")
def sim_console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProc]:
    """One ``serve --robot sim`` for the scheduling test and then the process test, in file
    order (a start costs three interpreters' imports); the process test stops it, to check
    that the simulator goes with it."""
    srv = start_server(tmp_path_factory.mktemp("sim"), "--robot", "sim", timeout_s=120.0)
    yield srv
    srv.stop()


def _lease(c: httpx.Client) -> dict[str, str]:
    lease = c.post("/api/control", json={}).json().get("lease")
    return {"X-Control-Lease": lease} if lease else {}


def test_serve_logs_what_scheduling_the_control_process_got(sim_console: ServerProc) -> None:
    srv = sim_console
    control_pid, line, sim_pid = _log_pids(srv)
    # The web server (the e-stop route's process) runs at WEB_NICE, never real time, and says so.
    web = WEB_RE.search(srv.output())
    assert web is not None and int(web.group(1)) == srv.proc.pid, srv.output()
    assert os.sched_getscheduler(srv.proc.pid) == os.SCHED_OTHER
    web_nice = os.getpriority(os.PRIO_PROCESS, srv.proc.pid)
    assert web.group(2) == f"scheduling SCHED_OTHER nice {web_nice}", web.group(2)
    assert web_nice <= WEB_NICE or web.group(2).startswith("cannot raise"), web.group(2)
    # The line says what the process really has, checked against the kernel.
    policy = os.sched_getscheduler(control_pid)
    if policy in (os.SCHED_RR, os.SCHED_FIFO):
        prio = os.sched_getparam(control_pid).sched_priority
        assert line == f"scheduling {POLICIES[policy]} priority {prio}", line
        # Every thread started after the call has it (the loop, the serial reader, the
        # pump; the simulated controller's pty thread): all but the BLAS pool numpy starts
        # when imported, which idles (the loop's arrays are far too small for it).
        for pid in (control_pid, sim_pid):
            pool = _numpy_pool_threads(pid)
            threads = _thread_policies(pid)
            assert threads.count((policy, prio)) == len(threads) - pool >= 2, (pid, threads, pool)
    else:
        nice = os.getpriority(os.PRIO_PROCESS, control_pid)
        assert f"{POLICIES.get(policy, policy)} nice {nice}" in line, line
        assert nice < 0 or line.startswith("cannot raise scheduling priority: "), line


@pytest.mark.skipif(not Path(SETPRIV).exists(), reason=f"{SETPRIV} (util-linux) is not installed")
def test_a_process_that_cannot_be_raised_says_so_and_why() -> None:
    # Without CAP_SYS_NICE (and with the default zero RLIMIT_RTPRIO / RLIMIT_NICE) neither
    # SCHED_RR nor a negative nice is allowed, whoever the user is.
    code = "from omniball.drivers.realtime import raise_priority; print(raise_priority())"
    drop = [SETPRIV, "--inh-caps=-sys_nice", "--bounding-set=-sys_nice"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [*drop, "prlimit", "--rtprio=0", "--nice=0", sys.executable, "-c", code],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=60, check=True,
    ).stdout.strip()
    assert out.startswith("cannot raise scheduling priority: SCHED_RR 10 not permitted"), out
    assert "nice -10 not permitted" in out and re.search(r"running at SCHED_OTHER nice \d+$", out), out


def _unix_sockets() -> dict[int, tuple[str, str]]:
    """inode -> (state, bound path) of every Unix socket (/proc/net/unix; 01 listen, 03 connected)."""
    out = {}
    with open("/proc/net/unix") as f:
        next(f)
        for line in f:
            cols = line.split()
            out[int(cols[6])] = (cols[5], cols[7] if len(cols) > 7 else "")
    return out


def _socket_inodes(pid: int) -> set[int]:
    return {int(t[8:-1]) for t in _fd_targets(pid) if t.startswith("socket:[")}


def test_the_emulator_runs_in_its_own_process_behind_a_private_socket(sim_console: ServerProc) -> None:
    srv = sim_console
    try:
        control_pid, _, sim_pid = _log_pids(srv)
        assert sim_pid not in (control_pid, srv.proc.pid, os.getpid())
        assert _ppid(control_pid) == srv.proc.pid and _ppid(sim_pid) == control_pid
        # The byte path is a Unix socket (no pty: its bytes wait for a normal-priority kernel
        # worker on a loaded host), in a directory only this user can enter: the simulator
        # listens on it and holds the accepted end; the control process holds the other end.
        sim_fds, control_fds = _fd_targets(sim_pid), _fd_targets(control_pid)
        assert not any(t == "/dev/ptmx" or t.startswith("/dev/pts/") for t in sim_fds | control_fds)
        unix = _unix_sockets()
        sim_socks = [unix[i] for i in _socket_inodes(sim_pid) if i in unix]
        listening = [path for state, path in sim_socks if state == "01" and path]
        assert len(listening) == 1 and listening[0].endswith("/controller.sock"), sim_socks
        sock_path = Path(listening[0])
        assert (sim_socks.count(("03", str(sock_path))) == 1), sim_socks  # the accepted host
        assert stat.S_IMODE(sock_path.parent.stat().st_mode) == 0o700
        control_socks = [unix[i] for i in _socket_inodes(control_pid) if i in unix]
        assert ("03", "") in control_socks, control_socks  # the connected (unbound) host end
        with srv.client(timeout=30.0) as c:
            headers = _lease(c)
            r = c.post("/api/runs", json=LINE, headers=headers)
            assert r.status_code == 201, r.text
            run_id = r.json()["id"]
            assert wait_for(lambda: c.get(f"/api/runs/{run_id}").json()["status"] != "running", 60.0)
            assert c.get(f"/api/runs/{run_id}").json()["status"] == "completed"
            # The simulated camera in the control process saw the plant in the other process move.
            pose = c.get("/api/status").json()["pose"]
            assert pose is not None and pose["x_m"] == pytest.approx(0.4, abs=0.1), pose
    finally:
        srv.stop()
    assert wait_for(lambda: not Path(f"/proc/{sim_pid}").exists(), 10.0), "the simulator outlived the console"
    assert not sock_path.parent.exists(), "the simulator's private directory was left behind"


def test_the_simulator_does_not_outlive_a_killed_control_process(tmp_path: Path) -> None:
    srv = start_server(tmp_path, "--robot", "sim", timeout_s=120.0)
    try:
        control_pid, _, sim_pid = _log_pids(srv)
        os.kill(control_pid, 9)
        assert wait_for(lambda: not Path(f"/proc/{sim_pid}").exists() or _zombie(sim_pid), 10.0)
    finally:
        srv.kill()


def _zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def test_shared_pose_reads_whole_writes_only(tmp_path: Path) -> None:
    writer = SharedPose(tmp_path / "pose", create=True)
    reader = SharedPose(tmp_path / "pose")
    assert reader.read() == (0, 0.0, Pose2D(0.0, 0.0, 0.0))
    writer.write(1.5, Pose2D(1.0, -2.0, 0.25))
    assert reader.read() == (2, 1.5, Pose2D(1.0, -2.0, 0.25))
    assert reader.true_pose() == Pose2D(1.0, -2.0, 0.25)
    # A write caught half-way (odd sequence) is never returned, however long it lasts.
    struct.pack_into("<Q", writer._map, 0, 3)
    with pytest.raises(RuntimeError, match="being rewritten"):
        reader.read()
    writer.close()
    reader.close()
