"""One wire-behaviour suite for every controller implementation (docs/protocol.md sections 2-4):
the Python emulator and the reference C firmware on a simulated ATmega2560, each on a real pty,
driven through pyserial. Timings are read on the controller's own clock (its pin trace and
telemetry time_us), so a loaded host cannot make them pass or fail."""

from __future__ import annotations

import itertools
import random
import statistics
import time
from collections.abc import Iterator

import pytest
from omniball.drivers.cobs import cobs_encode, crc16_xmodem
from omniball.drivers.protocol import (
    PROTOCOL_VERSION,
    SCHEMA_HASH,
    Ack,
    Command,
    CommandCode,
    ControllerState,
    Fault,
    Nak,
    NakReason,
    Setpoint,
    Telemetry,
    encode,
    encode_payload,
)

from tests.controllers import IMPLEMENTATIONS, Controller, controller
from tests.test_firmware import SerialHost

C = CommandCode
S = ControllerState
ZERO = (0, 0, 0, 0)
DUTY_A = (1000, -2000, 3000, -4000)


@pytest.fixture(params=IMPLEMENTATIONS)
def ctl(request: pytest.FixtureRequest) -> Iterator[Controller]:
    with controller(request.param) as c:
        yield c


@pytest.fixture
def host(ctl: Controller) -> Iterator[SerialHost]:
    h = SerialHost(ctl.device_path)
    hello = h.command(C.HELLO, timeout_s=0.2, tries=5)  # output before the open is lost
    assert isinstance(hello, Ack)
    yield h
    h.close()


def stream(h: SerialHost, duty: tuple[int, ...], seconds: float, enable: bool = True) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        h.setpoint(duty, enable)
        h.pump_for(0.01)


def latest_telemetry(h: SerialHost, after_s: float = 0.03) -> Telemetry:
    h.telemetry.clear()
    h.pump_for(after_s)
    assert h.telemetry, "no telemetry"
    return h.telemetry[-1][1]


def raw_replies(h: SerialHost, frame: bytes, expect: int = 1, wait_s: float = 0.5) -> list[Ack | Nak]:
    """Write one raw frame; collect replies until ``expect`` arrived (then 20 ms more for any
    extra one) or wait_s passed."""
    h.replies.clear()
    h.port.write(frame)
    end = time.monotonic() + wait_s
    while time.monotonic() < end and len(h.replies) < expect:
        h.pump()
        time.sleep(0.0005)
    h.pump_for(0.02)
    out, h.replies = list(h.replies), []
    return out


def trip_watchdog(h: SerialHost) -> None:
    h.setpoint(DUTY_A)
    h.pump_for(0.3)
    assert latest_telemetry(h).state is S.FAULT


# ---------------------------------------------------------------- handshake and commands
def test_handshake_and_schema_hash(ctl: Controller, host: SerialHost) -> None:
    ack = host.command(C.HELLO)
    assert isinstance(ack, Ack)
    assert (ack.version, ack.motor_count, ack.schema_hash) == (PROTOCOL_VERSION, 4, SCHEMA_HASH)
    assert ack.state is S.DISARMED and ack.faults == Fault.NONE
    tel = latest_telemetry(host)
    assert (tel.state, tel.faults, tel.duty, len(tel.encoders)) == (S.DISARMED, Fault.NONE, ZERO, 4)


@pytest.mark.parametrize("into", ["armed", "fault", "estop"])
def test_hello_answers_in_every_state(ctl: Controller, host: SerialHost, into: str) -> None:
    assert host.command(C.ARM).state is S.ARMED  # type: ignore[union-attr]
    if into == "fault":
        trip_watchdog(host)
    elif into == "estop":
        host.command(C.ESTOP)
    ack = host.command(C.HELLO)
    assert isinstance(ack, Ack) and ack.schema_hash == SCHEMA_HASH
    assert ack.state is {"armed": S.ARMED, "fault": S.FAULT, "estop": S.ESTOP}[into]


