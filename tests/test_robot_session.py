"""A live executor depends on a narrow robot session (``RobotSession``), not on the console
service: it runs on any object with those few methods. Here a scripted session stands in
for the console, so the executor's part of the protocol (start, poll and renew, stop on
cancel or timeout, the end's reason) is checked call by call."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import pytest
from omniball.planner.calibrate import Dof
from omniball.planner.calibrate_update import probe_schedule
from omniball.planner.geometry import preset
from omniball.planner.params import ATOM_GEN2
from omniball.planner.state import Pose2D
from omniball.server.control.sources import RunSpec
from omniball.server.lab.executors import Cancelled, ExecutorError, RunContext
from omniball.server.lab.live_executor import LiveExecutor, RobotSession
from omniball.server.lab.robot_model import RobotModel
from omniball.server.settings import Settings
from omniball.server.storage import RunKind, RunStatus

GEOMETRY = preset("diamond-4")
MODEL = RobotModel(ATOM_GEN2, GEOMETRY)
HOME = Pose2D(0.2, -0.1, 0.3)
CTX = RunContext(RunKind.CALIBRATION, 3, 5, {"iteration": 1, "dof": "linear"})


@dataclass
class ScriptedSession:
    """A robot standing at ``pose``; every run ends with ``status`` after ``polls`` polls
    (never, if ``status`` is None)."""

    pose: Pose2D | None = HOME
    status: RunStatus | None = None
    polls: int = 3
    reason: str | None = None
    settings: Settings = field(default_factory=Settings)
    #: (kind, client, meta, session_id, param_set_id) of each start_spec
    started: list[tuple[RunKind, str, dict[str, object], int | None, int | None]] = field(
        default_factory=list
    )
    checked: list[str] = field(default_factory=list)
    waits: int = 0
    renewed: list[str] = field(default_factory=list)
    stops: int = 0

    def robot_label(self) -> str:
        return "robot scripted /dev/null"

    def measured_pose(self) -> Pose2D | None:
        return self.pose

    def check_spec(self, spec: RunSpec, what: str = "") -> None:
        self.checked.append(what)

    def start_spec(
        self,
        spec: RunSpec,
        kind: RunKind,
        client: str,
        *,
        meta: Mapping[str, object],
        session_id: int | None = None,
        param_set_id: int | None = None,
    ) -> int:
        self.started.append((kind, client, dict(meta), session_id, param_set_id))
        self.waits = 0
        return len(self.started)

    def wait_run(self, run_id: int, timeout_s: float) -> RunStatus | None:
        self.waits += 1
        time.sleep(min(timeout_s, 0.001))
        return self.status if self.status is not None and self.waits > self.polls else None

    def end_reason(self, run_id: int) -> str | None:
        return self.reason

    def renew_control(self, client: str) -> None:
        self.renewed.append(client)

    def stop_run(self) -> bool:
        self.stops += 1
        return True


def _executor(session: RobotSession, cancelled: Callable[[], bool] | None = None) -> LiveExecutor:
    return LiveExecutor(session, "operator", cancelled=cancelled, poll_s=0.005)


def test_the_executor_takes_its_label_and_home_from_the_session() -> None:
    session = ScriptedSession()
    ex = _executor(session)
    assert ex.label == "robot scripted /dev/null"
    assert ex.home == pytest.approx(session.pose)
    assert session.started == [] and session.stops == 0  # only read the pose


def test_no_measured_pose_is_refused_naming_the_pose_source() -> None:
    with pytest.raises(ExecutorError, match=r"no measured pose.*--pose"):
        _executor(ScriptedSession(pose=None))


def test_cancel_mid_run_stops_it_after_renewing_the_lease_while_it_streamed() -> None:
    session = ScriptedSession()
    ex = _executor(session, cancelled=lambda: session.waits >= 4)
    sched = probe_schedule(Dof.LINEAR, ATOM_GEN2, GEOMETRY)
    with pytest.raises(Cancelled):
        ex.run_schedule(None, sched, MODEL, CTX)  # type: ignore[arg-type]  # no run completes: no db read
    assert session.checked[0] == "the linear probe"  # the one check, before anything moves
    # The probe starts 5.5 m behind home: the first run is the return there, as this client.
    kind, client, meta, session_id, param_set_id = session.started[0]
    assert (kind, client, meta["role"]) == (RunKind.CALIBRATION, "operator", "return")
    assert (session_id, param_set_id) == (5, 3)
    assert len(session.started) == 1
    assert session.stops == 1
    assert session.renewed and set(session.renewed) == {"operator"}


def test_a_run_that_ends_other_than_completed_raises_with_the_sessions_reason() -> None:
    session = ScriptedSession(status=RunStatus.ESTOPPED, reason="e-stop pressed by browser 1")
    ex = _executor(session)
    sched = probe_schedule(Dof.ANGULAR, ATOM_GEN2, GEOMETRY)
    with pytest.raises(ExecutorError, match=r"run 1 ended estopped: e-stop pressed by browser 1"):
        ex.run_schedule(None, sched, MODEL, CTX)  # type: ignore[arg-type]
    assert session.stops == 0  # it ended by itself
