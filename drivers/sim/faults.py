"""Fault injection for the firmware emulator, in the spirit of OctoPrint's virtual printer.

A `FaultConfig` is an immutable description of how bad the link is; a `FaultInjector` applies
it to byte streams with a seeded PRNG, so a given seed and call sequence always corrupts the
same bytes. The emulator owns one injector and exposes runtime commands that swap its config
(`inject_garble`, `inject_drop`, `delay_replies`, `go_silent`).
"""

from __future__ import annotations

import math
import random
import threading
from collections import deque
from dataclasses import dataclass, replace
from typing import NamedTuple


class InvalidFaultConfig(ValueError):
    """A fault-injection parameter is out of range; names the field, the value and the rule."""

    def __init__(self, field: str, value: object, rule: str) -> None:
        super().__init__(f"{field}={value!r}: {rule}")
        self.field = field
        self.value = value
        self.rule = rule


def _check_rate(field: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and 0.0 <= value <= 1.0):
        raise InvalidFaultConfig(field, value, "must be a finite probability in [0, 1]")


@dataclass(frozen=True, slots=True)
class FaultConfig:
    """How the emulated link misbehaves.

    garble_rate: probability per output byte of flipping one random bit.
    drop_rate: probability per output byte of dropping it.
    reply_delay_s: every output frame is held back this long (seconds, emulator time).
    silent: the controller sends nothing at all (frames are generated and discarded).
    rx_garble_rate: probability per incoming byte of flipping one random bit.
    """

    garble_rate: float = 0.0
    drop_rate: float = 0.0
    reply_delay_s: float = 0.0
    silent: bool = False
    rx_garble_rate: float = 0.0

    def __post_init__(self) -> None:
        _check_rate("garble_rate", self.garble_rate)
        _check_rate("drop_rate", self.drop_rate)
        _check_rate("rx_garble_rate", self.rx_garble_rate)
        d = self.reply_delay_s
        if not (isinstance(d, int | float) and math.isfinite(d) and 0.0 <= d <= 60.0):
            raise InvalidFaultConfig("reply_delay_s", d, "must be finite and in [0, 60] s")
        if not isinstance(self.silent, bool):
            raise InvalidFaultConfig("silent", self.silent, "must be a bool")


_NO_FAULTS = FaultConfig()


@dataclass(frozen=True, slots=True)
class FaultCounters:
    """Bytes touched by fault injection since construction."""

    tx_bytes_garbled: int
    tx_bytes_dropped: int
    tx_frames_silenced: int
    rx_bytes_garbled: int


class FaultInjector:
    """Applies a `FaultConfig` to byte streams; deterministic for a given seed.

    TX and RX use separate PRNG streams so corrupting incoming bytes does not shift which
    outgoing bytes get corrupted.
    """

    def __init__(self, config: FaultConfig | None = None, *, seed: int = 0) -> None:
        self.config = config if config is not None else FaultConfig()  # sets self.clean
        self._tx_rng = random.Random(seed)
        self._rx_rng = random.Random(seed ^ 0x5EED_F00D)
        self._tx_garbled = 0
        self._tx_dropped = 0
        self._tx_silenced = 0
        self._rx_garbled = 0

    @property
    def config(self) -> FaultConfig:
        """The fault injection in force."""
        return self._config

    @config.setter
    def config(self, config: FaultConfig) -> None:
        self._config = config
        #: No fault at all: frames pass untouched and undelayed (the emulator's fast path).
        self.clean = config == _NO_FAULTS

    def set_garble(self, rate: float) -> None:
        """Per-byte probability of a bit flip on output."""
        self.config = replace(self.config, garble_rate=rate)

    def set_drop(self, rate: float) -> None:
        """Per-byte probability of dropping an output byte."""
        self.config = replace(self.config, drop_rate=rate)

    def set_reply_delay(self, delay_s: float) -> None:
        """Hold every output frame back by delay_s seconds."""
        self.config = replace(self.config, reply_delay_s=delay_s)

    def set_silent(self, silent: bool) -> None:
        """Send nothing while True."""
        self.config = replace(self.config, silent=silent)

    def set_rx_garble(self, rate: float) -> None:
        """Per-byte probability of a bit flip on input."""
        self.config = replace(self.config, rx_garble_rate=rate)

    # --- stream transforms ---------------------------------------------------------------
    def silence(self, frame: bytes) -> bool:
        """True (and counted) if `frame` must be discarded because the link is silent."""
        if self.config.silent:
            self._tx_silenced += 1
            return True
        return False

    def corrupt_tx(self, data: bytes) -> bytes:
        """Drop and garble output bytes at the configured rates."""
        drop = self.config.drop_rate
        garble = self.config.garble_rate
        if not data or (drop == 0.0 and garble == 0.0):
            return data
        rng = self._tx_rng
        out = bytearray()
        for b in data:
            if drop > 0.0 and rng.random() < drop:
                self._tx_dropped += 1
                continue
            if garble > 0.0 and rng.random() < garble:
                b ^= 1 << rng.randrange(8)
                self._tx_garbled += 1
            out.append(b)
        return bytes(out)

    def corrupt_rx(self, data: bytes) -> bytes:
        """Garble incoming bytes at the configured rate."""
        rate = self.config.rx_garble_rate
        if not data or rate == 0.0:
            return data
        rng = self._rx_rng
        out = bytearray(data)
        for i in range(len(out)):
            if rng.random() < rate:
                out[i] ^= 1 << rng.randrange(8)
                self._rx_garbled += 1
        return bytes(out)

    @property
    def counters(self) -> FaultCounters:
        return FaultCounters(
            tx_bytes_garbled=self._tx_garbled,
            tx_bytes_dropped=self._tx_dropped,
            tx_frames_silenced=self._tx_silenced,
            rx_bytes_garbled=self._rx_garbled,
        )


