"""RoboClaw: the real ``basicmicro`` library and RoboClawDriver against the packet-serial
emulator on a real pty; known CRC values; bad motor maps as one-line CLI errors (exit 2)."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial
from basicmicro import Basicmicro
from omniball.drivers.cobs import crc16_xmodem
from omniball.drivers.errors import HandshakeError
from omniball.drivers.protocol import ControllerState, Fault
from omniball.drivers.roboclaw import RoboClawDriver, map_errors, timeout_steps
from omniball.drivers.roboclaw_map import default_motor_map
from omniball.drivers.sim.firmware import NullPlant
from omniball.drivers.sim.pty_link import PtyFirmware
from omniball.drivers.sim.roboclaw_emulator import ERR_CURRENT_M2, ERR_ESTOP, ERR_TEMP, RoboClawEmulator
from omniball.server.settings import SettingsError, load_settings

from tests.serverproc import ROOT, wait_for

BALLS = ("front", "left", "rear", "right")
#: A pty's bytes wait for a kernel worker: on a loaded host 30 ms is too short a reply timeout.
REPLY_S = 0.2


@pytest.fixture(scope="module")
def bus(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[RoboClawEmulator, PtyFirmware]]:
    """Two RoboClaws on one pty, behind a stable symlink (a replug makes a new pty)."""
    emu = RoboClawEmulator(NullPlant(4), addresses=(0x80, 0x81))
    link_path = str(tmp_path_factory.mktemp("roboclaw") / "bus.pty")
    with PtyFirmware(emu, baudrate=115200, link_path=link_path) as link:
        yield emu, link


@pytest.fixture()
def lib(bus: tuple[RoboClawEmulator, PtyFirmware]) -> Iterator[Basicmicro]:
    emu, link = bus
    emu.power_on()
    b = Basicmicro(link.device_path, 115200, retries=2)
    assert b.Open()
    yield b
    b.close()


def test_crc16_xmodem_known_values() -> None:
    # The CRC-16/XMODEM check value (poly 0x1021, init 0) that RoboClaw packets use.
    assert crc16_xmodem(b"123456789") == 0x31C3


def test_basicmicro_reads_and_writes_every_address(
    lib: Basicmicro, bus: tuple[RoboClawEmulator, PtyFirmware]
) -> None:
    emu, _ = bus
    for addr in (0x80, 0x81):
        ok, version = lib.ReadVersion(addr)
        assert ok and "Roboclaw" in version
    assert lib.DutyM1M2(0x80, 16000, -8000) is True
    assert lib.DutyM1M2(0x81, -32767, 32767) is True
    assert emu.applied_duty(0x80) == (16000, -8000)
    assert emu.applied_duty(0x81) == (-32767, 32767)
    assert lib.ReadPWMs(0x80) == (True, 16000, -8000)
    time.sleep(0.05)
    ok, e1, e2 = lib.GetEncoders(0x80)
    assert ok and 0 < e1 < 1 << 31 and e2 >= 1 << 31  # basicmicro returns them unsigned
    ok, s1, s2 = lib.GetSpeeds(0x81)
    assert ok and s1 >= 1 << 31 and 0 < s2 < 1 << 31
    assert lib.ReadMainBatteryVoltage(0x80) == (1, 120)
    assert lib.ReadError(0x80) == (1, 0)
    emu.inject_error(0x81, ERR_TEMP)
    assert lib.ReadError(0x81) == (1, ERR_TEMP)
    assert emu.applied_duty(0x81) == (0, 0)  # an error stops the unit
    assert lib.SetTimeout(0x80, 0.2) is True
    assert lib.GetTimeout(0x80) == (True, 0.2)


def _raw(link: PtyFirmware) -> serial.Serial:
    return serial.Serial(link.device_path, 115200, timeout=0.1)


def test_bad_crc_other_address_and_slow_bytes_get_no_answer(
    bus: tuple[RoboClawEmulator, PtyFirmware],
) -> None:
    emu, link = bus
    emu.power_on()
    good = bytes((0x80, 34)) + struct.pack(">hh", 1000, 2000)
    good += struct.pack(">H", crc16_xmodem(good))
    with _raw(link) as port:
        before = emu.counters
        port.write(good[:-1] + bytes((good[-1] ^ 1,)))  # wrong CRC
        assert port.read(1) == b""
        other = bytes((0x85, 34)) + good[2:6]
        port.write(other + struct.pack(">H", crc16_xmodem(other)))  # nobody at 0x85
        assert port.read(1) == b""
        port.write(good)
        assert port.read(1) == b"\xff"
        assert emu.applied_duty(0x80) == (1000, 2000)
        after = emu.counters
    assert after.crc_errors > before.crc_errors
    assert after.other_address == before.other_address + 1


def test_a_packet_with_bytes_more_than_10_ms_apart_is_dropped() -> None:
    """On the emulator's own clock (a pty's delivery times are the kernel's, not the host's)."""
    emu = RoboClawEmulator(NullPlant(4))
    packet = bytes((0x80, 34)) + struct.pack(">hh", 1000, 2000)
    packet += struct.pack(">H", crc16_xmodem(packet))
    emu.receive(packet[:3], 1.0)
    emu.receive(packet[3:], 1.0105)  # 10.5 ms later: the first part is dropped
    assert emu.applied_duty(0x80) == (0, 0) and emu.take_output() == b""
    assert emu.counters.gap_drops == 1
    emu.receive(packet[:3], 2.0)
    emu.receive(packet[3:], 2.0095)  # 9.5 ms: one packet
    assert emu.applied_duty(0x80) == (1000, 2000) and emu.take_output() == b"\xff"


def test_serial_timeout_stops_the_motors_within_one_step(bus: tuple[RoboClawEmulator, PtyFirmware]) -> None:
    """A host that goes silent: the motors stop after the set timeout (200 ms), measured from
    the last packet's answer, within one 100 ms step."""
    emu, link = bus
    emu.power_on()
    with RoboClawDriver(
        link.device_path, reply_timeout_s=REPLY_S, motors=default_motor_map(BALLS), watchdog_s=0.2
    ) as drv:
        assert emu.timeout_s(0x80) == emu.timeout_s(0x81) == 0.2
        drv.arm()
        for _ in range(30):
            drv.send_duty([0.5, -0.5, 0.25, 0.1])
            time.sleep(0.01)
        assert wait_for(lambda: emu.applied_duty(0x81) == (8192, 3277), 5.0)
        time.sleep(0.05)  # the worker finishes its cycles; then the bus is silent
        last = drv.last_sent_s
        assert wait_for(lambda: emu.applied_duty(0x80) == emu.applied_duty(0x81) == (0, 0), 2.0)
        stops = [emu.timed_out_at_s(a) for a in (0x80, 0x81)]
        assert None not in stops
        # From the host's last packet (its start on the host clock) to the later unit's stop,
        # on the same clock: the set 200 ms plus that packet's time on the wire and in the pty.
        stop_s = max(s for s in stops if s is not None) - last
        print(f"serial timeout 0.2 s: motors stopped {stop_s * 1e3:.0f} ms after the host's last packet")
        assert 0.2 <= stop_s <= 0.3
        drv.send_duty([0.5, 0.5, 0.5, 0.5])  # the host is back: LINK is latched, nothing drives
        assert wait_for(lambda: drv.status().state is ControllerState.FAULT, 1.0)
        assert drv.status().faults & Fault.LINK
        time.sleep(0.05)
        assert emu.applied_duty(0x80) == (0, 0)


