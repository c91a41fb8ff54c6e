"""What is particular to the AVR firmware on simavr: the build (flash/RAM), the 1 Mbaud image,
the receive-to-apply latency the harness measures on the D13 probe, the encoder path through
real quadrature edges, and the harness's lifecycle (unique pty per instance, stop by signal)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from omniball.drivers.protocol import Ack, CommandCode, ControllerState
from omniball.drivers.sim.avr_link import AvrFirmware, duty_on_pins
from omniball.drivers.sim.firmware import NullPlant

from tests.firmware_build import build
from tests.test_firmware import SerialHost

C = CommandCode
F_CPU = 16_000_000


def test_avr_build_fits_and_reports_size() -> None:
    out = build("avr")
    flash = int(re.search(r"Program:\s+(\d+) bytes", out).group(1))  # type: ignore[union-attr]
    ram = int(re.search(r"Data:\s+(\d+) bytes", out).group(1))  # type: ignore[union-attr]
    print(f"ATmega2560 firmware: flash {flash} B of 262144, RAM {ram} B of 8192")
    assert 1000 < flash < 16_384 and 100 < ram < 2048


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_1mbaud_stream_latency_and_encoders() -> None:
    build("avr")
    build("sim")
    cps = 2_000.0  # counts/s at full duty: every count is two quadrature edges on the pins
    plant = NullPlant(4, counts_per_s_at_full_duty=cps)
    duty = (16384, -8192, 32767, -32767)
    with AvrFirmware(plant, baudrate=1_000_000, build=False) as avr:
        h = SerialHost(avr.device_path, baudrate=1_000_000)
        try:
            assert isinstance(h.command(C.HELLO, timeout_s=0.2, tries=5), Ack)
            assert h.command(C.ARM).state is ControllerState.ARMED  # type: ignore[union-attr]
            proc = avr._proc  # the harness process, for its CPU time
            assert proc is not None
            cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
            h.telemetry.clear()
            end = time.monotonic() + 1.0
            while time.monotonic() < end:  # 200 Hz setpoints for 1 s
                h.setpoint(duty)
                h.pump_for(0.005)
            cpu = (_cpu_s(proc.pid) - cpu0) / (time.monotonic() - t0)
            stats = avr.stats()
            frames = [m for _, m in h.telemetry]
            assert avr.pin_duty_counts == duty_on_pins(duty)
            # Stopped, the plant's travel is final: once its edges are played the firmware's
            # counts equal the plant's exactly.
            assert h.command(C.DISARM).state is ControllerState.DISARMED  # type: ignore[union-attr]
            deadline = time.monotonic() + 1.0
            while True:
                h.pump_for(0.02)
                settled = h.telemetry[-1][1].encoders
                if settled == plant.encoder_counts() or time.monotonic() > deadline:
                    break
        finally:
            h.close()
    assert settled == plant.encoder_counts()
    mcu_span_s = (frames[-1].time_us - frames[0].time_us) / 1e6
    print(f"1 Mbaud: {len(frames)} telemetry frames over {mcu_span_s:.3f} s of MCU time "
          f"in 1 s of wall time; {stats}")
    # Every 10 ms slot of MCU time has its frame (the MCU may run slower than the wall clock
    # on a starved host: it is paced, and drops the debt rather than racing).
    assert len(frames) == round(mcu_span_s / 0.01) + 1 and h.reader.frames_bad <= 1
    assert mcu_span_s > 0.3
    # While moving, the count rate is the pin duty's, to within the counts in flight (the plant
    # runs in a host thread: its scheduling delays the edges, so the margin is wide).
    a, b = frames[len(frames) // 3], frames[-1]
    dt_s = (b.time_us - a.time_us) / 1e6
    for i, d in enumerate(duty_on_pins(duty)):
        want = d / 32767 * cps * dt_s
        got = b.encoders[i] - a.encoders[i]
        assert abs(got - want) <= 20 + 0.1 * abs(want), (i, got, want)
    lat_ms = stats.lat_max_cycles / F_CPU * 1e3
    print(
        f"1 Mbaud: receive-to-apply latency max {stats.lat_max_cycles} cycles ({lat_ms:.3f} ms), "
        f"mean {stats.lat_mean_cycles} cycles over {stats.frames_probed} delimiters; harness CPU "
        f"{cpu * 100:.0f} % of a core; worst lag behind the wall clock {stats.pace_late_us_max} us"
    )
    assert stats.frames_probed > 50
    assert stats.lat_max_cycles < 20 * F_CPU // 1000  # protocol 4.2: answer within 20 ms


def test_two_harnesses_get_their_own_ptys_and_stop_on_signal() -> None:
    build("avr")
    build("sim")
    a, b = AvrFirmware(NullPlant(4), build=False), AvrFirmware(NullPlant(4), build=False)
    with a, b:
        assert a.device_path != b.device_path
        assert "simavr" not in a.device_path and os.path.exists(a.device_path)
        pids = [p.pid for p in (a._proc, b._proc) if p is not None]
        for fw in (a, b):
            h = SerialHost(fw.device_path)
            try:
                assert isinstance(h.command(C.HELLO, timeout_s=0.2, tries=5), Ack)
            finally:
                h.close()
    for pid in pids:  # reaped: no zombie, no orphan
        assert not os.path.exists(f"/proc/{pid}")


def test_sim_firmware_cli_prints_the_pty_and_exits_0_on_ctrl_c(tmp_path: Path) -> None:
    build("avr")
    build("sim")
    link = tmp_path / "ttyAVR"
    proc = subprocess.Popen(
        [sys.executable, "-m", "omniball.server.cli", "sim-firmware", "--mcu", "avr", "--link", str(link)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == str(link)
        assert os.path.realpath(link).startswith("/dev/pts/")
        h = SerialHost(str(link))
        try:
            hello = h.command(C.HELLO, timeout_s=0.2, tries=5)
            assert isinstance(hello, Ack) and hello.motor_count == 4
        finally:
            h.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert not link.exists()


def test_sim_firmware_cli_refuses_a_baud_the_firmware_is_not_built_for() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "omniball.server.cli", "sim-firmware", "--mcu", "avr", "--baud", "9600"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert proc.returncode == 2 and "--baud" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_mcu_setting_is_validated() -> None:
    from omniball.server.settings import SettingsError, load_settings

    assert load_settings({"mcu": "avr"}, env={}).mcu == "avr"
    assert load_settings({}, env={"OMNIBALL_MCU": "avr"}).mcu == "avr"
    bad = [
        ({"mcu": "esp32"}, "mcu"),
        ({"mcu": "avr", "robot": "serial"}, "robot = 'sim'"),
        ({"mcu": "avr", "baud": 57600}, "115200 or 1000000"),
    ]
    for flags, words in bad:
        try:
            load_settings(flags, env={})
        except SettingsError as e:
            assert words in str(e), (flags, str(e))
        else:
            raise AssertionError(f"{flags} was accepted")