def test_every_command_and_nak_reason(ctl: Controller, host: SerialHost) -> None:
    def nak(code: CommandCode, arg: int = 0) -> NakReason:
        r = host.command(code, arg)
        assert isinstance(r, Nak), r
        return r.reason

    def ack(code: CommandCode, arg: int = 0) -> Ack:
        r = host.command(code, arg)
        assert isinstance(r, Ack), r
        return r

    assert ack(C.DISARM).state is S.DISARMED  # an ACKed no-op
    assert nak(C.SET_WATCHDOG, 19) is NakReason.BAD_ARGUMENT
    assert nak(C.SET_WATCHDOG, 5001) is NakReason.BAD_ARGUMENT
    assert ack(C.SET_WATCHDOG, 20).state is S.DISARMED
    assert ack(C.SET_WATCHDOG, 5000).state is S.DISARMED
    assert ack(C.ARM).state is S.ARMED
    assert nak(C.ARM) is NakReason.BAD_STATE
    assert ack(C.DISARM).state is S.DISARMED
    e = ack(C.ESTOP)
    assert e.state is S.ESTOP and e.faults == Fault.ESTOP
    assert nak(C.ARM) is NakReason.LATCHED
    assert ack(C.DISARM).state is S.ESTOP  # DISARM never leaves ESTOP
    c = ack(C.CLEAR_FAULT)
    assert c.state is S.DISARMED and c.faults == Fault.NONE
    assert ack(C.ARM).state is S.ARMED
    assert ack(C.CLEAR_FAULT).state is S.DISARMED  # from ARMED it disarms


def test_undefined_command_code_is_dropped_silently(ctl: Controller, host: SerialHost) -> None:
    """Code 7 is not a CommandCode: the enum check of section 2 drops the frame, no reply."""
    payload = bytearray(encode_payload(Command(0x1234, C.ESTOP, 0)))
    payload[4] = 7  # the code byte (section 3.3): ESTOP, the last defined code, + 1
    raw = bytes(payload) + crc16_xmodem(bytes(payload)).to_bytes(2, "little")
    assert raw_replies(host, b"\x00" + cobs_encode(raw) + b"\x00", expect=0) == []
    # The same frame with the code put back is answered: only the code made it invalid.
    payload[4] = int(C.ESTOP)
    raw = bytes(payload) + crc16_xmodem(bytes(payload)).to_bytes(2, "little")
    assert raw_replies(host, b"\x00" + cobs_encode(raw) + b"\x00") == [
        Ack(0x1234, C.ESTOP, S.ESTOP, Fault.ESTOP)
    ]


def test_retry_is_answered_from_the_cache_not_executed_twice(ctl: Controller, host: SerialHost) -> None:
    frame = encode(Command(7, C.ARM, 0))
    first = raw_replies(host, frame)
    retry = raw_replies(host, frame)  # executed again it would be NAK BAD_STATE
    assert first == retry == [Ack(7, C.ARM, S.ARMED, Fault.NONE)]
    # The same seq with another code is a new command.
    assert raw_replies(host, encode(Command(7, C.DISARM, 0))) == [Ack(7, C.DISARM, S.DISARMED, Fault.NONE)]
    # A retried ESTOP-overtaken ARM finds the latch (section 4.2).
    raw_replies(host, encode(Command(8, C.ARM, 0)))
    raw_replies(host, encode(Command(9, C.ESTOP, 0)))
    assert raw_replies(host, encode(Command(10, C.ARM, 0))) == [Nak(10, C.ARM, NakReason.LATCHED)]


# ---------------------------------------------------------------- setpoints
def send_sp(h: SerialHost, seq: int, duty: tuple[int, ...], enable: bool = True) -> None:
    h.port.write(encode(Setpoint(seq, enable, duty)))
    h.pump_for(0.01)


