"""The host-side motor driver interface, its status records and link states."""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from types import TracebackType
from typing import Protocol, Self

from drivers.protocol import ControllerState, Fault, Telemetry, seq_newer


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
    telemetry period of sampling delay. setpoints_lost is a lower-bound estimate: setpoints
    still not applied one grace period (3 telemetry periods) after sending and superseded
    before any telemetry echoed them.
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
    telemetry frame arrived, None if none did."""

    link: LinkState
    state: ControllerState | None
    faults: Fault
    telemetry: Telemetry | None
    telemetry_age_s: float | None
    armed_since_connect: bool
    stats: LinkStats
    last_error: str | None = None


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
    """RTT and loss estimate from telemetry echoes of setpoint seqs. Times in seconds."""

    def __init__(self, grace_s: float, rtt_window: int, ring: int = 256) -> None:
        self.grace_s = grace_s
        self.rtts_ms: deque[float] = deque(maxlen=rtt_window)
        self.rtt_ms_last: float | None = None
        self.lost = 0
        self._ring = ring
        self._sent: OrderedDict[int, float] = OrderedDict()
        self._suspect: set[int] = set()
        self._last_echo: int | None = None

    def clear(self) -> None:
        self._sent.clear()
        self._suspect.clear()
        self._last_echo = None

    def sent(self, seq: int, t_s: float) -> None:
        self._sent[seq] = t_s
        if len(self._sent) > self._ring:  # no echoes at all: forget without counting
            old, _ = self._sent.popitem(last=False)
            self._suspect.discard(old)

    def echoed(self, seq: int, t_s: float) -> None:
        if seq != self._last_echo:
            sent_t = self._sent.pop(seq, None)
            if sent_t is None:
                return  # a seq we never sent (previous session, nothing applied yet)
            self._last_echo = seq
            self._suspect.discard(seq)
            self.rtt_ms_last = (t_s - sent_t) * 1e3
            self.rtts_ms.append(self.rtt_ms_last)
            for old in [s for s in self._sent if seq_newer(seq, s)]:
                del self._sent[old]  # superseded: applied or lost, counted if overdue
                if old in self._suspect:
                    self._suspect.discard(old)
                    self.lost += 1
        # Everything left is newer than the echo; overdue ones are probably lost.
        self._suspect.update(s for s, t in self._sent.items() if t_s - t > self.grace_s)
