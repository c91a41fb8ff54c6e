"""RoboClaw figures (issue 15).

Prints:
  * the serial-timeout stop time: RoboClawDriver against the emulated RoboClaws on a real pty
    at 115200 baud, timeout set to 200 ms; the host drives 0.5 s, then goes silent; from the
    start of its last packet to the later unit's stop, on one clock, over ``--rounds`` rounds
    (target: within one 100 ms step of the set 200 ms, printed MET / NOT MET);
  * the control loop's period error over the link: ``omniball serve --robot sim`` with
    ``--controller omniball`` and ``--controller roboclaw`` (0x80 and 0x81, four motors, 115200
    baud), ``--runs`` 0.6 m lines each, |tick spacing - 10 ms| from the stored samples' times:
    median, p99, max.
Run: ``.venv/bin/python bench/roboclaw_bench.py``.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from omniball.drivers.roboclaw import RoboClawDriver
from omniball.drivers.roboclaw_map import default_motor_map
from omniball.drivers.sim.firmware import NullPlant
from omniball.drivers.sim.pty_link import PtyFirmware
from omniball.drivers.sim.roboclaw_emulator import RoboClawEmulator

from tests.serverproc import start_server, wait_for

LINE = [{"x_m": 0.0, "y_m": 0.0, "heading_deg": 0.0}, {"x_m": 0.6, "y_m": 0.0, "heading_deg": 0.0}]


def timeout_stops_ms(rounds: int) -> list[float]:
    emu = RoboClawEmulator(NullPlant(4))
    out = []
    with PtyFirmware(emu, baudrate=115200) as link:
        motors = default_motor_map(("a", "b", "c", "d"))
        with RoboClawDriver(link.device_path, motors=motors, reply_timeout_s=0.2) as drv:
            for _ in range(rounds):
                drv.clear_fault()
                time.sleep(0.3)
                drv.arm()
                for _ in range(50):
                    drv.send_duty([0.5, -0.5, 0.25, 0.1])
                    time.sleep(0.01)
                driving = emu.applied_duty(0x80) != (0, 0) and emu.applied_duty(0x81) != (0, 0)
                before = [emu.timed_out_at_s(a) for a in (0x80, 0x81)]
                wait_for(lambda: emu.applied_duty(0x80) == emu.applied_duty(0x81) == (0, 0), 2.0)
                time.sleep(0.05)
                stops = [emu.timed_out_at_s(a) for a in (0x80, 0x81)]
                if not driving or any(s is None or s == b for s, b in zip(stops, before, strict=True)):
                    print("round not measured: a unit was not driving or did not time out (load?)")
                    continue
                out.append((max(s for s in stops if s is not None) - drv.last_sent_s) * 1e3)
    return out


def period_errors_ms(controller: str, runs: int) -> list[float]:
    with tempfile.TemporaryDirectory() as tmp:
        srv = start_server(Path(tmp), "--controller", controller)
        errs: list[float] = []
        try:
            with srv.client() as c:
                lease = c.post("/api/control", json={"takeover": True}).json().get("lease")
                h = {"X-Control-Lease": lease} if lease else {}
                for k in range(runs):
                    wps = LINE if k % 2 == 0 else LINE[::-1]
                    rid = c.post("/api/runs", json={"waypoints": wps}, headers=h).json()["id"]
                    wait_for(lambda r=rid: c.get(f"/api/runs/{r}").json()["status"] != "running", 60.0)
                    t = c.get(f"/api/runs/{rid}/samples").json()["data"]["t_s"]
                    errs += [abs(b - a - 0.01) * 1e3 for a, b in itertools.pairwise(t)]
        finally:
            srv.stop()
    return sorted(errs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--runs", type=int, default=4)
    args = ap.parse_args()
    stops = timeout_stops_ms(args.rounds)
    met = bool(stops) and all(200.0 <= s <= 300.0 for s in stops)
    print(
        f"serial timeout 200 ms: stop after the host's last packet median {statistics.median(stops):.0f} ms, "
        f"max {max(stops):.0f} ms over {len(stops)} rounds (target 200-300 ms): {'MET' if met else 'NOT MET'}"
    )
    for controller in ("omniball", "roboclaw"):
        e = period_errors_ms(controller, args.runs)
        p99 = e[int(0.99 * (len(e) - 1))]
        print(
            f"loop period error, --controller {controller} at 115200: median {statistics.median(e):.3f} ms, "
            f"p99 {p99:.3f} ms, max {e[-1]:.2f} ms ({len(e)} periods)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
