"""The host-side motor driver interface, its status records and link states."""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from types import TracebackType
from typing import Protocol, Self

from omniball.drivers.protocol import ControllerState, Fault, Telemetry, seq_newer


class LinkState(Enum):
    """DISCONNECTED: no port open (also between reconnect attempts). CONNECTING: port open,
    HELLO in progress. CONNECTED: handshake done, telemetry fresh. STALE: handshake done but
    no telemetry for more than 3 telemetry periods."""

    DISCONNECTED = "disconnected"
    CONNECTING = "connecting"
    CONNECTED = "connected"
    STALE = "stale"


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Cumulative link counters since the driver was created.

    crc_errors counts every rejected frame (CRC, COBS, length, type, version).
    rtt_ms_* is setpoint write → first telemetry echoing its seq, so it includes up to one
    telemetry period of sampling delay. setpoints_lost is an estimate (see EchoTracker):
    setpoints the controller should have been applying at a telemetry sample one
    telemetry period after sending, but was not. It counts lost setpoints and ones more
    than a period late, and is a lower bound when setpoints outpace telemetry.
    """

    frames_sent: int = 0
    frames_received: int = 0
    crc_errors: int = 0
    commands_retried: int = 0
    rtt_ms_last: float | None = None
    rtt_ms_p50: float | None = None
    setpoints_lost: int = 0
    reconnects: int = 0


@dataclass(frozen=True, slots=True)
class DriverStatus:
    """Snapshot of the driver. state/faults are the last values the controller reported
    (None / NONE before the first answer); telemetry_age_s is seconds since the newest
    telemetry frame arrived, None if none did.

    What every controller reports: link, state, faults, telemetry encoders and applied duty,
    the link counters. A controller without setpoint echoes (RoboClaw) reports
    ``telemetry.last_seq`` as 0 and ``time_us`` on the host clock since connect, its RTT as
    command-to-acknowledgement time, and drivers without an arming command (RoboClaw) keep
    ARMED/DISARMED and the latched ESTOP/LINK host-side."""

    link: LinkState
    state: ControllerState | None
    faults: Fault
    telemetry: Telemetry | None
    telemetry_age_s: float | None
    armed_since_connect: bool
    stats: LinkStats
    last_error: str | None = None  # most recent link failure, kept after recovery
    #: Controller faults that have no Fault bit (e.g. a RoboClaw's OVERTEMP, LOGIC_BATTERY_LOW);
    #: while any is set the state is FAULT. Always () for the omniball protocol.
    detail: tuple[str, ...] = ()


class MotorDriver(Protocol):
    """A connection to one motor controller. Duties are fractions in [-1, 1] per motor."""

    def connect(self) -> None:
        """Open the link and handshake; raise HandshakeError or LinkError on failure."""

    def arm(self) -> None:
        """Enable the motors; raise CommandRejected (NAK) or LinkError."""

    def disarm(self) -> None:
        """Zero the motors and leave ARMED."""

    def clear_fault(self) -> None:
        """Clear latched faults (LINK, ESTOP, ...); the controller goes to DISARMED."""

    def send_duty(self, duties: Sequence[float]) -> None:
        """Stream one duty setpoint; sends enable=0 zeros unless armed since connect."""

    def stop(self) -> None:
        """Send a zero-duty setpoint now."""

    def estop(self) -> None:
        """Zero setpoint immediately, then the latched ESTOP command."""

    def status(self) -> DriverStatus:
        """Return a snapshot of link and controller state."""

    def close(self) -> None:
        """Best-effort zero setpoint + DISARM, then release the link. Idempotent."""

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class EchoTracker:
    """RTT and loss estimate from telemetry echoes of setpoint seqs. Times in seconds.

    Each telemetry sample is placed on the host clock: controller time_us plus the
    smallest recent (arrival - controller time), which strips host-side queueing and
    reader delays. At that sample time the controller should be applying the newest
    setpoint sent at least grace_s earlier. If it echoes an older seq, that setpoint
    counts as lost (or later than grace_s, which is as bad). Each setpoint is checked at
    most once, and only setpoints that are the due one at some sample are checked. When
    setpoints outpace telemetry, the count is therefore a lower bound.
    """

    def __init__(self, grace_s: float, rtt_window: int, ring: int = 256) -> None:
        self.grace_s = grace_s
        self.rtts_ms: deque[float] = deque(maxlen=rtt_window)
        self.rtt_ms_last: float | None = None
        self.lost = 0
        self.checked = 0
        self._ring = ring
        self._sent: OrderedDict[int, float] = OrderedDict()  # seq -> send time, for RTT
        self._due: deque[tuple[int, float]] = deque(maxlen=ring)  # not yet checked
        self._offsets: deque[float] = deque(maxlen=64)  # arrival - controller time
        self._prev_us: int | None = None
        self._wraps = 0

    def clear(self) -> None:
        """Forget everything except the counters (after a reconnect)."""
        self._sent.clear()
        self._due.clear()
        self._offsets.clear()
        self._prev_us = None

    def sent(self, seq: int, t_s: float) -> None:
        self._sent[seq] = t_s
        self._due.append((seq, t_s))
        if len(self._sent) > self._ring:
            self._sent.popitem(last=False)

    def _sample_time(self, t_s: float, time_us: int) -> float:
        if self._prev_us is not None and time_us < self._prev_us:
            if self._prev_us - time_us > 1 << 31:
                self._wraps += 1  # u32 wrap (every 71.6 min)
            else:
                self._offsets.clear()  # controller rebooted: new time base
        self._prev_us = time_us
        ctrl_s = (time_us + (self._wraps << 32)) * 1e-6
        self._offsets.append(t_s - ctrl_s)
        return ctrl_s + min(self._offsets)

    def echoed(self, seq: int, t_s: float, time_us: int) -> None:
        """Telemetry echoing ``seq`` arrived at host time t_s, sampled at controller time_us."""
        sent_t = self._sent.pop(seq, None)
        if sent_t is not None:  # first echo of one of our seqs
            self.rtt_ms_last = (t_s - sent_t) * 1e3
            self.rtts_ms.append(self.rtt_ms_last)
        sample_t = self._sample_time(t_s, time_us)
        due: int | None = None
        while self._due and self._due[0][1] <= sample_t - self.grace_s:
            due = self._due.popleft()[0]  # earlier ones were superseded before a sample
        if due is not None:
            self.checked += 1
            if seq_newer(due, seq):
                self.lost += 1
