"""The control loop's hot path: one twist mixed without allocating is exactly ``mix``; with
``gc_between_runs`` (the control process) the heap is frozen at start, the collector never
runs while a run is active, and it runs after each run ends."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from omniball.planner.geometry import PRESETS, mix
from omniball.planner.state import Twist2D
from omniball.server.control.mixer import TwistMixer

speeds = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(PRESETS)), speeds, speeds, st.floats(-20.0, 20.0, allow_nan=False))
def test_twist_mixer_is_exactly_mix(name: str, vx: float, vy: float, wz: float) -> None:
    geometry = PRESETS[name]
    mixer = TwistMixer(geometry)
    mixer.duty(Twist2D(0.3, -0.2, 1.0))  # a previous tick's values must not leak
    want = mix(geometry, np.array([vx]), np.array([vy]), np.array([wz])).duty[0]
    got = mixer.duty(Twist2D(vx, vy, wz))
    assert got == tuple(float(d) for d in want)
    assert all(type(d) is float for d in got)


_CHILD = textwrap.dedent(
    """
    import gc, time
    from omniball.drivers.motor_driver import DriverStatus, LinkState, LinkStats
    from omniball.drivers.protocol import ControllerState, Fault
    from omniball.planner.geometry import PRESETS
    from omniball.planner.params import DofLimits, MotionParams
    from omniball.planner.plan import plan_path
    from omniball.planner.waypoints import Waypoint
    from omniball.server.control.loop import ControlLoop
    from omniball.server.control.recorder import RunRecorder
    from omniball.server.control.sources import PlanRun

    geometry = PRESETS[sorted(PRESETS)[0]]
    n = geometry.motor_count
    status = DriverStatus(LinkState.CONNECTED, ControllerState.ARMED, Fault.NONE, None, None, True,
                          LinkStats(0, 0, 0, 0, None, None, 0, 0), None)

    class Driver:
        def send_duty(self, d): pass
        def stop(self): pass
        def status(self): return status

    class NoPose:
        def latest(self): return None

    collections = []
    gc.callbacks.append(lambda phase, info: phase == "start" and collections.append(time.monotonic()))
    ended = []
    lim = MotionParams(DofLimits(0.5, 1.0, 1.0), DofLimits(1.0, 2.0, 2.0))
    loop = ControlLoop(Driver(), NoPose(), geometry, lim, lambda *a: ended.append(time.monotonic()),
                       gc_between_runs=True)
    loop.start()
    assert not gc.isenabled() and gc.get_freeze_count() > 0
    plan = plan_path((Waypoint(0.0, 0.0, 0.0), Waypoint(0.2, 0.0, 0.0)), lim, geometry)
    time.sleep(0.1)
    begun = time.monotonic()
    loop.start_run(PlanRun(plan, hold_s=0.1), 1, RunRecorder(n, lambda row: None, plan))
    garbage = []
    while not ended and time.monotonic() - begun < 10.0:
        for _ in range(2000):  # cycles that only the collector frees
            a = []; a.append(a); garbage.append(a)
        garbage.clear()
        time.sleep(0.01)
    time.sleep(0.3)
    loop.stop()
    assert ended, "the run did not end"
    during = [t for t in collections if begun <= t <= ended[0] - 0.05]
    after = [t for t in collections if t > ended[0] - 0.05]
    print(len(during), len(after))
    """
)


def test_the_collector_runs_between_runs_only() -> None:
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    during, after = (int(v) for v in out.stdout.split())
    assert during == 0
    assert after >= 1
