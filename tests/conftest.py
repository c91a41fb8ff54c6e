"""Test configuration.

Hypothesis runs derandomized by default, so `make test` and CI see the same examples every time
(a red CI must mean a real regression); `HYPOTHESIS_PROFILE=explore` searches with fresh random
examples and more of them, to find new failures locally.

`make test PYTEST_WORKERS=2` runs pytest on two workers (pytest-xdist; pyproject's addopts
choose `--dist loadgroup`). A work unit is an ``xdist_group``: by default each module is one, so a module's
module-scoped server and browser are started once and tests that build on each other run in
file order on one worker. The modules in ``SERIAL`` read the wall clock against a bound (a pty's
baud pacing, a watchdog, a serial timeout, the e-stop deadline, the writer's commit interval):
they are one unit, ``serial``, so no two of them ever run at the same time. The units in
``HEAVY_FIRST`` (the longest, from `--durations`) are handed out first, so neither worker ends
the run alone on a long module. Without ``-n`` none of this changes what or how a test runs.
"""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

settings.register_profile("repeatable", derandomize=True, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))

#: Modules with a wall-clock bound, all in work unit "serial" (run one at a time), and why.
SERIAL = {
    "test_firmware.py": "9600-baud pty pacing (a 30 ms round-trip bound), the watchdog on a pty",
    "test_firmware_avr.py": "the 1 Mbaud stream from the simulated ATmega2560, its latency",
    "test_firmware_console.py": "a run's duration against the plan with the AVR firmware in the loop",
    "test_conformance.py": "the 200 ms and 50 ms watchdogs and the telemetry rate on a pty",
    "test_serial_driver.py": "serial write timeout, stale telemetry after three periods, unplug in 0.5 s",
    "test_roboclaw.py": "the RoboClaw serial timeout within one step, the 10 ms inter-byte gap",
    "test_roboclaw_console.py": "the serial timeout when the host goes silent, the jog dead-man",
    "test_stop_paths.py": "e-stop answered within 100 ms, the jog dead-man, link loss",
    "test_service.py": "e-stop zeroes the duty within two periods, link loss mid-run",
    "test_service_events.py": "the emulator's watchdog trips when setpoints stop, pty unplug",
    "test_sample_loss.py": "an 8 s database lock against the writer's memory budget",
    "test_sigkill.py": "a SIGKILL loses at most one commit interval",
    "test_storage.py": "the writer commits within its interval, SIGKILL loses at most one",
    "test_api_jog_crash.py": "the jog dead-man over the websocket, SIGKILL mid-run",
    "test_arena_loop.py": "the arena bound in the real 100 Hz loop on a pty",
    "test_loop_realtime.py": "the collector never runs while a run is active",
}

#: The longest work units first (measured with `--durations`); the rest follow in file order.
HEAVY_FIRST = (
    "serial",
    "test_page_operator.py",
    "test_browser.py",
    "test_page_map.py",
    "test_live.py",
    "test_contract.py",
    "test_lease.py",
    "test_page_safety.py",
    "test_access.py",
    "test_sim_process.py",
    "test_serve_camera.py",
    "test_api_live.py",
    "test_no_partial_writes.py",
    "test_foxglove_live.py",
)


def pytest_configure(config: pytest.Config) -> None:
    if not config.pluginmanager.hasplugin("xdist"):  # xdist registers it itself
        config.addinivalue_line("markers", "xdist_group(name): tests of one name run on one worker")


def _group(item: pytest.Item) -> str:
    mark = item.get_closest_marker("xdist_group")
    if mark is not None:
        return str(mark.args[0] if mark.args else mark.kwargs.get("name", "default"))
    name = item.path.name
    return "serial" if name in SERIAL else name


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(_group(item)))
    if os.environ.get("PYTEST_XDIST_WORKER"):  # the order the controller hands units out in
        rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
        items.sort(key=lambda item: rank.get(_group(item), len(rank)))  # stable: file order kept