def test_estop_latches_and_replug_never_drives_before_arm(bus: tuple[RoboClawEmulator, PtyFirmware]) -> None:
    emu, link = bus
    emu.power_on()
    with RoboClawDriver(link.device_path, reply_timeout_s=REPLY_S, motors=default_motor_map(BALLS)) as drv:
        drv.arm()
        drv.send_duty([0.3] * 4)
        assert wait_for(lambda: emu.applied_duty(0x81) == (9830, 9830), 1.0)
        drv.estop()
        assert emu.applied_duty(0x80) == emu.applied_duty(0x81) == (0, 0)  # at once, not next cycle
        for _ in range(10):
            drv.send_duty([0.3] * 4)
            time.sleep(0.01)
        assert emu.applied_duty(0x80) == (0, 0)
        assert drv.status().state is ControllerState.ESTOP
        drv.clear_fault()
        link.unplug()
        for _ in range(40):
            drv.send_duty([0.3] * 4)
            time.sleep(0.01)
        assert drv.status().link.value == "disconnected"
        link.replug()
        assert wait_for(lambda: drv.status().link.value == "connected", 5.0)
        for _ in range(20):
            drv.send_duty([0.3] * 4)
            time.sleep(0.01)
        assert emu.applied_duty(0x80) == (0, 0)  # reconnected, not armed: zero duty
        assert drv.status().stats.reconnects == 1
        drv.arm()
        drv.send_duty([0.3] * 4)
        assert wait_for(lambda: emu.applied_duty(0x80) == (9830, 9830), 1.0)