def test_seq_window_across_the_wrap(ctl: Controller, host: SerialHost) -> None:
    host.command(C.ARM)
    send_sp(host, 65535, DUTY_A)
    send_sp(host, 0, (1000, 1000, 1000, 1000))  # wraps: newer
    want = ctl.expected_pins((1000, 1000, 1000, 1000))
    assert ctl.wait_pins(want) == want
    for old in (0, 65535, 65000, 32769):  # duplicate, older, far older, just over half back
        send_sp(host, old, DUTY_A)
    tel = latest_telemetry(host)
    assert tel.last_seq == 0 and tel.duty == (1000, 1000, 1000, 1000)
    assert ctl.pin_duty() == want
    send_sp(host, 32767, DUTY_A)  # 32767 ahead: the longest step forward
    assert ctl.wait_pins(ctl.expected_pins(DUTY_A)) == ctl.expected_pins(DUTY_A)
    host.command(C.HELLO)  # restarts the window: an old seq is accepted
    send_sp(host, 5, (5000, 5000, 5000, 5000))
    tel = latest_telemetry(host)
    assert tel.last_seq == 5 and tel.duty == (5000,) * 4


def test_outputs_are_zero_unless_armed_and_enabled(ctl: Controller, host: SerialHost) -> None:
    seen: list[tuple[int, ...]] = []

    def drive(seconds: float, enable: bool = True) -> Telemetry:
        stream(host, DUTY_A, seconds, enable)
        seen.append(ctl.pin_duty())
        return latest_telemetry(host, 0.02)

    assert drive(0.1).duty == ZERO  # DISARMED
    host.command(C.ARM)
    assert drive(0.1, enable=False).duty == ZERO  # ARMED, enable = 0
    assert seen == [ZERO, ZERO]
    assert drive(0.05).duty == DUTY_A
    host.command(C.ESTOP)
    assert drive(0.1).duty == ZERO  # ESTOP
    host.command(C.CLEAR_FAULT)
    host.command(C.ARM)
    trip_watchdog(host)
    assert drive(0.1).duty == ZERO  # FAULT
    assert seen[-2:] == [ZERO, ZERO]
    tr = ctl.trace_copy()
    expected = ctl.expected_pins(DUTY_A)
    assert {d for _, d in tr} <= {ZERO, expected}  # nothing but zero and the commanded duty


def test_wrong_motor_count_is_ignored_and_does_not_feed_the_watchdog(
    ctl: Controller, host: SerialHost
) -> None:
    host.command(C.ARM)
    host.setpoint(DUTY_A)
    for _ in range(30):
        host.sp_seq += 1
        host.port.write(encode(Setpoint(host.sp_seq, True, (1, 2, 3))))
        host.pump_for(0.01)
    tel = latest_telemetry(host)
    assert tel.state is S.FAULT and Fault.LINK in tel.faults


def corrupt(frame: bytes, rng: random.Random) -> bytes:
    """A frame damaged as a noisy or cut link damages it: bit flips or a truncation."""
    body = bytearray(frame)
    if rng.random() < 0.5:
        cut = rng.randrange(2, len(frame) - 1)
        return bytes(body[:cut])
    for _ in range(rng.randint(1, 3)):
        i = rng.randrange(1, len(body) - 1)
        body[i] ^= 1 << rng.randrange(8)
    return bytes(body)


def test_corrupted_and_truncated_frames_are_never_applied(ctl: Controller, host: SerialHost) -> None:
    rng = random.Random(7)
    host.command(C.ARM)
    good: set[tuple[int, ...]] = {ZERO}
    bad: set[tuple[int, ...]] = set()
    for i in range(150):
        host.sp_seq += 1
        duty = (100 + 7 * i, -(200 + 7 * i), 300 + 7 * i, 20000 - 7 * i)
        frame = encode(Setpoint(host.sp_seq, True, duty))
        if i % 3 == 0:
            host.port.write(frame)
            good.add(duty)
        else:
            damaged = corrupt(frame, rng)
            host.port.write(damaged)
            bad.add(duty)
        host.pump_for(0.004)
    host.pump_for(0.03)
    applied = {m.duty for _, m in host.telemetry}
    assert applied <= good and len(applied - {ZERO}) > 10
    assert not applied & bad
    pins = {d for _, d in ctl.trace_copy()}
    assert pins <= {ctl.expected_pins(d) for d in good}


