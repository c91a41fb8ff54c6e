"""The control lease: one controlling client at a time; others observe. Takeover is explicit.

A lease is renewed by its holder's traffic and lapses after ``ttl_s`` of silence, after which
the next client to send a command takes it. E-stop never needs the lease.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class NotOwnerError(Exception):
    """The client does not hold the lease."""


class Ownership:
    def __init__(
        self,
        on_change: Callable[[str | None, str | None, str], None],
        *,
        ttl_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._owner: str | None = None
        self._renewed = 0.0
        self._ttl = ttl_s
        self._clock = clock
        self._lock = threading.Lock()
        self._on_change = on_change

    def owner(self) -> str | None:
        with self._lock:
            if self._owner is not None and self._clock() - self._renewed > self._ttl:
                return None
            return self._owner

    def require(self, client: str) -> None:
        """Renew ``client``'s lease, taking a free or lapsed one; raise if someone else holds it."""
        change = None
        with self._lock:
            now = self._clock()
            lapsed = self._owner is None or now - self._renewed > self._ttl
            if self._owner == client or lapsed:
                if self._owner != client:
                    change = (self._owner, client, "acquired")
                self._owner, self._renewed = client, now
            else:
                raise NotOwnerError(f"control is held by {self._owner}; take control first")
        if change:
            self._on_change(*change)

    def is_owner(self, client: str) -> bool:
        return self.owner() == client

    def renew(self, client: str) -> None:
        with self._lock:
            if self._owner == client:
                self._renewed = self._clock()

    def take(self, client: str) -> None:
        with self._lock:
            previous = self._owner
            self._owner, self._renewed = client, self._clock()
        if previous != client:
            self._on_change(previous, client, "takeover")

    def release(self, client: str) -> None:
        with self._lock:
            if self._owner != client:
                return
            self._owner = None
        self._on_change(client, None, "released")
