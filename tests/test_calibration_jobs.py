"""Refusals of a calibration job before it starts, in the jobs layer and in the console's
calibrations part: the jobs layer raises the planner's InvalidParameter (naming the body's
key) or the service's Busy, never an HTTP status; the console turns a bad key into a
FieldRejected whose message is the rule (what the page shows), not a JSON list."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pytest
from omniball.planner.errors import InvalidParameter
from omniball.planner.state import Pose2D
from omniball.server.calibration.jobs import CalibrationJobs
from omniball.server.console.calibrations import Calibrations
from omniball.server.console.ownership import Ownership
from omniball.server.console.runs import FieldRejected
from omniball.server.settings import RobotKind, Settings
from omniball.web.service import Busy, ClientInfo, ClientKind, NotOwner


@dataclass
class _Snapshot:
    measured_pose: Pose2D | None
    run_id: int | None


@dataclass
class _Host:
    """The two things a job's start reads of the control host."""

    pose: Pose2D | None = None
    run_id: int | None = None

    def snapshot(self) -> _Snapshot:
        return _Snapshot(self.pose, self.run_id)


def _never(_cancelled: Any) -> Any:
    raise AssertionError("a refused job makes no executor")


def _start(body: dict[str, Any], host: _Host, robot: RobotKind = RobotKind.SIM) -> Any:
    # db None: a refused job never reaches the database (its thread is not started).
    return CalibrationJobs().start(Settings(robot=robot), None, host, body, _never)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("body", "robot", "field", "text"),
    [
        ({"executor": "sim"}, RobotKind.SIM, "executor", "executor = 'sim': must be 'virtual' or 'live'"),
        ({"executor": "virtual"}, RobotKind.SERIAL, "executor",
         "executor = 'virtual': the virtual clock needs --robot sim; use 'live'"),
        ({"repeat": 0}, RobotKind.SIM, "repeat", "repeat = 0: must be an integer within [1, 100]"),
        ({"colour": "red"}, RobotKind.SIM, "colour", "colour = 'red': unknown field"),
    ],
)  # fmt: skip
def test_a_bad_body_is_an_invalid_parameter_naming_its_key(
    body: dict[str, Any], robot: RobotKind, field: str, text: str
) -> None:
    with pytest.raises(InvalidParameter) as err:
        _start(body, _Host(Pose2D(0.0, 0.0, 0.0)), robot)
    assert err.value.field == field
    assert str(err.value).startswith(text)
    assert not hasattr(err.value, "status")  # no HTTP status in this layer


@pytest.mark.parametrize(
    ("body", "host", "text"),
    [
        ({"executor": "live"}, _Host(pose=None),
         "executor = 'live': no measured pose (--pose auto); calibration needs one"),
        ({}, _Host(pose=None, run_id=7), "a run is in progress; calibrate when the robot is idle"),
    ],
)  # fmt: skip
def test_a_job_that_cannot_start_now_is_busy(body: dict[str, Any], host: _Host, text: str) -> None:
    with pytest.raises(Busy) as err:
        _start(body, host)
    assert str(err.value) == text


def test_the_console_refuses_a_bad_key_with_its_rule_and_field_and_checks_the_lease_first() -> None:
    lease = Ownership(lambda *_: None)
    operator = lease.open(ClientInfo("browser 1", ClientKind.PAGE))
    other = lease.open(ClientInfo("browser 2", ClientKind.PAGE))
    calibrations = Calibrations(Settings(), None, _Host(), lease, None)  # type: ignore[arg-type]
    with pytest.raises(FieldRejected) as err:
        calibrations.start({"executor": "sim"}, operator)
    assert err.value.field == "executor"
    assert str(err.value) == "executor = 'sim': must be 'virtual' or 'live'"
    with pytest.raises(NotOwner, match="held by browser 1"):
        calibrations.start({"executor": "sim"}, other)
