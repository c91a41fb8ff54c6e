"""The simulated controller in a process of its own: the firmware emulator and the plant
behind a byte stream, as a real controller runs on its own chip, not under the control
loop's GIL.

:class:`SimProcess` (in the host, e.g. the control process) starts ``python -m
drivers.sim.sim_process`` with the truth parameters on stdin, waits for the one ready line
on its stdout (the port's URL and the child's pid), and then talks to it only through that
port, like a host with a USB-serial adapter. The port is a Unix socket in a directory only
this user can enter, opened as the pyserial URL ``unix://<path>``
(:class:`omniball.drivers.sim.socket_link.SocketFirmware`): not a pty, whose bytes wait for a
normal-priority kernel worker on a loaded host (see that module). The child serves it until
its stdin closes, which also happens when the host dies, so it never outlives the host.

The plant's true pose crosses the process boundary in :class:`SharedPose`: a small
memory-mapped file the child writes after every emulator step (on the I/O thread, where the
plant moves) under a sequence counter, and which the simulated camera reads in the host,
so the camera's capture schedule, latency and noise model are unchanged.

A subprocess rather than ``multiprocessing``: the control process is itself a daemonic
multiprocessing child, and those may not start multiprocessing children.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from omniball.drivers.realtime import raise_priority
from omniball.drivers.sim.avr_link import AvrFirmware, AvrFirmwareError
from omniball.drivers.sim.firmware import FirmwareEmulator
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.roboclaw_emulator import roboclaw_bus
from omniball.drivers.sim.socket_link import SocketFirmware
from omniball.drivers.sim.truth import TruthParams
from omniball.drivers.sim.wire_link import WireEmulator
from omniball.planner.state import Pose2D

_LAYOUT = struct.Struct("<Qdddd")  # sequence, t_s, x_m, y_m, heading_rad
_READ_TRIES = 1000
# The child inherits the control process's real-time policy. Its imports are about a second of
# CPU: at that priority they would hold a CPU from other consoles' loops at the same one, and
# at normal priority a loaded machine stretches them past the control process's start
# timeout. So they run at the lowest real-time priority (above every normal process, below
# every loop) and _serve raises it again before the I/O thread starts.
_BOOT = (
    "import os, runpy\n"
    "if hasattr(os, 'sched_setscheduler') and os.sched_getscheduler(0) in (os.SCHED_RR, os.SCHED_FIFO):\n"
    "    os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(1))\n"
    "runpy.run_module('omniball.drivers.sim.sim_process', run_name='__main__', alter_sys=True)\n"
)


class SimProcessError(RuntimeError):
    """The simulator process failed to start or died."""


class SharedPose:
    """The plant's true pose in a shared memory-mapped file, single writer, many readers.

    A seqlock: the writer makes the sequence odd, writes, and makes it even again; a reader
    retries until it sees the same even sequence before and after its copy, so it never
    returns a pose torn between two steps and never blocks the writer.
    """

    def __init__(self, path: str | Path, *, create: bool = False) -> None:
        self.path = Path(path)
        if create:
            self.path.write_bytes(b"\0" * _LAYOUT.size)
        fd = os.open(self.path, os.O_RDWR)
        try:
            self._map = mmap.mmap(fd, _LAYOUT.size)
        finally:
            os.close(fd)
        self._seq = 0

    def write(self, t_s: float, pose: Pose2D) -> None:
        """Publish ``pose`` (m, m, rad) at ``t_s`` (writer side only)."""
        m = self._map
        self._seq += 1
        struct.pack_into("<Q", m, 0, self._seq)
        _LAYOUT.pack_into(m, 0, self._seq, t_s, pose.x_m, pose.y_m, pose.heading_rad)
        self._seq += 1
        struct.pack_into("<Q", m, 0, self._seq)

    def read(self) -> tuple[int, float, Pose2D]:
        """(sequence, t_s, pose) of the newest complete write; the sequence is even."""
        m = self._map
        for _ in range(_READ_TRIES):
            seq, t_s, x, y, th = _LAYOUT.unpack_from(m, 0)
            if seq % 2 == 0 and struct.unpack_from("<Q", m, 0)[0] == seq:
                return seq, t_s, Pose2D(x, y, th)
        raise SimProcessError(f"{self.path}: the pose is being rewritten faster than it can be read")

    def true_pose(self) -> Pose2D:
        """The plant's pose at its last step (what :class:`SimulatedCamera` captures)."""
        return self.read()[2]

    def close(self) -> None:
        with contextlib.suppress(BufferError, ValueError):
            self._map.close()


@dataclass(frozen=True, slots=True)
class SimConfig:
    """What the child needs: the true robot, its motor count, the port and the seeds.

    socket_path: where the child listens (the host opens ``unix://<socket_path>``);
    pose_path: the :class:`SharedPose` file.
    """

    truth: TruthParams
    motor_count: int
    baudrate: int
    socket_path: str
    pose_path: str
    seed: int = 0
    #: "python": the firmware emulator on the socket; "avr": the C firmware on simavr behind
    #: its own pty (drivers.sim.avr_link), whose path the ready line carries; "roboclaw":
    #: emulated RoboClaws (drivers.sim.roboclaw_emulator) on the socket.
    mcu: str = "python"

    def to_json(self) -> str:
        return json.dumps(
            {
                "truth": self.truth.to_json(),
                "motor_count": self.motor_count,
                "baudrate": self.baudrate,
                "socket_path": self.socket_path,
                "pose_path": self.pose_path,
                "seed": self.seed,
                "mcu": self.mcu,
            }
        )

    @staticmethod
    def from_json(text: str) -> SimConfig:
        d = json.loads(text)
        return SimConfig(
            TruthParams.from_json(d["truth"]),
            int(d["motor_count"]),
            int(d["baudrate"]),
            str(d["socket_path"]),
            str(d["pose_path"]),
            int(d["seed"]),
            str(d.get("mcu", "python")),
        )


