"""The whole console with the AVR firmware in the loop: `omniball serve --robot sim --mcu avr`
(real uvicorn, SQLite, the serial driver, the simulator process running the C firmware on a
simulated ATmega2560 whose PWM/DIR pins drive the plant and whose encoder pins count its
wheels), one run end to end."""

from __future__ import annotations

import json
import time
from pathlib import Path

from tests.firmware_build import build
from tests.serverproc import start_server, wait_for

ROOT = Path(__file__).resolve().parent.parent


def _run_line(tmp: Path, mcu: str) -> tuple[dict[str, float], float, str]:
    """Start a console on ``mcu``, run examples/line_3m.json; (metrics, wall s, server log)."""
    waypoints = json.loads((ROOT / "examples" / "line_3m.json").read_text())["waypoints"]
    tmp.mkdir()
    srv = start_server(tmp, "--mcu", mcu, timeout_s=90.0)  # a loaded CI box starts slowly
    try:
        with srv.client(lease=True) as c:
            t0 = time.monotonic()
            r = c.post("/api/runs", json={"waypoints": waypoints})
            assert r.status_code == 201, r.text
            run_id = r.json()["id"]
            run: dict[str, object] = {}

            def done() -> bool:
                nonlocal run
                run = c.get(f"/api/runs/{run_id}").json()
                return run["status"] != "running"

            assert wait_for(done, 60.0, 0.1), "the run did not finish"
            wall_s = time.monotonic() - t0
            status = c.get("/api/status").json()
        assert run["status"] == "completed", run
        metrics = run["metrics"]
        assert isinstance(metrics, dict)
        assert status["link"] == "connected", status
    finally:
        code = srv.stop()
    assert code == 0, srv.output()
    return metrics, wall_s, srv.output()


def test_console_run_with_the_avr_firmware_in_the_loop(tmp_path: Path) -> None:
    build("avr")
    build("sim")
    m, wall_s, log = _run_line(tmp_path / "avr", "avr")
    assert "AVR firmware on simavr" in log  # the simulator process ran the firmware, not the emulator
    print(
        f"line_3m with the AVR firmware: final error {m['final_position_error_m']:.4f} m / "
        f"{m['final_heading_error_deg']:.3f} deg, run {wall_s:.2f} s"
    )
    # The robot moved because the chip's pins drove it: it travelled the 3 m line open loop,
    # with the simulated robot's own error, within the bound tests/test_api.py sets for the
    # same run behind the Python emulator (timed runs are too noisy to compare one by one;
    # `omniball experiment all --live` with OMNIBALL_MCU=avr/python compares means).
    assert 0.0 < m["final_position_error_m"] < 1.0
    assert abs(m["duration_s"] - m["planned_duration_s"]) < 0.1
    assert m["recorded_s"] > m["duration_s"]