def test_errors_map_onto_the_seam(bus: tuple[RoboClawEmulator, PtyFirmware]) -> None:
    assert map_errors(ERR_ESTOP | ERR_CURRENT_M2) == (Fault.ESTOP | Fault.OVERCURRENT, ())
    assert map_errors(ERR_TEMP) == (Fault.NONE, ("OVERTEMP",))
    assert [timeout_steps(s) for s in (0.2, 0.201, 0.05, 2.3)] == [2, 3, 1, 23]
    emu, link = bus
    emu.power_on()
    with RoboClawDriver(link.device_path, reply_timeout_s=REPLY_S, motors=default_motor_map(BALLS)) as drv:
        emu.inject_error(0x81, ERR_TEMP)
        for _ in range(20):
            drv.send_duty([0.0] * 4)
            time.sleep(0.01)
        st = drv.status()
        assert st.state is ControllerState.FAULT and st.detail == ("OVERTEMP",)
        emu.clear_error(0x81)


def test_version_read_names_the_address_that_does_not_answer(
    bus: tuple[RoboClawEmulator, PtyFirmware],
) -> None:
    _, link = bus
    motors = default_motor_map((*BALLS, "spare"))  # the fifth ball would be on 0x82
    drv = RoboClawDriver(link.device_path, reply_timeout_s=REPLY_S, motors=motors, reconnect=False)
    with pytest.raises(HandshakeError, match=r"RoboClaw 0x82 did not answer ReadVersion \(cmd 21\)"):
        drv.connect()
    drv.close()


def test_sim_roboclaw_prints_its_pty_and_answers_basicmicro() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "omniball.server.cli", "sim-roboclaw"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        b = Basicmicro(path, 115200)
        assert b.Open() and b.ReadVersion(0x81)[0]
        b.close()
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0


_HEAD = '[omniball]\nrobot = "roboclaw"\ndevice = "/dev/null"\n'
_MAP = '[omniball.motors]\nfront = "0x80:M1"\nleft = "0x80:M2"\nrear = "0x81:M1"\n'


