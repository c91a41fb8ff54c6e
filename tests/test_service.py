"""ConsoleService in-process with the real stack below it (serial driver ↔ pty ↔ emulator ↔
simulated robot) and a real SQLite file: e-stop timing and link loss mid-run."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from omniball.drivers.protocol import ControllerState
from omniball.planner.plan import WaypointMode
from omniball.planner.waypoints import waypoints_from_json
from omniball.server.app import open_console
from omniball.server.console.service import ConsoleService
from omniball.server.control.hardware import Hardware
from omniball.server.control.hosts import ThreadHost
from omniball.server.settings import Settings
from omniball.server.storage import open_database

from tests.lease_util import operator
from tests.serverproc import wait_for

ROOT = Path(__file__).resolve().parent.parent
LINE = waypoints_from_json(json.loads((ROOT / "examples" / "line_3m.json").read_text()))


@pytest.fixture
def console(tmp_path: Path) -> Iterator[tuple[ConsoleService, Hardware]]:
    # The thread host runs the same loop in-process, so the test can watch the emulator.
    settings = Settings(db=str(tmp_path / "svc.db"), control="thread").validated()
    db = open_database(settings.db)
    svc = open_console(settings, db, api_base="http://127.0.0.1:1")
    assert isinstance(svc.host, ThreadHost)
    svc.start()
    try:
        yield svc, svc.host.hardware
    finally:
        svc.close()
        db.close()


def test_estop_zeroes_duty_within_two_periods_and_latches(console: tuple[ConsoleService, Hardware]) -> None:
    svc, hw = console
    assert hw.firmware is not None
    emu = hw.firmware.emulator
    run_id = svc.start_run(LINE, WaypointMode.STOP, operator(svc))
    assert wait_for(lambda: any(abs(d) > 0.05 for d in emu.applied_duty), 3.0)
    t0 = time.monotonic()
    svc.estop("anyone")  # no lease needed
    assert wait_for(lambda: all(d == 0.0 for d in emu.applied_duty), 0.5, 0.0005)
    elapsed = time.monotonic() - t0
    assert elapsed <= 2 * (1.0 / svc.settings.loop_hz), elapsed
    assert wait_for(lambda: emu.state is ControllerState.ESTOP, 0.5)
    time.sleep(0.5)
    assert emu.state is ControllerState.ESTOP  # latched
    assert all(d == 0.0 for d in emu.applied_duty)
    assert wait_for(lambda: svc.db.get_run(run_id).status.value == "estopped", 3.0)
    with pytest.raises(Exception, match="e-stop"):
        svc.start_run(LINE, WaypointMode.STOP, operator(svc))
    svc.clear_estop(operator(svc))
    assert wait_for(lambda: emu.state is ControllerState.DISARMED, 1.0)


def test_link_loss_mid_run_ends_faulted_and_keeps_samples(console: tuple[ConsoleService, Hardware]) -> None:
    svc, hw = console
    assert hw.firmware is not None
    run_id = svc.start_run(LINE, WaypointMode.STOP, operator(svc))
    time.sleep(1.0)
    hw.firmware.unplug()
    assert wait_for(lambda: svc.db.get_run(run_id).status.value != "running", 3.0)
    run = svc.db.get_run(run_id)
    assert run.status.value == "faulted"
    svc.db.flush_samples()
    assert svc.db.sample_count(run_id) >= 80  # ~1 s at 100 Hz before the unplug
    kinds = [e.kind.value for e in svc.db.list_events(run_id=run_id)]
    assert "fault" in kinds
    hw.firmware.replug()
    assert wait_for(lambda: svc.host.driver_status().link.value == "connected", 5.0)
    # After a reconnect nothing moves until re-armed: the controller rebooted DISARMED.
    assert hw.firmware.emulator.state is ControllerState.DISARMED