# ---------------------------------------------------------------- watchdog, e-stop
def test_watchdog_trips_at_200ms_and_latches(ctl: Controller, host: SerialHost) -> None:
    trips: list[float] = []
    for run in range(3):
        if run:
            host.command(C.CLEAR_FAULT)
        assert host.command(C.ARM).state is S.ARMED  # type: ignore[union-attr]
        last = (0, 0, 0, 0)
        for i in range(20):  # distinct duties, so the trace shows when the last one applied
            last = (1000 + 50 * i + 200 * run, 0, 0, 0)
            host.setpoint(last)
            host.pump_for(0.01)
        host.pump_for(0.3)
        tr = ctl.trace_copy()
        want = ctl.expected_pins(last)
        t_apply = next(t for t, d in reversed(tr) if d == want)
        t_zero = next(t for t, d in tr if t > t_apply and d == ZERO)
        trips.append(t_zero - t_apply)
        tel = latest_telemetry(host)
        assert tel.state is S.FAULT and Fault.LINK in tel.faults and tel.duty == ZERO
    print(f"{ctl.name}: watchdog (200 ms) trips after " + ", ".join(f"{t * 1e3:.1f}" for t in trips) + " ms")
    assert all(0.190 <= t <= 0.210 for t in trips), trips
    stream(host, DUTY_A, 0.1)  # setpoints after the trip move nothing
    assert ctl.pin_duty() == ZERO
    nak = host.command(C.ARM)
    assert isinstance(nak, Nak) and nak.reason is NakReason.LATCHED


def test_set_watchdog_50ms_takes_effect(ctl: Controller, host: SerialHost) -> None:
    host.command(C.SET_WATCHDOG, 50)
    host.command(C.ARM)
    host.setpoint(DUTY_A)
    host.pump_for(0.15)
    tr = ctl.trace_copy()
    t_apply = next(t for t, d in tr if d == ctl.expected_pins(DUTY_A))
    t_zero = next(t for t, d in tr if t > t_apply and d == ZERO)
    assert 0.045 <= t_zero - t_apply <= 0.055


def test_estop_latches(ctl: Controller, host: SerialHost) -> None:
    host.command(C.ARM)
    stream(host, DUTY_A, 0.05)
    assert ctl.pin_duty() == ctl.expected_pins(DUTY_A)
    e = host.command(C.ESTOP)
    assert isinstance(e, Ack) and e.state is S.ESTOP and Fault.ESTOP in e.faults
    assert ctl.wait_pins(ZERO) == ZERO
    stream(host, DUTY_A, 0.05)
    assert ctl.pin_duty() == ZERO
    assert host.command(C.DISARM).state is S.ESTOP  # type: ignore[union-attr]
    nak = host.command(C.ARM)
    assert isinstance(nak, Nak) and nak.reason is NakReason.LATCHED
    tel = latest_telemetry(host)
    assert tel.state is S.ESTOP and tel.duty == ZERO
    assert host.command(C.CLEAR_FAULT).state is S.DISARMED  # type: ignore[union-attr]
    assert host.command(C.ARM).state is S.ARMED  # type: ignore[union-attr]


def test_hardware_fault_input_latches(ctl: Controller, host: SerialHost) -> None:
    host.command(C.ARM)
    stream(host, DUTY_A, 0.05)
    ctl.fault_input(Fault.OVERCURRENT)
    stream(host, DUTY_A, 0.05)
    tel = latest_telemetry(host)
    assert tel.state is S.FAULT and tel.faults == Fault.OVERCURRENT and tel.duty == ZERO
    assert ctl.pin_duty() == ZERO
    ctl.fault_input(Fault.NONE)
    host.pump_for(0.01)
    assert isinstance(host.command(C.ARM), Nak)
    assert host.command(C.CLEAR_FAULT).faults == Fault.NONE  # type: ignore[union-attr]
    assert host.command(C.ARM).state is S.ARMED  # type: ignore[union-attr]


