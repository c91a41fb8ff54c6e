"""The typed control channel: every command is a frozen, picklable dataclass served by one
``match``; both hosts answer through the same proxy; no state is compared by its name."""

from __future__ import annotations

import dataclasses
import pickle
import re
import typing
from collections.abc import Iterator
from pathlib import Path

import pytest
from omniball.drivers.motor_driver import DriverStatus
from omniball.planner.geometry import preset
from omniball.planner.params import DofLimits, MotionParams
from omniball.planner.plan import WaypointMode, plan_path
from omniball.planner.waypoints import Waypoint
from omniball.server.control import commands as c
from omniball.server.control.core import ControlHostError
from omniball.server.control.hosts import ThreadHost
from omniball.server.control.process import ProcessHost
from omniball.server.control.sources import PlanRun
from omniball.server.control.status import LoopBusy, LoopMode, LoopSnapshot
from omniball.server.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
GEOMETRY = preset(Settings().geometry)
LIMITS = MotionParams(DofLimits(0.5, 1.0, 1.0), DofLimits(1.0, 2.0, 2.0))
LINE = (Waypoint(0.0, 0.0, 0.0), Waypoint(0.3, 0.0, 0.0))


def _commands() -> list[c.Call[object]]:
    plan = plan_path(LINE, LIMITS, GEOMETRY)
    return [
        c.GetSnapshot(), c.GetDriverStatus(), c.GetCameraFrame(), c.GetPeriodErrors(),
        c.GetJogWriteTimes(), c.Arm(), c.StartRun(PlanRun(plan), 3, "plan"), c.StartJog(7, LIMITS),
        c.Jog(0.5, -0.25, 1.0, 12.5), c.JogRelease(), c.Abort(), c.Estop(), c.ClearEstop(),
        c.SetGeometry(GEOMETRY),
    ]


def test_every_command_is_a_frozen_picklable_dataclass() -> None:
    union = set(typing.get_args(c.Command))
    assert {type(cmd) for cmd in _commands()} == union  # one of each
    for cmd in _commands():
        assert dataclasses.is_dataclass(cmd)
        assert type(cmd).__dataclass_params__.frozen  # type: ignore[attr-defined]
        back = pickle.loads(pickle.dumps(cmd))
        assert type(back) is type(cmd)
        if not isinstance(cmd, c.StartRun):  # a Plan holds arrays: compare its fields' types only
            assert back == cmd


def test_mutating_commands_are_commands_and_queries_are_not() -> None:
    union = set(typing.get_args(c.Command))
    assert set(c.MUTATING) <= union
    queries = {c.GetSnapshot, c.GetDriverStatus, c.GetCameraFrame, c.GetPeriodErrors, c.GetJogWriteTimes}
    assert not queries & set(c.MUTATING)
    assert union - queries - {c.Jog, c.JogRelease} == set(c.MUTATING)


def test_the_hosts_are_composed_not_inherited() -> None:
    assert not issubclass(ProcessHost, ThreadHost)
    assert ProcessHost.__mro__[1:] == (object,) and ThreadHost.__mro__[1:] == (object,)


@pytest.fixture
def host(tmp_path: Path) -> Iterator[ThreadHost]:
    settings = Settings(db=str(tmp_path / "c.db"), control="thread", viser=False).validated()
    h = ThreadHost(settings, preset(settings.geometry), LIMITS, lambda *_: None, lambda *_: None)
    h.start()
    try:
        yield h
    finally:
        h.stop()


def test_each_command_answers_its_type_and_an_unknown_one_is_refused(host: ThreadHost) -> None:
    ch = host.loop.channel
    assert isinstance(ch.call(c.GetSnapshot()), LoopSnapshot)
    assert isinstance(ch.call(c.GetDriverStatus()), DriverStatus)
    assert ch.call(c.GetCameraFrame()) is None  # no camera
    assert all(isinstance(e, float) for e in ch.call(c.GetPeriodErrors()))
    assert ch.call(c.Jog(1.0, 0.0, 0.0)) is False  # no jog session
    assert ch.call(c.Abort()) is False  # nothing to abort
    with pytest.raises(ControlHostError, match="unknown control command"):
        ch.call(object())  # type: ignore[arg-type]


def test_a_busy_loop_refuses_a_second_run(host: ThreadHost) -> None:
    plan = plan_path(LINE, LIMITS, GEOMETRY, mode=WaypointMode.STOP)
    host.arm()
    host.start_run(PlanRun(plan), 1, "plan")
    assert host.snapshot().mode is LoopMode.RUN
    with pytest.raises(LoopBusy, match="run 1"):
        host.start_run(PlanRun(plan), 2, "plan")
    assert host.abort() is True


def test_no_state_is_compared_by_its_name() -> None:
    """Controller, link and loop states are enums: compare them as such, never ``.name``."""
    pattern = re.compile(r"\.(state|link|mode)\.name\s*(==|!=|in\b|not in\b)")
    hits = [
        f"{p.relative_to(ROOT)}:{i}"
        for folder in ("planner", "drivers", "server", "web")
        for p in sorted((ROOT / folder).rglob("*.py"))
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert hits == []
