"""SerialMotorDriver over a real pty pair with a minimal controller-side responder.

The responder is deliberately small (the full emulator lives in drivers/sim/): it answers
HELLO/ARM/DISARM/CLEAR_FAULT/ESTOP/SET_WATCHDOG, caches the last reply for retries, and
sends telemetry every 10 ms echoing the newest accepted setpoint seq.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from omniball.drivers.cobs import cobs_encode, crc16_xmodem
from omniball.drivers.errors import CommandRejected, HandshakeError, InvalidField, LinkError
from omniball.drivers.motor_driver import EchoTracker, LinkState, MotorDriver
from omniball.drivers.protocol import (
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    Ack,
    Command,
    CommandCode,
    ControllerState,
    Fault,
    FrameReader,
    Message,
    Nak,
    NakReason,
    Setpoint,
    Telemetry,
    duty_to_counts,
    encode,
    encode_payload,
    seq_newer,
)
from omniball.drivers.serial_driver import SerialMotorDriver

MOTORS = 4


def open_pty() -> tuple[int, str]:
    """Return (master fd, slave path); raw mode at once (cooked mode mangles bytes)."""
    master, slave = os.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    os.close(slave)
    os.set_blocking(master, False)
    return master, path


@dataclass
class Responder:
    """Controller stand-in on a pty master fd, run in its own thread."""

    fd: int
    motor_count: int = MOTORS
    hello_motor_count: int = MOTORS
    hello_version: int = PROTOCOL_VERSION
    hello_schema: int = SCHEMA_HASH
    state: ControllerState = ControllerState.DISARMED
    frame_version: int = PROTOCOL_VERSION  # version byte written in every frame
    drop_commands: dict[CommandCode, int] = field(default_factory=dict)  # ignore N frames
    drop_replies: dict[CommandCode, int] = field(default_factory=dict)  # execute, no reply
    nak: dict[CommandCode, NakReason] = field(default_factory=dict)
    telemetry_period_s: float = 0.01
    log: list[Message] = field(default_factory=list)  # every frame received, in order
    executed: list[CommandCode] = field(default_factory=list)
    telemetry_on: threading.Event = field(default_factory=threading.Event)
    reading: threading.Event = field(default_factory=threading.Event)  # clear = stop reading
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def __post_init__(self) -> None:
        self.telemetry_on.set()
        self.reading.set()
        self.faults = Fault.NONE
        self.last_seq: int | None = None
        self.duty = (0,) * self.motor_count
        self._cache: tuple[tuple[int, int, int], Ack | Nak] | None = None

    def start(self) -> Responder:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def setpoints(self) -> list[Setpoint]:
        return [m for m in list(self.log) if isinstance(m, Setpoint)]

    def commands(self) -> list[Command]:
        return [m for m in list(self.log) if isinstance(m, Command)]

    def _send(self, msg: Message) -> None:
        frame = encode(msg)
        if self.frame_version != PROTOCOL_VERSION:  # re-frame with a foreign version byte
            payload = bytes([self.frame_version]) + encode_payload(msg)[1:]
            crc = struct.pack("<H", crc16_xmodem(payload))
            frame = b"\x00" + cobs_encode(payload + crc) + b"\x00"
        with contextlib.suppress(OSError):  # EAGAIN (full: a UART drops) or EIO (no slave)
            os.write(self.fd, frame)

    def _run(self) -> None:
        reader = FrameReader()
        boot = time.perf_counter()
        next_t = boot
        while not self._stop.is_set():
            now = time.perf_counter()
            if now >= next_t:
                next_t += self.telemetry_period_s
                if self.telemetry_on.is_set():
                    self._send(self._telemetry(now - boot))
            ready, _, _ = select.select([self.fd], [], [], max(0.0, min(0.002, next_t - now)))
            if not ready or not self.reading.is_set():
                continue
            try:
                data = os.read(self.fd, 4096)
            except OSError as exc:
                # EIO: no slave open right now; EAGAIN: select saw the master readable with no
                # slave open, and the slave was opened before the read.
                if exc.errno not in (errno.EIO, errno.EAGAIN):
                    raise
                time.sleep(0.002)
                continue
            for msg in reader.feed(data):
                self.log.append(msg)
                if isinstance(msg, Setpoint):
                    self._setpoint(msg)
                elif isinstance(msg, Command):
                    self._command(msg)

    def _telemetry(self, t_s: float) -> Telemetry:
        return Telemetry(
            self.last_seq or 0, int(t_s * 1e6) & 0xFFFFFFFF, (0,) * self.motor_count,
            self.duty, self.faults, self.state,
        )  # fmt: skip

    def _setpoint(self, sp: Setpoint) -> None:
        if len(sp.duty) != self.motor_count:
            return
        if self.last_seq is not None and not seq_newer(sp.seq, self.last_seq):
            return
        self.last_seq = sp.seq
        armed = self.state is ControllerState.ARMED and sp.enable
        self.duty = sp.duty if armed else (0,) * self.motor_count

    def _command(self, cmd: Command) -> None:
        if self.drop_commands.get(cmd.code, 0) > 0:
            self.drop_commands[cmd.code] -= 1
            return
        key = (cmd.seq, int(cmd.code), cmd.arg)
        if self._cache is not None and self._cache[0] == key:
            reply = self._cache[1]  # a retry: same answer, not executed again
        else:
            reply = self._execute(cmd)
            self._cache = (key, reply)
        if self.drop_replies.get(cmd.code, 0) > 0:
            self.drop_replies[cmd.code] -= 1
            return
        self._send(reply)

    def _execute(self, cmd: Command) -> Ack | Nak:
        self.executed.append(cmd.code)
        if cmd.code in self.nak:
            return Nak(cmd.seq, cmd.code, self.nak[cmd.code])
        if cmd.code is CommandCode.HELLO:
            self.last_seq = None
            return Ack(
                cmd.seq, cmd.code, self.state, self.faults,
                self.hello_version, self.hello_motor_count, self.hello_schema,
            )  # fmt: skip
        latched = self.state in (ControllerState.FAULT, ControllerState.ESTOP)
        if cmd.code is CommandCode.ARM:
            if latched:
                return Nak(cmd.seq, cmd.code, NakReason.LATCHED)
            self.state = ControllerState.ARMED
        elif cmd.code is CommandCode.DISARM and not latched:
            self.state = ControllerState.DISARMED
        elif cmd.code is CommandCode.CLEAR_FAULT:
            self.state, self.faults = ControllerState.DISARMED, Fault.NONE
        elif cmd.code is CommandCode.ESTOP:
            self.state, self.faults = ControllerState.ESTOP, self.faults | Fault.ESTOP
        if self.state is not ControllerState.ARMED:
            self.duty = (0,) * self.motor_count
        return Ack(cmd.seq, cmd.code, self.state, self.faults)


# ------------------------------------------------------------------ fixtures
@dataclass
class Rig:
    """A pty pair with a responder on the master; ``dev`` is a symlink to the slave."""

    tmp: Path
    responders: list[Responder] = field(default_factory=list)
    masters: list[int] = field(default_factory=list)

    @property
    def dev(self) -> str:
        return str(self.tmp / "ttyOMNI")

    @property
    def responder(self) -> Responder:
        return self.responders[-1]

    def plug(self, **kwargs: object) -> Responder:
        """New pty + responder, (re)point the symlink at it atomically."""
        master, slave = open_pty()
        link_tmp = self.tmp / "ttyOMNI.new"
        link_tmp.unlink(missing_ok=True)
        os.symlink(slave, link_tmp)
        os.replace(link_tmp, self.dev)
        self.masters.append(master)
        responder = Responder(master, **kwargs).start()  # type: ignore[arg-type]
        self.responders.append(responder)
        return responder

    def unplug(self) -> None:
        """Like pulling the USB cable: the responder dies and the master fd closes."""
        self.responder.stop()
        os.close(self.masters.pop())

    def driver(self, **kwargs: object) -> SerialMotorDriver:
        # 150 ms (not 50) per attempt: the test machine may be heavily loaded.
        opts: dict[str, object] = {"motor_count": MOTORS, "reconnect": False, "command_timeout_s": 0.15}
        opts.update(kwargs)
        return SerialMotorDriver(self.dev, **opts)  # type: ignore[arg-type]


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    r = Rig(tmp_path)
    yield r
    for resp in r.responders:
        resp.stop()
    for fd in r.masters:
        with contextlib.suppress(OSError):
            os.close(fd)


def wait_for(pred: Callable[[], bool], timeout_s: float = 1.0, poll_s: float = 0.002) -> float:
    """Wait until pred() is true; return the seconds it took. Fail on timeout."""
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"condition not met within {timeout_s} s")
        time.sleep(poll_s)
    return time.monotonic() - t0


def stream(driver: MotorDriver, duty: list[float], seconds: float, hz: float = 100) -> None:
    t_next = time.perf_counter()
    end = t_next + seconds
    while t_next < end:
        driver.send_duty(duty)
        t_next += 1 / hz
        time.sleep(max(0.0, t_next - time.perf_counter()))


DUTY = [0.5, -0.25, 0.0, 1.0]
COUNTS = tuple(duty_to_counts(d) for d in DUTY)
ZERO = (0,) * MOTORS


# ------------------------------------------------------------------ tests
def test_hello_arm_stream_echo_and_rtt(rig: Rig) -> None:
    resp = rig.plug()
    driver: MotorDriver = rig.driver()
    with driver:
        st = driver.status()
        assert st.link is LinkState.CONNECTED
        assert st.state is ControllerState.DISARMED and not st.armed_since_connect
        driver.arm()
        assert driver.status().armed_since_connect
        stream(driver, DUTY, 0.3)
        wait_for(lambda: resp.setpoints()[-1].seq == _echo(driver))
        st = driver.status()
        assert st.telemetry is not None and st.telemetry.duty == COUNTS
        assert st.state is ControllerState.ARMED
        assert st.stats.rtt_ms_last is not None and st.stats.rtt_ms_p50 is not None
        assert 0 < st.stats.rtt_ms_p50 < 50
        assert st.stats.setpoints_lost == 0 and st.stats.crc_errors == 0
        assert st.stats.frames_received >= 20 and st.stats.frames_sent >= 30
        assert st.telemetry_age_s is not None and st.telemetry_age_s < 0.05
        enabled = [sp for sp in resp.setpoints() if sp.enable]
        assert len(enabled) >= 25 and all(sp.duty == COUNTS for sp in enabled)
    # close(): a zero setpoint, then DISARM, is the last thing the controller saw.
    last_sp = resp.setpoints()[-1]
    assert (last_sp.enable, last_sp.duty) == (False, ZERO)
    assert resp.commands()[-1].code is CommandCode.DISARM
    assert resp.state is ControllerState.DISARMED


def _echo(driver: MotorDriver) -> int | None:
    tel = driver.status().telemetry
    return None if tel is None else tel.last_seq


def test_send_duty_before_arm_sends_disabled_zeros(rig: Rig) -> None:
    resp = rig.plug()
    with rig.driver() as driver:
        stream(driver, DUTY, 0.1)
        wait_for(lambda: len(resp.setpoints()) >= 8)
    assert all(not sp.enable and sp.duty == ZERO for sp in resp.setpoints())


def test_send_duty_validates(rig: Rig) -> None:
    rig.plug()
    with rig.driver() as driver:
        with pytest.raises(InvalidField, match="duties"):
            driver.send_duty([0.1, 0.2])
        with pytest.raises(InvalidField, match=r"duties\[2\]"):
            driver.send_duty([0.0, 0.0, float("nan"), 0.0])


@pytest.mark.parametrize(
    ("kwargs", "needles"),
    [
        ({"hello_motor_count": 3}, ["motor_count expected 4, got 3"]),
        ({"hello_schema": 0x12345678}, [f"expected {SCHEMA_HASH:#010x}", "got 0x12345678"]),
        ({"hello_version": 2}, ["protocol version expected 1, got 2"]),
        ({"frame_version": 2}, ["protocol version expected 1, got 2"]),
    ],
)
def test_handshake_mismatch_raises_clear_error(
    rig: Rig, kwargs: dict[str, int], needles: list[str]
) -> None:
    rig.plug(**kwargs)
    driver = rig.driver(command_retries=1)
    with pytest.raises(HandshakeError) as info:
        driver.connect()
    for needle in needles:
        assert needle in str(info.value)
    assert driver.status().link is LinkState.DISCONNECTED
    driver.close()


def test_dropped_command_is_retried_with_the_same_seq(rig: Rig) -> None:
    resp = rig.plug(drop_commands={CommandCode.ARM: 1}, drop_replies={CommandCode.DISARM: 1})
    with rig.driver() as driver:
        driver.arm()  # first ARM frame lost on the way in
        driver.disarm()  # first DISARM executed, its ACK lost on the way out
        assert driver.status().stats.commands_retried == 2
    arms = [c for c in resp.commands() if c.code is CommandCode.ARM]
    disarms = [c for c in resp.commands() if c.code is CommandCode.DISARM]
    assert len(arms) == 2 and arms[0] == arms[1]
    assert disarms[0] == disarms[1]
    # Executed once each (plus the DISARM sent by close()).
    assert resp.executed.count(CommandCode.ARM) == 1
    assert resp.executed.count(CommandCode.DISARM) == 2


def test_retries_exhausted_raise_link_error(rig: Rig) -> None:
    rig.plug(drop_commands={CommandCode.ARM: 100})
    with rig.driver(command_retries=3, command_timeout_s=0.03) as driver:
        t0 = time.monotonic()
        with pytest.raises(LinkError, match=r"ARM .*4 attempts"):
            driver.arm()
        assert time.monotonic() - t0 >= 4 * 0.03
        st = driver.status()
        assert st.stats.commands_retried == 3 and not st.armed_since_connect


def test_nak_raises_command_rejected(rig: Rig) -> None:
    resp = rig.plug(nak={CommandCode.ARM: NakReason.LATCHED})
    with rig.driver() as driver:
        with pytest.raises(CommandRejected) as info:
            driver.arm()
        assert info.value.code is CommandCode.ARM and info.value.reason is NakReason.LATCHED
        driver.send_duty(DUTY)
        wait_for(lambda: len(resp.setpoints()) >= 1)
    assert all(not sp.enable for sp in resp.setpoints())


def test_estop_sends_zero_setpoint_first_and_latches(rig: Rig) -> None:
    resp = rig.plug()
    with rig.driver() as driver:
        driver.arm()
        stream(driver, DUTY, 0.05)
        driver.estop()
        log = list(resp.log)
        i = next(i for i, m in enumerate(log) if isinstance(m, Command) and m.code is CommandCode.ESTOP)
        before = log[i - 1]
        assert isinstance(before, Setpoint) and (before.enable, before.duty) == (False, ZERO)
        st = driver.status()
        assert st.state is ControllerState.ESTOP and Fault.ESTOP in st.faults
        assert not st.armed_since_connect
        with pytest.raises(CommandRejected, match="LATCHED"):
            driver.arm()
        driver.clear_fault()
        driver.arm()
        assert driver.status().armed_since_connect


def test_controller_left_armed_is_disarmed_on_connect(rig: Rig) -> None:
    resp = rig.plug(state=ControllerState.ARMED)
    with rig.driver() as driver:
        assert resp.state is ControllerState.DISARMED
        assert driver.status().state is ControllerState.DISARMED


def test_write_timeout_is_not_a_disconnect(rig: Rig) -> None:
    resp = rig.plug()
    with rig.driver(write_timeout_s=0.02) as driver:
        driver.arm()
        resp.reading.clear()  # controller stops draining: the pty buffer fills up
        deadline = time.monotonic() + 3.0
        while "write timeout" not in (driver.status().last_error or ""):
            assert time.monotonic() < deadline, "the pty buffer never filled"
            driver.send_duty(DUTY)
        t0 = time.monotonic()
        driver.send_duty(DUTY)  # bounded by write_timeout_s, never hangs
        assert time.monotonic() - t0 < 0.5
        assert driver.status().link is not LinkState.DISCONNECTED
        resp.reading.set()
        n = len(resp.setpoints())
        driver.disarm()  # the same port still works: commands are answered again
        assert resp.commands()[-1].code is CommandCode.DISARM
        assert len(resp.setpoints()) > n  # the backlog and the disarm's zero setpoint
        assert driver.status().stats.reconnects == 0


def test_telemetry_goes_stale_after_three_periods(rig: Rig) -> None:
    resp = rig.plug()
    with rig.driver() as driver:
        wait_for(lambda: driver.status().telemetry is not None)
        assert driver.status().link is LinkState.CONNECTED
        resp.telemetry_on.clear()
        took = wait_for(lambda: driver.status().link is LinkState.STALE)
        assert took < 0.2
        assert (driver.status().telemetry_age_s or 0) > 0.03
        resp.telemetry_on.set()
        wait_for(lambda: driver.status().link is LinkState.CONNECTED)


def test_unplug_is_detected_within_half_a_second(rig: Rig) -> None:
    rig.plug()
    with rig.driver() as driver:
        driver.arm()
        rig.unplug()
        t0 = time.monotonic()
        wait_for(lambda: driver.status().link is LinkState.DISCONNECTED, timeout_s=0.5)
        assert time.monotonic() - t0 < 0.5
        st = driver.status()
        assert not st.armed_since_connect and st.last_error is not None
        driver.send_duty(DUTY)  # dropped silently, does not raise
        with pytest.raises(LinkError):
            driver.arm()


def test_reconnects_on_repointed_symlink_and_never_enables_before_arm(rig: Rig) -> None:
    rig.plug()
    with rig.driver(reconnect=True) as driver:
        driver.arm()
        stream(driver, DUTY, 0.05)
        rig.unplug()
        wait_for(lambda: driver.status().link is LinkState.DISCONNECTED, timeout_s=0.5)
        stream(driver, DUTY, 0.15)  # nowhere to go; keeps streaming like the console would
        new = rig.plug()
        wait_for(lambda: driver.status().link is LinkState.CONNECTED, timeout_s=2.0)
        st = driver.status()
        assert st.stats.reconnects == 1 and not st.armed_since_connect
        stream(driver, DUTY, 0.1)
        wait_for(lambda: len(new.setpoints()) >= 5)
        assert all(not sp.enable and sp.duty == ZERO for sp in new.setpoints())
        driver.arm()
        stream(driver, DUTY, 0.05)
        wait_for(lambda: any(sp.enable for sp in new.setpoints()))
        assert [c.code for c in new.commands()][:2] == [CommandCode.HELLO, CommandCode.ARM]


def test_concurrent_writers_keep_frames_intact(rig: Rig) -> None:
    resp = rig.plug()
    with rig.driver() as driver:
        driver.arm()
        threads = [threading.Thread(target=stream, args=(driver, DUTY, 0.2, 200)) for _ in range(4)]
        for t in threads:
            t.start()
        for _ in range(5):
            driver.disarm()
            driver.arm()
        for t in threads:
            t.join()
        wait_for(lambda: len(resp.setpoints()) >= 150)
    seqs = [sp.seq for sp in resp.setpoints()]
    assert all(seq_newer(b, a) for a, b in itertools.pairwise(seqs))  # wire order = seq order


def test_loop_url_without_controller_fails_cleanly() -> None:
    # loop:// echoes our own frames back: no fileno, no ACK -> LinkError, no thread left.
    before = threading.active_count()
    driver = SerialMotorDriver("loop://", motor_count=MOTORS, command_retries=1)
    with pytest.raises(LinkError, match="HELLO"):
        driver.connect()
    driver.close()
    assert threading.active_count() == before


def test_open_failure_is_a_link_error(tmp_path: Path) -> None:
    driver = SerialMotorDriver(str(tmp_path / "nope"), motor_count=MOTORS)
    with pytest.raises(LinkError, match="cannot open"):
        driver.connect()


# ------------------------------------------------------------------ echo tracker (pure)
def simulate_echoes(
    tracker: EchoTracker, *, sp_hz: float, seconds: float, drop: set[int],
    reader_stall: tuple[float, float] | None = None, start_us: int = 0,
) -> None:
    """Host sends seq k at k/sp_hz; the controller applies it 2 ms later unless dropped and
    samples telemetry every 10 ms, which arrives 4 ms later (or at the end of a reader stall)."""
    events: list[tuple[float, int, int]] = []  # (time, kind 0=send 1=telemetry, value)
    for k in range(int(seconds * sp_hz)):
        events.append((k / sp_hz, 0, k))
    for j in range(int(seconds * 100)):
        events.append((j * 0.01, 1, j))
    applied: int | None = None
    for t, kind, k in sorted(events):
        if kind == 0:
            tracker.sent(k, t)
            continue
        newest = [s for s in range(int(t * sp_hz) + 1) if s / sp_hz + 0.002 <= t and s not in drop]
        applied = max(newest, default=applied)
        arrival = t + 0.004
        if reader_stall is not None and reader_stall[0] <= arrival < reader_stall[1]:
            arrival = reader_stall[1]  # processed late, all at once
        if applied is not None:
            tracker.echoed(applied, arrival, (start_us + round(t * 1e6)) & 0xFFFFFFFF)


@pytest.mark.parametrize(
    ("sp_hz", "drop", "stall", "lost"),
    [
        (100, set(), None, 0),
        (100, {50, 120, 121}, None, 3),
        (200, set(), None, 0),  # half the seqs are never echoed, none is lost
        (200, {100, 101}, None, 1),  # only the seq due at a sample is checked
        (100, set(), (0.5, 0.6), 0),  # late processing on the host is not loss
        (100, {300}, (0.5, 0.6), 1),
    ],
)
def test_echo_tracker_estimates_loss(
    sp_hz: float, drop: set[int], stall: tuple[float, float] | None, lost: int
) -> None:
    tracker = EchoTracker(grace_s=0.01, rtt_window=1000)
    simulate_echoes(tracker, sp_hz=sp_hz, seconds=4.0, drop=drop, reader_stall=stall)
    assert tracker.lost == lost
    assert tracker.checked >= 390
    assert tracker.rtt_ms_last is not None and 6.0 - 1e-9 <= min(tracker.rtts_ms) <= 14.0 + 1e-9


def test_echo_tracker_survives_controller_clock_wrap() -> None:
    tracker = EchoTracker(grace_s=0.01, rtt_window=1000)
    simulate_echoes(tracker, sp_hz=100, seconds=3.0, drop={150}, start_us=2**32 - 1_000_000)
    assert tracker.lost == 1