def test_reboot_sets_reset_until_hello(ctl: Controller, host: SerialHost) -> None:
    host.command(C.ARM)
    stream(host, DUTY_A, 0.05)
    ctl.reboot()
    host.pump_for(0.05)
    tel = latest_telemetry(host)
    assert tel.state is S.DISARMED and tel.faults == Fault.RESET and tel.duty == ZERO
    assert tel.time_us < 100_000  # the clock restarted
    assert ctl.pin_duty() == ZERO
    nak = host.command(C.ARM)
    assert isinstance(nak, Nak) and nak.reason is NakReason.LATCHED
    hello = host.command(C.HELLO)
    assert isinstance(hello, Ack) and hello.faults == Fault.NONE
    assert host.command(C.ARM).state is S.ARMED  # type: ignore[union-attr]


# ---------------------------------------------------------------- telemetry and pins
def test_telemetry_rate_and_last_seq(ctl: Controller, host: SerialHost) -> None:
    host.command(C.ARM)
    host.telemetry.clear()
    stream(host, DUTY_A, 0.5)
    frames = [m for _, m in host.telemetry]
    spans = [(b.time_us - a.time_us) for a, b in itertools.pairwise(frames)]
    # A frame the wire had no room for is superseded by the next (both implementations may
    # skip one under load): periods are whole multiples of 10 ms plus the jitter.
    periods = [p - 10_000 * (round(p / 10_000) - 1) for p in spans]
    arrivals = [t for t, _ in host.telemetry]
    gaps = [(b - a) * 1e6 for a, b in itertools.pairwise(arrivals)]
    print(f"{ctl.name}: telemetry time_us period mean {statistics.mean(periods):.1f} us, "
          f"max |jitter| {max(abs(p - 10_000) for p in periods)} us; host arrival gaps "
          f"sd {statistics.pstdev(gaps):.0f} us, {len(frames)} frames in 0.5 s")
    assert 40 <= len(frames) <= 52
    assert all(abs(p - 10_000) <= 1_000 for p in periods), spans
    assert statistics.mean(periods) == pytest.approx(10_000, abs=50)
    last = frames[-1]
    assert last.last_seq in range(host.sp_seq - 2, host.sp_seq + 1)
    assert last.duty == DUTY_A and last.state is S.ARMED
    enc0, enc1 = frames[0].encoders, frames[-1].encoders
    assert all((b - a) * d > 0 for a, b, d in zip(enc0, enc1, DUTY_A, strict=True))


@pytest.mark.parametrize(
    "duty",
    [(32767, -32767, 1, -1), (40, 41, 42, -20), (16384, -16384, 8191, 24575), (12345, -6789, 30000, -1)],
)
def test_pin_duty_matches_commanded_within_one_pwm_step(
    ctl: Controller, host: SerialHost, duty: tuple[int, int, int, int]
) -> None:
    host.command(C.ARM)
    stream(host, duty, 0.03)
    got = ctl.wait_pins(ctl.expected_pins(duty))
    assert all(abs(g - d) <= ctl.duty_tolerance for g, d in zip(got, duty, strict=True)), (got, duty)
    assert got == ctl.expected_pins(duty)
    assert latest_telemetry(host, 0.02).duty == duty  # telemetry reports the commanded counts


# ---------------------------------------------------------------- through the console's driver
def test_serial_driver_end_to_end(ctl: Controller) -> None:
    from omniball.drivers.motor_driver import LinkState
    from omniball.drivers.serial_driver import SerialMotorDriver

    duty = (0.25, -0.5, 0.75, -1.0)
    counts = tuple(round(d * 32767) for d in duty)
    drv = SerialMotorDriver(ctl.device_path, motor_count=4)
    try:
        drv.connect()
        drv.arm()
        deadline = time.monotonic() + 3.0
        while True:  # stream at 100 Hz until a telemetry frame echoes the duty
            drv.send_duty(duty)
            time.sleep(0.01)
            st = drv.status()
            if st.link is LinkState.CONNECTED and st.telemetry is not None and st.telemetry.duty == counts:
                break
            assert time.monotonic() < deadline, st
        assert st.state is S.ARMED and st.stats.crc_errors <= 1
        assert ctl.wait_pins(ctl.expected_pins(counts)) == ctl.expected_pins(counts)
        print(f"{ctl.name}: driver RTT p50 {st.stats.rtt_ms_p50:.2f} ms")
    finally:
        drv.close()
    assert ctl.wait_pins(ZERO) == ZERO
