"""Firmware emulator: pure state machine on a virtual clock, then over a real pty.

The wire behaviour every controller shares (handshake, commands, watchdog, telemetry, the
driver end to end) is in tests/test_conformance.py, run against this emulator and the AVR
firmware; this module keeps what is particular to the emulator (virtual clock, fault
injection, pacing, unplug/replug)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule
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
    encode,
    seq_newer,
)
from omniball.drivers.sim.faults import FaultConfig, InvalidFaultConfig
from omniball.drivers.sim.firmware import MAX_SUBSTEP_S, FirmwareEmulator, NullPlant
from omniball.drivers.sim.pty_link import PtyFirmware

C = CommandCode
S = ControllerState
DUTY_A = (1000, -2000, 3000, -4000)


class VirtualHost:
    """Talks to an emulator on a virtual clock (seconds, starting at 0)."""

    def __init__(self, emu: FirmwareEmulator) -> None:
        self.emu = emu
        self.t = 0.0
        self.reader = FrameReader()
        self.cmd_seq = 0
        self.sp_seq = 0
        self.telemetry: list[Telemetry] = []
        emu.advance(0.0)

    def drain(self) -> list[Message]:
        msgs = self.reader.feed(self.emu.take_output())
        self.telemetry += [m for m in msgs if isinstance(m, Telemetry)]
        return msgs

    def tick(self, dt_s: float) -> list[Message]:
        self.t += dt_s
        self.emu.advance(self.t)
        return self.drain()

    def send(self, msg: Message) -> list[Message]:
        self.emu.receive(encode(msg), self.t)
        return self.drain()

    def command(self, code: CommandCode, arg: int = 0, seq: int | None = None) -> Ack | Nak:
        if seq is None:
            self.cmd_seq = (self.cmd_seq + 1) & 0xFFFF
            seq = self.cmd_seq
        replies = [m for m in self.send(Command(seq, code, arg)) if isinstance(m, Ack | Nak)]
        assert len(replies) == 1, replies
        assert replies[0].seq == seq
        return replies[0]

    def setpoint(self, duty: tuple[int, ...], enable: bool = True) -> None:
        self.sp_seq = (self.sp_seq + 1) & 0xFFFF
        self.send(Setpoint(self.sp_seq, enable, duty))


def make(**kw: object) -> VirtualHost:
    return VirtualHost(FirmwareEmulator(NullPlant(4), **kw))  # type: ignore[arg-type]


def armed_host(**kw: object) -> VirtualHost:
    h = make(**kw)
    assert isinstance(h.command(C.ARM), Ack)
    return h


def trip_watchdog(h: VirtualHost) -> None:
    h.setpoint(DUTY_A)
    h.tick(0.25)
    assert h.emu.state is S.FAULT


# ---------------------------------------------------------------- commands
def test_power_on_state() -> None:
    h = make()
    assert (h.emu.state, h.emu.faults, h.emu.applied_duty) == (S.DISARMED, Fault.NONE, (0.0,) * 4)
    assert h.emu.watchdog_ms == 200


@pytest.mark.parametrize("into", ["disarmed", "armed", "fault", "estop"])
def test_hello_answers_in_every_state(into: str) -> None:
    h = make() if into == "disarmed" else armed_host()
    if into == "fault":
        trip_watchdog(h)
    elif into == "estop":
        h.command(C.ESTOP)
    state_before = h.emu.state
    ack = h.command(C.HELLO)
    assert isinstance(ack, Ack)
    assert (ack.version, ack.motor_count, ack.schema_hash) == (PROTOCOL_VERSION, 4, SCHEMA_HASH)
    assert ack.state is state_before is h.emu.state


def test_arm_rules() -> None:
    h = make()
    ack = h.command(C.ARM)
    assert isinstance(ack, Ack) and ack.state is S.ARMED
    again = h.command(C.ARM)
    assert isinstance(again, Nak) and again.reason is NakReason.BAD_STATE
    h.command(C.ESTOP)
    nak = h.command(C.ARM)
    assert isinstance(nak, Nak) and nak.reason is NakReason.LATCHED
    assert h.emu.state is S.ESTOP


def test_disarm_zeroes_duty_and_never_leaves_estop() -> None:
    h = armed_host()
    h.setpoint(DUTY_A)
    assert h.emu.applied_duty_counts == DUTY_A
    assert h.command(C.DISARM).state is S.DISARMED  # type: ignore[union-attr]
    assert h.emu.applied_duty_counts == (0,) * 4
    h.command(C.ESTOP)
    assert isinstance(h.command(C.DISARM), Ack)
    assert (h.emu.state, h.emu.faults) == (S.ESTOP, Fault.ESTOP)


@pytest.mark.parametrize("latch", ["estop", "watchdog", "overcurrent"])
def test_clear_fault_goes_to_disarmed_then_arm_works(latch: str) -> None:
    h = armed_host()
    if latch == "estop":
        h.command(C.ESTOP)
    elif latch == "watchdog":
        trip_watchdog(h)
    else:
        h.emu.inject_fault(Fault.OVERCURRENT)
        assert h.emu.state is S.FAULT and h.emu.applied_duty_counts == (0,) * 4
    assert h.emu.faults != Fault.NONE
    ack = h.command(C.CLEAR_FAULT)
    assert isinstance(ack, Ack) and ack.state is S.DISARMED and ack.faults == Fault.NONE
    assert h.emu.state is S.DISARMED
    assert h.command(C.ARM).state is S.ARMED  # type: ignore[union-attr]


def test_clear_fault_from_armed_disarms() -> None:
    h = armed_host()
    h.setpoint(DUTY_A)
    h.command(C.CLEAR_FAULT)
    assert h.emu.state is S.DISARMED and h.emu.applied_duty_counts == (0,) * 4


@pytest.mark.parametrize(("ms", "ok"), [(19, False), (20, True), (5000, True), (5001, False)])
def test_set_watchdog_range(ms: int, ok: bool) -> None:
    h = make()
    reply = h.command(C.SET_WATCHDOG, ms)
    if ok:
        assert isinstance(reply, Ack) and h.emu.watchdog_ms == ms
    else:
        assert isinstance(reply, Nak) and reply.reason is NakReason.BAD_ARGUMENT
        assert h.emu.watchdog_ms == 200


@pytest.mark.parametrize("into", ["disarmed", "armed", "fault"])
def test_estop_from_any_state(into: str) -> None:
    h = make() if into == "disarmed" else armed_host()
    h.setpoint(DUTY_A)
    if into == "fault":
        trip_watchdog(h)
    ack = h.command(C.ESTOP)
    assert isinstance(ack, Ack) and ack.state is S.ESTOP and Fault.ESTOP in ack.faults
    assert h.emu.applied_duty_counts == (0,) * 4


def test_duplicate_command_resends_reply_without_reexecuting() -> None:
    h = make()
    first = h.command(C.ARM, seq=7)
    retry = h.command(C.ARM, seq=7)  # executed again it would be NAK(BAD_STATE)
    assert retry == first and isinstance(retry, Ack)
    c = h.emu.counters
    assert (c.commands_executed, c.commands_duplicate) == (1, 1)
    # Same seq with another code is a new command, not a retry.
    assert isinstance(h.command(C.DISARM, seq=7), Ack) and h.emu.state is S.DISARMED


# ---------------------------------------------------------------- setpoints
def test_setpoint_applies_only_when_armed_and_enabled() -> None:
    h = make()
    h.setpoint(DUTY_A)
    assert h.emu.applied_duty_counts == (0,) * 4
    h.command(C.ARM)
    h.setpoint(DUTY_A)
    assert h.emu.applied_duty_counts == DUTY_A
    assert h.emu.applied_duty == pytest.approx(tuple(d / 32767 for d in DUTY_A))
    h.setpoint(DUTY_A, enable=False)
    assert h.emu.applied_duty_counts == (0,) * 4


def test_newest_seq_wins_wrap_aware() -> None:
    h = armed_host()
    h.send(Setpoint(65535, True, DUTY_A))
    h.send(Setpoint(0, True, (1, 2, 3, 4)))  # wraps: newer
    assert h.emu.applied_duty_counts == (1, 2, 3, 4) and h.emu.last_seq == 0
    for old in (0, 65535, 65000, 32769):  # duplicate, older, far older, just over half back
        h.send(Setpoint(old, True, DUTY_A))
        assert h.emu.applied_duty_counts == (1, 2, 3, 4)
    assert h.emu.counters.setpoints_stale == 4
    h.send(Setpoint(32767, True, DUTY_A))  # 32767 ahead: newest allowed step
    assert h.emu.applied_duty_counts == DUTY_A


def test_hello_restarts_seq_window() -> None:
    h = armed_host()
    h.send(Setpoint(40000, True, DUTY_A))
    h.command(C.HELLO)
    h.send(Setpoint(1, True, (5, 5, 5, 5)))
    assert h.emu.applied_duty_counts == (5, 5, 5, 5)


def test_wrong_motor_count_ignored_and_does_not_feed_watchdog() -> None:
    h = armed_host()
    h.setpoint(DUTY_A)
    for _ in range(30):
        h.tick(0.01)
        h.send(Setpoint(h.sp_seq + 1, True, (1, 2, 3)))
    assert h.emu.counters.setpoints_wrong_motor_count == 30
    assert h.emu.state is S.FAULT and Fault.LINK in h.emu.faults


def test_disabled_setpoints_feed_the_watchdog() -> None:
    h = armed_host()
    for _ in range(20):
        h.setpoint((0,) * 4, enable=False)
        h.tick(0.15)
    assert h.emu.state is S.ARMED


# ---------------------------------------------------------------- watchdog
@settings(max_examples=40, deadline=None)
@given(
    watchdog_ms=st.integers(20, 1000),
    period_ms=st.integers(1, 50),
    lead=st.floats(0.0, 0.9),
    step_ms=st.sampled_from([0.3, 1.0, 7.0, 30.0]),
)
def test_watchdog_trips_within_one_telemetry_period(
    watchdog_ms: int, period_ms: int, lead: float, step_ms: float
) -> None:
    h = make(telemetry_period_s=period_ms / 1000, watchdog_ms=watchdog_ms)
    h.command(C.ARM)
    h.tick(lead * watchdog_ms / 1000)  # random phase against the telemetry schedule
    h.setpoint(DUTY_A)
    t_last = h.t
    while h.t < t_last + (watchdog_ms + 2 * period_ms) / 1000:
        h.tick(step_ms / 1000)
    after = [m for m in h.telemetry if m.time_us > t_last * 1e6]
    first = next(m for m in after if m.state is S.FAULT)
    assert all(m.state is S.ARMED for m in after if m.time_us < first.time_us)
    dt_us = first.time_us - t_last * 1e6
    assert watchdog_ms * 1000 - 1 <= dt_us <= (watchdog_ms + period_ms) * 1000 + 1
    assert Fault.LINK in first.faults and first.duty == (0,) * 4
    assert h.emu.counters.watchdog_trips == 1


def state_of(h: VirtualHost | FirmwareEmulator) -> ControllerState:
    # A call, so mypy does not narrow the property between two asserts.
    return h.emu.state if isinstance(h, VirtualHost) else h.state


def test_watchdog_counts_from_arm_and_latches() -> None:
    h = armed_host()
    h.tick(0.199)
    assert state_of(h) is S.ARMED
    h.tick(0.002)
    assert state_of(h) is S.FAULT
    h.setpoint(DUTY_A)  # setpoints after the trip move nothing
    h.tick(0.05)
    assert h.emu.applied_duty_counts == (0,) * 4 and h.emu.state is S.FAULT
    nak = h.command(C.ARM)
    assert isinstance(nak, Nak) and nak.reason is NakReason.LATCHED


def test_set_watchdog_takes_effect() -> None:
    h = armed_host()
    h.command(C.SET_WATCHDOG, 50)
    h.setpoint(DUTY_A)
    h.tick(0.049)
    assert state_of(h) is S.ARMED
    h.tick(0.002)
    assert state_of(h) is S.FAULT


# ---------------------------------------------------------------- telemetry and plant
def test_telemetry_schedule_and_content() -> None:
    h = armed_host(telemetry_period_s=0.01)
    h.setpoint((16384, -16384, 0, 32767))
    for _ in range(7):
        h.setpoint((16384, -16384, 0, 32767))
        h.tick(0.1)  # 100 ms jumps; the schedule must not drift or skip
    times = [m.time_us for m in h.telemetry]
    assert times == [10_000 * (i + 1) for i in range(70)]
    last = h.telemetry[-1]
    assert last.last_seq == h.sp_seq and last.duty == (16384, -16384, 0, 32767)
    assert last.state is S.ARMED and last.faults == Fault.NONE
    # NullPlant: 10000 counts/s at full duty for 0.7 s.
    assert last.encoders[0] == pytest.approx(0.5 * 10_000 * 0.7, abs=2)
    assert last.encoders[1] == -last.encoders[0] and last.encoders[2] == 0


class RecordingPlant(NullPlant):
    def __init__(self) -> None:
        super().__init__(2)
        self.dts: list[float] = []

    def step(self, duty: Sequence[float], dt_s: float) -> None:
        self.dts.append(dt_s)


def test_plant_sub_steps_at_most_1ms() -> None:
    plant = RecordingPlant()
    emu = FirmwareEmulator(plant)
    emu.advance(0.0)
    emu.advance(0.0375)
    emu.advance(0.0375)
    emu.advance(0.04)
    assert max(plant.dts) <= MAX_SUBSTEP_S + 1e-12
    assert sum(plant.dts) == pytest.approx(0.04, abs=1e-12)


def test_time_must_not_go_backwards() -> None:
    h = make()
    h.tick(1.0)
    with pytest.raises(ValueError, match="now_s"):
        h.emu.advance(0.5)


# ---------------------------------------------------------------- fault injection (pure)
def test_fault_config_validation_names_field() -> None:
    with pytest.raises(InvalidFaultConfig, match="garble_rate") as e:
        FaultConfig(garble_rate=1.5)
    assert e.value.field == "garble_rate"
    with pytest.raises(InvalidFaultConfig, match="reply_delay_s"):
        FaultConfig(reply_delay_s=-1.0)
    with pytest.raises(ValueError, match="watchdog_ms"):
        FirmwareEmulator(NullPlant(4), watchdog_ms=10)


def _output_for(seed: int, cfg: FaultConfig) -> bytes:
    h = make(faults=cfg, seed=seed)
    out = b""
    for _ in range(50):
        h.t += 0.01
        h.emu.advance(h.t)
        out += h.emu.take_output()
    return out


def test_garble_and_drop_are_deterministic_and_caught() -> None:
    cfg = FaultConfig(garble_rate=0.05, drop_rate=0.02)
    a, b, c = _output_for(1, cfg), _output_for(1, cfg), _output_for(2, cfg)
    clean = _output_for(1, FaultConfig())
    assert a == b != c and a != clean
    r = FrameReader()
    msgs = r.feed(a)
    assert 0 < len(msgs) < 50 and r.frames_bad > 0
    assert len(FrameReader().feed(clean)) == 50


def test_full_garble_lets_nothing_through_and_rx_garble_blocks_commands() -> None:
    assert FrameReader().feed(_output_for(3, FaultConfig(garble_rate=1.0))) == []
    h = make(faults=FaultConfig(rx_garble_rate=1.0))
    assert [m for m in h.send(Command(1, C.ARM)) if isinstance(m, Ack | Nak)] == []
    c = h.emu.counters
    assert h.emu.state is S.DISARMED and c.frames_rx_ok == 0
    assert c.injected.rx_bytes_garbled == len(encode(Command(1, C.ARM)))


def test_silent_and_delay() -> None:
    h = make()
    h.emu.go_silent(True)
    assert h.send(Command(1, C.HELLO)) == [] and h.tick(0.1) == []
    assert h.emu.counters.injected.tx_frames_silenced == 11
    h.emu.go_silent(False)
    h.emu.delay_replies(0.05)
    assert [m for m in h.send(Command(2, C.HELLO)) if isinstance(m, Ack)] == []
    h.tick(0.049)
    assert not [m for m in h.drain() if isinstance(m, Ack)]
    assert [m for m in h.tick(0.002) if isinstance(m, Ack)]


def test_wire_limited_output_supersedes_stale_telemetry_but_keeps_replies() -> None:
    h = make()
    h.emu.advance(0.045)  # telemetry at 10..40 ms is queued, untaken
    h.emu.receive(encode(Command(1, C.HELLO)), 0.045)
    h.emu.advance(0.055)  # one more telemetry at 50 ms, after the ACK
    first = h.reader.feed(h.emu.take_output(max_bytes=1))  # at least one whole frame
    rest = h.reader.feed(h.emu.take_output(max_bytes=1000))
    assert [type(m) for m in first + rest] == [Ack, Telemetry]  # the ACK is never dropped
    assert isinstance(rest[0], Telemetry) and rest[0].time_us == 50_000  # only the newest
    assert h.emu.counters.telemetry_superseded == 4
    assert h.emu.take_output(max_bytes=1000) == b""


def test_reset_mid_frame_truncates_and_latches_reset() -> None:
    h = armed_host()
    h.setpoint(DUTY_A)
    h.tick(0.5 - 1e-9)
    h.emu.reset_mid_frame()
    assert h.emu.state is S.DISARMED and h.emu.applied_duty_counts == (0,) * 4
    bad_before = h.reader.frames_bad
    tel = [m for m in h.tick(0.0101) if isinstance(m, Telemetry)]
    assert h.reader.frames_bad == bad_before + 1  # the half frame
    assert tel[0].faults == Fault.RESET and tel[0].time_us == 10_000  # time restarts at boot
    assert tel[0].encoders == (0, 0, 0, 0)
    nak = h.command(C.ARM)
    assert isinstance(nak, Nak) and nak.reason is NakReason.LATCHED
    hello = h.command(C.HELLO)  # the host noticed the reboot: RESET is cleared
    assert isinstance(hello, Ack) and hello.faults == Fault.NONE
    assert isinstance(h.command(C.ARM), Ack)


# ---------------------------------------------------------------- state machine
class FirmwareMachine(RuleBasedStateMachine):
    """Random command/setpoint/time sequences; checks the safety invariants after each."""

    def __init__(self) -> None:
        super().__init__()
        self.h = make(telemetry_period_s=0.01)
        self.estop_latched = False
        self.arm_acked_since_clear = False
        self.accepted: int | None = None
        self.last_valid_t = 0.0
        self.arm_t = 0.0
        self.enabled_sent: set[tuple[int, ...]] = set()

    @rule()
    def arm(self) -> None:
        reply = self.h.command(C.ARM)
        if isinstance(reply, Ack):
            self.arm_acked_since_clear = True
            self.arm_t = self.h.t
            self.enabled_sent.clear()
        else:
            assert self.h.emu.faults != Fault.NONE or self.h.emu.state is not S.DISARMED

    @rule()
    def disarm(self) -> None:
        self.h.command(C.DISARM)
        assert self.h.emu.state is not S.ARMED

    @rule()
    def estop(self) -> None:
        self.h.command(C.ESTOP)
        self.estop_latched = True

    @rule()
    def clear_fault(self) -> None:
        self.h.command(C.CLEAR_FAULT)
        assert self.h.emu.state is S.DISARMED and self.h.emu.faults == Fault.NONE
        self.estop_latched = False
        self.arm_acked_since_clear = False

    @rule(
        enable=st.booleans(),
        duty=st.tuples(*[st.integers(-32767, 32767)] * 4),
        step=st.sampled_from([1, 1, 2, 0, 65535, 40000]),  # 0 and back-steps are stale
    )
    def setpoint(self, enable: bool, duty: tuple[int, ...], step: int) -> None:
        seq = (self.h.sp_seq + step) & 0xFFFF
        self.h.sp_seq = seq
        fresh = self.accepted is None or seq_newer(seq, self.accepted)
        armed = self.h.emu.state is S.ARMED
        self.h.send(Setpoint(seq, enable, duty))
        if fresh:
            self.accepted = seq
            self.last_valid_t = self.h.t
            if armed and enable:
                self.enabled_sent.add(duty)
                assert self.h.emu.applied_duty_counts == duty
        assert self.h.emu.last_seq == self.accepted

    @rule(duty=st.tuples(*[st.integers(-32767, 32767).filter(bool)] * 4))
    def drive(self, duty: tuple[int, ...]) -> None:
        """A fresh enabled setpoint (the common case, so non-zero duty is reached often)."""
        self.setpoint(True, duty, 1)

    @rule(dt_ms=st.one_of(st.integers(0, 30), st.integers(0, 300)))
    def advance(self, dt_ms: int) -> None:
        self.h.tick(dt_ms / 1000)

    @invariant()
    def safety(self) -> None:
        emu = self.h.emu
        if any(emu.applied_duty_counts):
            assert emu.state is S.ARMED and emu.applied_duty_counts in self.enabled_sent
            assert self.h.t - max(self.last_valid_t, self.arm_t) < emu.watchdog_ms / 1000 + 1e-9
        if emu.state is S.ARMED:
            assert self.arm_acked_since_clear
            quiet_s = self.h.t - max(self.last_valid_t, self.arm_t)
            assert quiet_s <= emu.watchdog_ms / 1000 + 1e-9
        if self.estop_latched:
            assert emu.state is S.ESTOP and Fault.ESTOP in emu.faults
        for m in self.h.telemetry:
            assert any(m.duty) <= (m.state is S.ARMED)
        self.h.telemetry.clear()


TestFirmwareMachine = FirmwareMachine.TestCase
TestFirmwareMachine.settings = settings(max_examples=60, stateful_step_count=40, deadline=None)


# ================================================================ over a real pty
class SerialHost:
    """Speaks the protocol over a pyserial port opened on the pty slave."""

    def __init__(self, path: str, baudrate: int = 115200) -> None:
        self.port = serial.Serial(path, baudrate=baudrate, timeout=0)
        self.reader = FrameReader()
        self.cmd_seq = 0
        self.sp_seq = 0
        self.telemetry: list[tuple[float, Telemetry]] = []  # (monotonic arrival, frame)
        self.replies: list[Ack | Nak] = []

    def pump(self) -> None:
        data = self.port.read(self.port.in_waiting or 1)
        now = time.monotonic()
        for m in self.reader.feed(data):
            if isinstance(m, Telemetry):
                self.telemetry.append((now, m))
            elif isinstance(m, Ack | Nak):
                self.replies.append(m)

    def pump_for(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.pump()
            time.sleep(0.0005)

    def command(
        self, code: CommandCode, arg: int = 0, *, timeout_s: float = 0.3, tries: int = 1
    ) -> Ack | Nak:
        self.cmd_seq = (self.cmd_seq + 1) & 0xFFFF
        frame = encode(Command(self.cmd_seq, code, arg))
        for _ in range(tries):  # a retry reuses the seq, so it is never executed twice
            self.port.write(frame)
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                self.pump()
                for r in self.replies:
                    if r.seq == self.cmd_seq and r.code is code:
                        self.replies.clear()
                        return r
                time.sleep(0.0005)
        raise TimeoutError(f"no reply to {code.name} after {tries} tries")

    def setpoint(self, duty: tuple[int, ...], enable: bool = True) -> None:
        self.sp_seq = (self.sp_seq + 1) & 0xFFFF
        self.port.write(encode(Setpoint(self.sp_seq, enable, duty)))

    def close(self) -> None:
        self.port.close()


@pytest.fixture
def link(tmp_path: Path) -> Iterator[PtyFirmware]:
    with PtyFirmware(
        FirmwareEmulator(NullPlant(4)), link_path=str(tmp_path / "ttyOMNI0")
    ) as fw:
        yield fw


@pytest.fixture
def host(link: PtyFirmware) -> Iterator[SerialHost]:
    h = SerialHost(link.device_path)
    yield h
    h.close()


def test_pty_baud_pacing_9600() -> None:
    baud, n_frames = 9600, 30
    emu = FirmwareEmulator(NullPlant(4), telemetry_period_s=0.005)  # more than the wire holds
    with PtyFirmware(emu, baudrate=baud) as fw:
        h = SerialHost(fw.device_path, baudrate=baud)
        try:
            h.pump_for(0.1)
            h.replies.clear()
            t0 = time.monotonic()
            hello = h.command(C.HELLO, timeout_s=1.0)
            rtt_s = time.monotonic() - t0
            deadline = time.monotonic() + 5.0
            h.telemetry.clear()
            while len(h.telemetry) < n_frames + 1 and time.monotonic() < deadline:
                h.pump()
                time.sleep(0.0005)
        finally:
            h.close()
    assert len(h.telemetry) == n_frames + 1
    byte_s = 10 / baud
    frame_s = len(encode(h.telemetry[0][1])) * byte_s
    span_s = h.telemetry[n_frames][0] - h.telemetry[0][0]
    wire_ms = n_frames * frame_s * 1000
    print(f"9600 baud: {n_frames} telemetry frames in {span_s * 1e3:.1f} ms (wire {wire_ms:.1f} ms)")
    print(f"9600 baud: HELLO round trip {rtt_s * 1e3:.1f} ms")
    assert span_s >= n_frames * frame_s * 0.99
    assert span_s <= n_frames * frame_s * 1.25  # and the wire is kept busy
    # Both directions are paced; the ACK waits at most for the 16-B FIFO and one frame.
    hello_wire_s = (len(encode(Command(1, C.HELLO))) + len(encode(hello))) * byte_s
    assert hello_wire_s * 0.99 <= rtt_s <= hello_wire_s + (16 + 50) * byte_s + 0.03
    assert h.reader.frames_bad <= 1  # at most the frame the port was opened into
    assert emu.counters.telemetry_superseded > 0


def test_pty_garbled_both_ways_never_applies_a_wrong_duty() -> None:
    emu = FirmwareEmulator(
        NullPlant(4), faults=FaultConfig(garble_rate=0.05, rx_garble_rate=0.05), seed=42
    )
    sent: set[tuple[int, ...]] = {(0, 0, 0, 0)}
    seen: list[tuple[int, ...]] = []
    with PtyFirmware(emu) as fw:
        h = SerialHost(fw.device_path)
        try:
            assert isinstance(h.command(C.ARM, timeout_s=0.03, tries=60), Ack)
            for i in range(100):
                duty = (100 * i + 1, -50 * i - 1, 7 * i + 1, 32767 - i)
                sent.add(duty)
                h.setpoint(duty)
                h.pump_for(0.005)
                seen.append(emu.applied_duty_counts)
        finally:
            h.close()
    tel_duties = [m.duty for _, m in h.telemetry]
    assert set(seen) <= sent and set(tel_duties) <= sent
    assert len(set(seen) - {(0, 0, 0, 0)}) > 10  # the test did drive the motors
    c = emu.counters
    assert c.frames_rx_bad > 0 and h.reader.frames_bad > 0
    print(f"5 % garble: host frames ok/bad {h.reader.frames_ok}/{h.reader.frames_bad}, "
          f"firmware ok/bad {c.frames_rx_ok}/{c.frames_rx_bad}, distinct duties applied "
          f"{len(set(seen)) - 1}/100")


def test_pty_unplug_then_replug_via_symlink(link: PtyFirmware, host: SerialHost) -> None:
    host.command(C.ARM)
    host.setpoint(DUTY_A)
    host.pump_for(0.05)
    old_slave = link.slave_path
    t0 = time.monotonic()
    link.unplug()
    with pytest.raises((serial.SerialException, OSError)):
        while time.monotonic() - t0 < 0.5:
            host.pump()
            time.sleep(0.001)
    print(f"unplug: host read raised after {(time.monotonic() - t0) * 1000:.1f} ms")
    assert time.monotonic() - t0 < 0.5
    assert not os.path.lexists(link.device_path)  # like /dev/serial/by-id on unplug
    host.close()
    link.replug()
    assert os.path.realpath(link.device_path) == link.slave_path
    print(f"replug: {old_slave} -> {link.slave_path}")
    again = SerialHost(link.device_path)
    try:
        hello = again.command(C.HELLO)
        assert isinstance(hello, Ack) and hello.state is S.DISARMED  # it rebooted
        deadline = time.monotonic() + 1.0
        while not again.telemetry and time.monotonic() < deadline:
            again.pump_for(0.01)
        assert again.telemetry[0][1].time_us < 1_000_000  # its clock restarted at the replug
        assert link.counters.replugs == 1
    finally:
        again.close()


def test_pty_reset_mid_frame(link: PtyFirmware, host: SerialHost) -> None:
    host.command(C.ARM)
    host.pump_for(0.05)
    link.emulator.reset_mid_frame()
    host.pump_for(0.05)
    assert host.reader.frames_bad == 1
    assert host.telemetry[-1][1].faults == Fault.RESET
    assert host.telemetry[-1][1].state is S.DISARMED


def test_main_prints_path_and_exits_0_on_ctrl_c(tmp_path: Path) -> None:
    link_path = tmp_path / "ttySIM"
    proc = subprocess.Popen(
        [sys.executable, "-m", "omniball.drivers.sim.pty_link", "--link", str(link_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == str(link_path)
        h = SerialHost(str(link_path))
        try:
            assert isinstance(h.command(C.HELLO, timeout_s=1.0), Ack)
        finally:
            h.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "Traceback" not in err
    assert not link_path.exists()


# ---------------------------------------------------------------- end to end via the driver
def run_bounded(body: Callable[[], None], timeout_s: float) -> None:
    """Run body in a daemon thread so a deadlocked driver fails the test instead of hanging."""
    errors: list[BaseException] = []

    def target() -> None:
        try:
            body()
        except BaseException as e:
            errors.append(e)

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        pytest.fail(f"driver calls did not finish within {timeout_s} s (deadlock?)")
    if errors:
        raise errors[0]


def test_serial_driver_reconnects_after_replug(link: PtyFirmware) -> None:
    from omniball.drivers.motor_driver import LinkState
    from omniball.drivers.serial_driver import SerialMotorDriver

    drv = SerialMotorDriver(link.device_path, motor_count=4)

    def wait_link(want: LinkState, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while drv.status().link is not want:
            assert time.monotonic() < deadline, f"driver never reached {want.name}"
            time.sleep(0.005)

    def body() -> None:
        try:
            drv.connect()
            drv.arm()
            drv.send_duty((0.1, 0.1, 0.1, 0.1))
            link.unplug()
            wait_link(LinkState.DISCONNECTED, 1.0)
            link.replug()
            wait_link(LinkState.CONNECTED, 3.0)  # reopened through the same symlink
            st_ = drv.status()
            assert st_.stats.reconnects == 1 and not st_.armed_since_connect
            drv.send_duty((0.5, 0.5, 0.5, 0.5))  # not armed since the reconnect: zeros
            time.sleep(0.05)
            assert link.emulator.state is S.DISARMED
            assert link.emulator.applied_duty_counts == (0,) * 4
        finally:
            drv.close()

    run_bounded(body, 15.0)
