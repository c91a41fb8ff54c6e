"""The lockstep path's cost per 10 ms tick, layer by layer (µs of this process's CPU time).

One recorded run of the paper's plans (``execute_open_loop`` through a ``LockstepLink``)
gives every layer's inputs: the duties the run source sent, the setpoint bytes, the plant's
calls in order, the emulator's output bytes, the encoder counts each telemetry frame packed
and the camera's calls. Each layer is then replayed alone on them, with the others stubbed:

* ``host_encode``: ``LockstepLink.send_duty`` (duty → counts → SETPOINT frame), the
  emulator replaced by a sink;
* ``emulator_receive``: ``FirmwareEmulator.receive`` of those frames (COBS, CRC, decode,
  seq and state checks, the new duty), all at one time so that nothing is stepped;
* ``plant``: ``SimulatedRobot`` on its recorded calls (``step``, ``encoder_counts``,
  ``true_pose``, ``reset``);
* ``telemetry_encode``: the emulator packing a TELEMETRY frame from its state and counts;
* ``host_decode``: a host ``FrameReader`` on the emulator's output;
* ``camera``: ``SimulatedCamera`` on its recorded calls over a robot stub;
* ``run_source``: the host's open-loop run source (``omniball.server.control.sources``, not
  part of the simulator) stepped once per tick.

``rest`` is the whole path's per-tick cost (``execute_open_loop`` of the plans) less those:
the emulator's and the link's event loops, the output queue and the open-loop bookkeeping.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from omniball.drivers.protocol import Command, CommandCode, FrameReader, Setpoint, encode
from omniball.drivers.sim import lockstep as lockstep_mod
from omniball.drivers.sim.camera import SimulatedCamera
from omniball.drivers.sim.firmware import FirmwareEmulator
from omniball.drivers.sim.plant import SimulatedRobot
from omniball.drivers.sim.truth import CameraSpec, TruthParams
from omniball.planner.plan import Plan
from omniball.planner.state import Pose2D
from omniball.server.control.sources import PlanRun, make_source
from omniball.server.lab.virtual_clock import execute_open_loop

LAYERS = (
    "host_encode", "emulator_receive", "plant", "telemetry_encode", "host_decode", "camera", "run_source",
)  # fmt: skip


class _Recording:
    """Everything one run handed each layer."""

    def __init__(self) -> None:
        self.duties: list[tuple[float, ...]] = []
        self.setpoint_frames: list[bytes] = []
        self.plant_calls: list[tuple[Any, ...]] = []
        self.counts: list[tuple[int, ...]] = []
        self.output: list[bytes] = []
        self.camera_calls: list[tuple[Any, ...]] = []
        self.ticks = 0
        self.plan_ticks: list[int] = []


def _recorded_classes(rec: _Recording) -> dict[str, type]:
    class Robot(SimulatedRobot):
        def step(self, duty: Sequence[float], dt_s: float) -> None:
            rec.plant_calls.append(("step", duty, dt_s))
            super().step(duty, dt_s)

        def encoder_counts(self) -> tuple[int, ...]:
            rec.plant_calls.append(("encoder_counts",))
            counts = super().encoder_counts()
            rec.counts.append(counts)
            return counts

        def true_pose(self) -> Pose2D:
            rec.plant_calls.append(("true_pose",))
            return super().true_pose()

        def reset(self, pose: Pose2D | None = None) -> None:
            rec.plant_calls.append(("reset", pose))
            super().reset(pose)

    class Emulator(FirmwareEmulator):
        def receive(self, data: bytes, now_s: float) -> None:
            rec.setpoint_frames.append(bytes(data))
            super().receive(data, now_s)

        def take_output(self, max_bytes: int | None = None) -> bytes:
            out = super().take_output(max_bytes)
            rec.output.append(out)
            return out

    class Camera(SimulatedCamera):
        def __init__(self, robot: Any, **kw: Any) -> None:
            rec.camera_calls.append(("new",))
            super().__init__(robot, **kw)

        @staticmethod
        def from_spec(robot: Any, spec: CameraSpec, *, seed: int = 0) -> SimulatedCamera:
            return Camera(robot, rate_hz=spec.rate_hz, latency_s=spec.latency_s,
                          sigma_m=spec.sigma_m, sigma_deg=spec.sigma_deg, seed=seed)  # fmt: skip

        def update(self, now_s: float) -> None:
            rec.camera_calls.append(("update", now_s))
            super().update(now_s)

        def drain(self) -> list[Any]:
            rec.camera_calls.append(("drain",))
            return super().drain()

    return {"SimulatedRobot": Robot, "FirmwareEmulator": Emulator, "SimulatedCamera": Camera}


def _patched(classes: dict[str, type], run: Callable[[], None]) -> None:
    """Run ``run`` with the lockstep module building ``classes`` instead of its own."""
    saved = {name: getattr(lockstep_mod, name) for name in classes}
    try:
        for name, cls in classes.items():
            setattr(lockstep_mod, name, cls)
        run()
    finally:
        for name, cls in saved.items():
            setattr(lockstep_mod, name, cls)


def record(truth: TruthParams, plans: list[Plan]) -> _Recording:
    rec = _Recording()

    class Link(lockstep_mod.LockstepLink):
        def send_duty(self, duties: Sequence[float], *, enable: bool = True) -> int:
            rec.duties.append(tuple(duties))
            rec.ticks += 1
            return super().send_duty(duties, enable=enable)

    def run() -> None:
        for plan in plans:
            before = rec.ticks
            execute_open_loop(plan, Link(truth))
            rec.plan_ticks.append(rec.ticks - before)

    _patched(_recorded_classes(rec), run)
    return rec


def _cpu_s(fn: Callable[[], None]) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def _host_encode(truth: TruthParams, rec: _Recording) -> float:
    class Sink(FirmwareEmulator):
        def receive(self, data: bytes, now_s: float) -> None:
            pass

    holder: list[lockstep_mod.LockstepLink] = []
    _patched({"FirmwareEmulator": Sink}, lambda: holder.append(lockstep_mod.LockstepLink(truth)))
    send = holder[0].send_duty

    def run() -> None:
        for d in rec.duties:
            send(d)

    return _cpu_s(run)


def _armed_emulator(truth: TruthParams) -> FirmwareEmulator:
    emu = FirmwareEmulator(SimulatedRobot(truth))
    emu.advance(0.0)
    for seq, code in enumerate((CommandCode.HELLO, CommandCode.ARM), start=60000):
        emu.receive(encode(Command(seq, code)), 0.0)
    emu.take_output()
    return emu


def _emulator_receive(truth: TruthParams, rec: _Recording) -> float:
    setpoints = [f for f in rec.setpoint_frames if isinstance(FrameReader().feed(f)[0], Setpoint)]
    emu = _armed_emulator(truth)
    receive = emu.receive

    def run() -> None:
        for frame in setpoints:
            receive(frame, 0.0)

    return _cpu_s(run)


def _plant(truth: TruthParams, rec: _Recording) -> float:
    robot = SimulatedRobot(truth)
    step, enc, pose, reset = robot.step, robot.encoder_counts, robot.true_pose, robot.reset
    calls = rec.plant_calls

    def run() -> None:
        for c in calls:
            name = c[0]
            if name == "step":
                step(c[1], c[2])
            elif name == "encoder_counts":
                enc()
            elif name == "true_pose":
                pose()
            else:
                reset(c[1])

    return _cpu_s(run)


class _CountsPlant:
    """Hands out recorded encoder counts, one tuple per call."""

    def __init__(self, motor_count: int, counts: list[tuple[int, ...]]) -> None:
        self.motor_count = motor_count
        self._counts: Iterator[tuple[int, ...]] = iter(counts)
        self._first = counts[0]

    def step(self, duty: Sequence[float], dt_s: float) -> None:
        pass

    def encoder_counts(self) -> tuple[int, ...]:
        return next(self._counts, self._first)


def _telemetry_encode(truth: TruthParams, rec: _Recording) -> float:
    emu = FirmwareEmulator(_CountsPlant(truth.motor_count, rec.counts))
    frame = emu._telemetry_frame  # the emulator's own per-tick packing

    def run() -> None:
        for _ in range(len(rec.counts)):
            frame()

    return _cpu_s(run)


def _host_decode(rec: _Recording) -> float:
    feed = FrameReader().feed

    def run() -> None:
        for chunk in rec.output:
            feed(chunk)

    return _cpu_s(run)


class _StillRobot:
    def __init__(self) -> None:
        self._pose = Pose2D(0.1, 0.2, 0.3)

    def true_pose(self) -> Pose2D:
        return self._pose


def _camera(truth: TruthParams, rec: _Recording) -> float:
    calls = rec.camera_calls

    def run() -> None:
        robot, spec = _StillRobot(), truth.camera
        update = drain = None
        for c in calls:
            name = c[0]
            if name == "update":
                update(c[1])  # type: ignore[misc]
            elif name == "drain":
                drain()  # type: ignore[misc]
            else:
                cam = SimulatedCamera.from_spec(robot, spec, seed=1)
                update, drain = cam.update, cam.drain

    return _cpu_s(run)


def _run_source(plans: list[Plan], rec: _Recording, dt_s: float = 0.01) -> float:
    sources = [make_source(PlanRun(plan, None, 1.0), plan.geometry.motor_count) for plan in plans]

    def run() -> None:
        for source, ticks in zip(sources, rec.plan_ticks, strict=True):
            step = source.step
            for k in range(ticks):
                step(k * dt_s, dt_s, None, 0.0)

    return _cpu_s(run)


def _whole(truth: TruthParams, plans: list[Plan]) -> float:
    def run() -> None:
        for plan in plans:
            execute_open_loop(plan, lockstep_mod.LockstepLink(truth))

    return _cpu_s(run)


def layer_costs_us(truth: TruthParams, plans: list[Plan], rounds: int) -> dict[str, float]:
    """µs of CPU time per tick (setpoint sent) of each layer and of the whole path (medians
    over ``rounds`` replays), and ``rest``: the whole less the layers."""
    rec = record(truth, plans)
    timers: dict[str, Callable[[], float]] = {
        "whole": lambda: _whole(truth, plans),
        "host_encode": lambda: _host_encode(truth, rec),
        "emulator_receive": lambda: _emulator_receive(truth, rec),
        "plant": lambda: _plant(truth, rec),
        "telemetry_encode": lambda: _telemetry_encode(truth, rec),
        "host_decode": lambda: _host_decode(rec),
        "camera": lambda: _camera(truth, rec),
        "run_source": lambda: _run_source(plans, rec),
    }
    out = {k: statistics.median(t() for _ in range(rounds)) / rec.ticks * 1e6 for k, t in timers.items()}
    out["rest"] = out["whole"] - sum(out[k] for k in LAYERS)
    return out