@pytest.mark.parametrize(
    ("toml", "line"),
    [
        ('[omniball.motors]\nfront = "0x88:M1"\n', "motors.front = '0x88:M1': unknown address 0x88"),
        (_MAP + 'right = "0x81:M1"\n', "motors.right = '0x81:M1': 0x81:M1 is already mapped to ball 'rear'"),
        (
            'roboclaw_mode = "speed"\n' + _MAP + 'right = { channel = "0x81:M2", counts_per_m = 9000 }\n',
            "motors.front.counts_per_m = None: missing: speed mode needs counts_per_m",
        ),
        (_MAP + 'right = { channel = "0x81:M2", sign = 2 }\n', "motors.right.sign = 2: must be 1 or -1"),
        (_MAP, "motors.right = None: missing: every ball needs a channel"),
        (_MAP + 'right = "0x81:M2"\nspare = "0x82:M1"\n', "motors.spare = '0x82:M1': unknown ball"),
        ("", "motors = None: robot = 'roboclaw' needs a [omniball.motors] table"),
        ("baud = 9600\n" + _MAP + 'right = "0x81:M2"\n', "baud = 9600: RoboClaw packet serial"),
    ],
)
def test_bad_settings_name_the_field(tmp_path: Path, toml: str, line: str) -> None:
    cfg = tmp_path / "rc.toml"
    cfg.write_text(_HEAD + toml)
    with pytest.raises(SettingsError) as err:
        load_settings({}, config=str(cfg), env={})
    assert line in str(err.value) and "\n" not in str(err.value)


def test_bad_motor_map_is_one_line_exit_2(tmp_path: Path) -> None:
    cfg = tmp_path / "rc.toml"
    cfg.write_text(_HEAD + _MAP + 'right = "0x80:M1"\n')
    out = subprocess.run(
        [sys.executable, "-m", "omniball.server.cli", "serve", "--config", str(cfg),
         "--db", str(tmp_path / "c.db")],
        cwd=ROOT, capture_output=True, text=True, timeout=60, env=dict(os.environ),
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert (
        len(lines) == 1 and "motors.right = '0x80:M1': 0x80:M1 is already mapped to ball 'front'" in lines[0]
    )


def test_garbled_and_dropped_answers_are_counted_and_the_link_holds(
    bus: tuple[RoboClawEmulator, PtyFirmware],
) -> None:
    emu, link = bus
    emu.power_on()
    # retries=1: a damaged answer is a failed call the driver counts (basicmicro's own retry
    # would hide it); at these rates about 1 call in 30 fails, never 3 in a row (link lost).
    with RoboClawDriver(
        link.device_path, reply_timeout_s=REPLY_S, motors=default_motor_map(BALLS), retries=1
    ) as drv:
        drv.arm()
        emu.inject_garble(0.002)
        emu.inject_drop(0.001)
        try:
            for _ in range(150):
                drv.send_duty([0.2] * 4)
                time.sleep(0.01)
        finally:
            emu.inject_garble(0.0)
            emu.inject_drop(0.0)
        st = drv.status()
        assert st.stats.crc_errors > 0 and st.stats.frames_received > 0
        assert st.link.value in ("connected", "stale") and st.stats.reconnects == 0
        # A slow failed call can let a unit's serial timeout pass (LINK latches): re-arm, after
        # a pause longer than the timeout (harmless while disarmed: nothing was driving).
        drv.clear_fault()
        time.sleep(0.3)
        drv.arm()
        drv.send_duty([0.2] * 4)
        assert wait_for(lambda: emu.applied_duty(0x80) == (6553, 6553), 2.0)
        assert drv.status().faults == Fault.NONE


def test_speed_mode_sends_counts_per_second(bus: tuple[RoboClawEmulator, PtyFirmware]) -> None:
    """SpeedM1M2 (cmd 37): duty x counts/s at full duty; the emulator applies speed / QPPS."""
    emu, link = bus
    emu.power_on()
    motors = default_motor_map(BALLS)
    with RoboClawDriver(
        link.device_path, reply_timeout_s=REPLY_S, motors=motors, speed_counts_per_s=[12_000.0] * 4
    ) as drv:
        drv.arm()
        drv.send_duty([0.5, -0.25, 0.0, 1.0])
        assert wait_for(lambda: emu.applied_duty(0x80) == (16384, -8192), 1.0)  # 6000 and -3000 counts/s
        assert wait_for(lambda: emu.applied_duty(0x81) == (0, 32767), 1.0)
        drv.stop()  # zero in speed mode is DutyM1M2(0, 0): no PID holding a position
        assert wait_for(lambda: emu.applied_duty(0x80) == emu.applied_duty(0x81) == (0, 0), 1.0)