class SimProcess:
    """Host side: start the simulator child, expose its port and its shared true pose."""

    def __init__(
        self, config: SimConfig, *, start_timeout_s: float = 30.0, own_dir: Path | None = None
    ) -> None:
        self.config = config
        self._own_dir = own_dir  # removed by stop() (see start_in_private_dir)
        self.pose = SharedPose(config.pose_path, create=True)
        root = Path(__file__).resolve().parents[2]  # the tree's root, as before the omniball.* names
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _BOOT],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            cwd=root,
        )
        try:
            ready = self._ready_line(start_timeout_s, config)
        except BaseException:
            self.stop()
            raise
        self.device_path = str(ready["device"])
        self.pid = int(str(ready["pid"]))
        #: What scheduling the simulator got (one line, for the console's start-up log).
        self.scheduling = str(ready.get("scheduling", ""))

    def _ready_line(self, timeout_s: float, config: SimConfig) -> dict[str, object]:
        stdin, stdout = self._proc.stdin, self._proc.stdout
        assert stdin is not None and stdout is not None  # noqa: S101 (PIPE above)
        stdin.write(config.to_json().encode() + b"\n")
        stdin.flush()
        ready, _, _ = select.select([stdout], [], [], timeout_s)
        line = stdout.readline() if ready else b""
        if not line:
            code = self._proc.poll()
            raise SimProcessError(f"the simulator process did not start (exit code {code})")
        data: dict[str, object] = json.loads(line)
        if "error" in data:
            raise SimProcessError(f"the simulator process failed: {data['error']}")
        return data

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the child's stdin (it stops the port and exits); kill it if it does not. Idempotent."""
        if self._proc.stdin is not None:
            with contextlib.suppress(OSError):
                self._proc.stdin.close()
        try:
            self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        if self._proc.stdout is not None:
            self._proc.stdout.close()
        self.pose.close()
        with contextlib.suppress(FileNotFoundError):
            self.pose.path.unlink()
        if self._own_dir is not None:
            shutil.rmtree(self._own_dir, ignore_errors=True)

    @classmethod
    def start_in_private_dir(
        cls, truth: TruthParams, *, motor_count: int, baudrate: int, seed: int = 0, mcu: str = "python"
    ) -> SimProcess:
        """Start a simulator whose socket and pose file are in a new 0700 temporary directory
        (removed again by :meth:`stop`), so no other user can open the controller's port."""
        own_dir = Path(tempfile.mkdtemp(prefix="omniball-sim-"))
        config = SimConfig(
            truth, motor_count, baudrate, str(own_dir / "controller.sock"), str(own_dir / "pose"), seed, mcu
        )
        try:
            return cls(config, own_dir=own_dir)
        except BaseException:
            shutil.rmtree(own_dir, ignore_errors=True)
            raise


def _serve(config: SimConfig) -> int:
    """Child side: run the emulator and plant on the socket until stdin closes."""
    sched = raise_priority()  # before the I/O thread starts, so that it inherits the policy
    link: SocketFirmware | AvrFirmware
    try:
        robot = SimulatedRobot(config.truth, motor_count=config.motor_count)
        pose = SharedPose(config.pose_path)
        pose.write(time.monotonic(), robot.true_pose())

        def publish(now_s: float) -> None:
            pose.write(now_s, robot.true_pose())

        if config.mcu == "avr":  # the C firmware on simavr: the plant follows its pins
            link = AvrFirmware(robot, baudrate=config.baudrate, on_step=publish)
        else:
            emulator: WireEmulator = FirmwareEmulator(robot, seed=config.seed)
            if config.mcu == "roboclaw":  # RoboClaws at 0x80, 0x81, ... two motors each
                emulator = roboclaw_bus(robot, config.truth)
            link = SocketFirmware(
                emulator, socket_path=config.socket_path, baudrate=config.baudrate, on_step=publish
            )
        link.start()
    except (OSError, ValueError, AvrFirmwareError) as exc:
        print(json.dumps({"error": f"{type(exc).__name__}: {exc}"}), flush=True)
        return 1
    # The scheduling line goes up with the ready line: only `serve` prints it (a CLI command's
    # stdout is its result and its stderr one line on error).
    what = {"avr": "AVR firmware on simavr + plant", "roboclaw": "RoboClaw emulator + plant"}.get(
        config.mcu, "emulator + plant"
    )
    scheduling = f"omniball simulated controller ({what}, pid {os.getpid()}, own process): {sched}"
    print(json.dumps({"device": link.device_path, "pid": os.getpid(), "scheduling": scheduling}), flush=True)
    try:
        while link.running:
            ready, _, _ = select.select([sys.stdin], [], [], 0.5)
            if ready and not sys.stdin.buffer.readline():
                break  # stdin closed: the host stopped us or died
    finally:
        link.stop()  # raises if the I/O thread failed, so the exit code says so
        pose.close()
    return 0


def main() -> int:
    # Ctrl-C reaches the whole process group; the host stops us by closing stdin, after it
    # has zeroed the duty, so the controller must not vanish first.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        config = SimConfig.from_json(sys.stdin.buffer.readline().decode())
    except (ValueError, KeyError, TypeError) as exc:
        print(json.dumps({"error": f"bad configuration: {exc}"}), flush=True)
        return 2
    return _serve(config)


if __name__ == "__main__":
    sys.exit(main())