class FaultCommands:
    """Runtime fault commands (OctoPrint `!!DEBUG:` style), mixed into the emulator.

    The host class provides `_injector` and the `_lock` that guards it.
    """

    _injector: FaultInjector
    _lock: threading.RLock

    def inject_garble(self, rate: float) -> None:
        """Flip a random bit in each output byte with probability `rate`."""
        with self._lock:
            self._injector.set_garble(rate)

    def inject_drop(self, rate: float) -> None:
        """Drop each output byte with probability `rate`."""
        with self._lock:
            self._injector.set_drop(rate)

    def inject_rx_garble(self, rate: float) -> None:
        """Flip a random bit in each incoming byte with probability `rate`."""
        with self._lock:
            self._injector.set_rx_garble(rate)

    def delay_replies(self, delay_s: float) -> None:
        """Hold every frame generated from now on back by delay_s seconds."""
        with self._lock:
            self._injector.set_reply_delay(delay_s)

    def go_silent(self, silent: bool) -> None:
        """While True, generated frames are discarded (the controller goes AWOL)."""
        with self._lock:
            self._injector.set_silent(silent)

    @property
    def fault_config(self) -> FaultConfig:
        """The fault injection in force now."""
        return self._injector.config


class _Queued(NamedTuple):
    release_s: float
    telemetry: bool
    frame: bytes


class TxQueue:
    """The controller's output path: frames wait out the reply delay here, then leave through
    the injector's drop/garble. Silent mode discards frames as they are queued.

    Counters: `overflowed` (frames refused because max_frames were queued) and
    `telemetry_superseded` (stale telemetry dropped under wire backpressure, see take()).
    """

    def __init__(self, injector: FaultInjector, *, max_frames: int = 1024) -> None:
        self._injector = injector
        self._max_frames = max_frames
        self._q: deque[_Queued] = deque()
        self.overflowed = 0
        self.telemetry_superseded = 0

    def push(self, frame: bytes, now_s: float, *, telemetry: bool = False) -> None:
        """Queue `frame` generated at now_s; it becomes due after the reply delay."""
        injector = self._injector
        if injector.clean:  # no silence, no delay: the per-tick case
            delay_s = 0.0
        elif injector.silence(frame):
            return
        else:
            delay_s = injector.config.reply_delay_s
        if len(self._q) >= self._max_frames:
            self.overflowed += 1
            return
        self._q.append(_Queued(now_s + delay_s, telemetry, frame))

    def take(self, now_s: float, max_bytes: int | None = None) -> bytes:
        """Whole frames due by now_s, in order, after drop/garble injection.

        With max_bytes (a wire-limited caller passes the room in its TX FIFO), a telemetry
        frame still waiting when a newer one is due is dropped as stale, as firmware only
        queues telemetry when the UART has room; then frames are returned while they fit
        (always at least one).
        """
        q = self._q
        if len(q) == 1 and q[0].release_s <= now_s and self._injector.clean:
            return q.popleft().frame  # one frame per tick, no fault: as below, in short
        n_due = next((i for i, p in enumerate(self._q) if p.release_s > now_s), len(self._q))
        if max_bytes is not None and n_due > 1:
            due = [self._q.popleft() for _ in range(n_due)]
            newest = max((i for i, p in enumerate(due) if p.telemetry), default=-1)
            keep = [p for i, p in enumerate(due) if not p.telemetry or i == newest]
            self.telemetry_superseded += n_due - len(keep)
            self._q.extendleft(reversed(keep))
            n_due = len(keep)
        chunks: list[bytes] = []
        size = 0
        for _ in range(n_due):
            frame = self._q[0].frame
            if max_bytes is not None and chunks and size + len(frame) > max_bytes:
                break
            self._q.popleft()
            size += len(frame)
            chunks.append(self._injector.corrupt_tx(frame))
        return b"".join(chunks)

    def next_release_s(self, now_s: float) -> float:
        """When the next frame held back by the reply delay becomes due; inf if none."""
        return next((p.release_s for p in self._q if p.release_s > now_s), math.inf)

    def clear(self) -> None:
        """Forget every queued frame (power loss)."""
        self._q.clear()
