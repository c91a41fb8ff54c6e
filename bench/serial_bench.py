"""Setpoint streaming benchmark for SerialMotorDriver over a pty.

The controller side is the firmware emulator behind a pty (drivers/sim/pty_link.py), which
paces bytes at the configured baud rate, so wire time is modelled, unlike a bare pty
(about 1000x faster than 115200 baud). For each rate the script streams setpoints for
``--seconds`` with absolute-deadline scheduling: each deadline is t0 + k/rate, perf_counter
plus sleep to it, never "sleep one period". It prints:

  * period error: |interval between consecutive sends - 1/rate|, and lateness vs deadline;
  * loss: setpoints sent, accepted by the emulator, distinct seqs echoed by telemetry
    (at most the telemetry rate), and the driver's setpoints_lost estimate;
  * RTT (setpoint write -> first telemetry echoing it, includes up to one telemetry period);
  * computed wire use at 115200 and 1 Mbaud (8N1, 10 bit/byte).

Run: ``.venv/bin/python bench/serial_bench.py [--seconds 10] [--rates 100 200]``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

from omniball.drivers.protocol import ControllerState, Fault, Setpoint, Telemetry, encode
from omniball.drivers.serial_driver import SerialMotorDriver

MOTORS = 4
BITS_PER_BYTE = 10  # 8N1
WIRE_BAUDS = (115_200, 1_000_000)
TELEMETRY_HZ = 100.0


def percentile(values: Sequence[float], q: float) -> float:
    """Nearest-rank percentile (q in [0, 100]); NaN for no values."""
    if not values:
        return math.nan
    ordered = sorted(values)
    rank = max(1, math.ceil(q / 100 * len(ordered)))
    return ordered[rank - 1]


@dataclass(frozen=True, slots=True)
class RunResult:
    rate_hz: float
    sent: int
    accepted: int
    echoed: int
    lost_estimate: int
    crc_errors: int
    period_err_ms: tuple[float, float, float]  # p50, p99, max of |interval - period|
    late_ms: tuple[float, float, float]  # p50, p99, max of send time - deadline
    rtt_ms: tuple[float, float, float]  # p50, p99, max
    reconnects: int
    last_error: str | None
    emulator_notes: str  # stale/wrong-count setpoints, watchdog trips, final state


def frame_sizes() -> tuple[int, int]:
    """Wire bytes of a 4-motor SETPOINT and TELEMETRY frame (COBS overhead is fixed)."""
    sp = encode(Setpoint(0, True, (0,) * MOTORS))
    tel = encode(Telemetry(0, 0, (0,) * MOTORS, (0,) * MOTORS, Fault.NONE, ControllerState.ARMED))
    return len(sp), len(tel)


def stream(driver: SerialMotorDriver, rate_hz: float, seconds: float) -> list[tuple[float, float]]:
    """Send setpoints on absolute deadlines; return (deadline, actual send time) pairs."""
    period = 1.0 / rate_hz
    n = round(seconds * rate_hz)
    t0 = time.perf_counter() + 0.05
    out: list[tuple[float, float]] = []
    for k in range(n):
        deadline = t0 + k * period
        delay = deadline - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        actual = time.perf_counter()
        phase = 2 * math.pi * k / n
        driver.send_duty([0.5 * math.sin(phase + i) for i in range(MOTORS)])
        out.append((deadline, actual))
    return out


def run(rate_hz: float, seconds: float, baudrate: int) -> RunResult:
    from omniball.drivers.sim.firmware import FirmwareEmulator, NullPlant
    from omniball.drivers.sim.pty_link import PtyFirmware

    emulator = FirmwareEmulator(NullPlant(MOTORS), telemetry_period_s=1 / TELEMETRY_HZ)
    with PtyFirmware(emulator, baudrate=baudrate) as link:
        driver = SerialMotorDriver(
            link.device_path, motor_count=MOTORS, baudrate=baudrate,
            telemetry_period_s=1 / TELEMETRY_HZ, rtt_window=1_000_000,
        )  # fmt: skip
        with driver:
            driver.arm()
            accepted0 = emulator.counters.setpoints_accepted
            times = stream(driver, rate_hz, seconds)
            time.sleep(0.1)  # let the last echoes arrive
            st = driver.status()
            rtts = driver.rtt_samples_ms()
            c = emulator.counters
            accepted = c.setpoints_accepted - accepted0
            notes = (
                f"stale {c.setpoints_stale}, wrong count {c.setpoints_wrong_motor_count}, "
                f"watchdog trips {c.watchdog_trips}, bad rx frames {c.frames_rx_bad}, "
                f"final state {emulator.state.name}"
            )
    period_ms = 1e3 / rate_hz
    intervals = [(b[1] - a[1]) * 1e3 for a, b in itertools.pairwise(times)]
    period_err = [abs(i - period_ms) for i in intervals]
    late = [(actual - deadline) * 1e3 for deadline, actual in times]

    def stats3(v: Sequence[float]) -> tuple[float, float, float]:
        return percentile(v, 50), percentile(v, 99), max(v, default=math.nan)

    return RunResult(
        rate_hz, len(times), accepted, len(rtts), st.stats.setpoints_lost, st.stats.crc_errors,
        stats3(period_err), stats3(late), stats3(rtts), st.stats.reconnects, st.last_error,
        notes,
    )  # fmt: skip


def wire_table(rates: Sequence[float]) -> list[str]:
    sp, tel = frame_sizes()
    lines = [f"wire use (8N1, {MOTORS} motors): SETPOINT {sp} B, TELEMETRY {tel} B per frame"]
    for baud in WIRE_BAUDS:
        bytes_s = baud / BITS_PER_BYTE
        parts = [f"  {baud:>9} baud: SETPOINT {sp / bytes_s * 1e3:.3f} ms/frame"]
        parts += [f"{r:g} Hz {r * sp / bytes_s:.1%} TX" for r in rates]
        parts.append(
            f"TELEMETRY {tel / bytes_s * 1e3:.3f} ms/frame, {TELEMETRY_HZ:g} Hz "
            f"{TELEMETRY_HZ * tel / bytes_s:.1%} RX"
        )
        lines.append(", ".join(parts))
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="stream time per rate")
    parser.add_argument("--rates", type=float, nargs="+", default=[100.0, 200.0])
    parser.add_argument("--baud", type=int, default=115_200, help="emulated wire baud rate")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        parser.error(f"--seconds={args.seconds}: must be > 0 and finite")
    print(f"link: firmware emulator on a pty, paced at {args.baud} baud; telemetry 100 Hz")
    for rate in args.rates:
        r = run(rate, args.seconds, args.baud)
        print(f"\n{r.rate_hz:g} Hz for {args.seconds:g} s")
        print(
            "  period error ms  p50 {:.3f}  p99 {:.3f}  max {:.3f}".format(*r.period_err_ms)
        )
        print("  lateness ms      p50 {:.3f}  p99 {:.3f}  max {:.3f}".format(*r.late_ms))
        print(
            f"  setpoints sent {r.sent}, accepted by controller {r.accepted} "
            f"(loss {r.sent - r.accepted}), echoed seqs {r.echoed}, "
            f"driver lost-estimate {r.lost_estimate}, bad frames {r.crc_errors}"
        )
        print("  RTT ms           p50 {:.2f}  p99 {:.2f}  max {:.2f}".format(*r.rtt_ms))
        print(f"  controller: {r.emulator_notes}")
        if r.reconnects or r.last_error:
            print(f"  link: {r.reconnects} reconnects, last error: {r.last_error}")
    print()
    print("\n".join(wire_table(args.rates)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
