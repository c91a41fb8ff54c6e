"""The control lease: one controlling client session at a time; others observe.

A session is opened by the server for each browser tab or API client and named by a secret
(``secrets.token_urlsafe``) that only that client receives; the lease is keyed by the secret,
never by a name a client chose. Sessions carry a readable :class:`~web.service.ClientInfo`
for display and the event log. A lease is renewed by its holder's traffic and lapses after
``ttl_s`` of silence, after which the next session to send a command takes it. Takeover is
explicit and remembered, so the previous holder learns who took control and when. E-stop
never needs the lease.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from omniball.web.formatting import clock_hms
from omniball.web.service import ClientInfo, ClientKind, NotOwner, OwnerInfo, Takeover, UnknownLease

#: API sessions that hold no control are forgotten after this long without use (s).
SESSION_IDLE_S = 3600.0
#: At most this many open sessions; the least recently used API session without control goes.
MAX_SESSIONS = 1000

OnChange = Callable[[ClientInfo | None, ClientInfo | None, str], None]


class NotOwnerError(NotOwner):
    """The session does not hold the lease (the message says who does): the service's
    ``NotOwner``, so callers of :meth:`Ownership.require` pass it on as it is."""


class UnknownLeaseError(NotOwnerError, UnknownLease):
    """The secret names no open session (the service's ``UnknownLease``)."""


@dataclass(slots=True)
class _Session:
    info: ClientInfo
    used: float  # monotonic s
    taken: tuple[str, Takeover] | None = None  # (taker's secret, what happened)


class Ownership:
    """Sessions and the lease over them. Thread-safe. A ``client`` argument is a session's
    secret (as everywhere in the service). ``on_change(old, new, why)`` is called outside the
    lock with readable identities; ``why`` is acquired, takeover or released."""

    def __init__(
        self,
        on_change: OnChange,
        *,
        ttl_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self._sessions: dict[str, _Session] = {}
        self._owner: str | None = None
        self._since = 0.0  # wall s
        self._renewed = 0.0  # monotonic s
        self._ttl = ttl_s
        self._clock = clock
        self._wall = wall
        self._lock = threading.Lock()
        self._on_change = on_change

    # -- sessions ------------------------------------------------------------------------------

    def open(self, info: ClientInfo) -> str:
        """A new session for ``info``; returns its secret."""
        secret = secrets.token_urlsafe(32)
        with self._lock:
            self._prune(self._clock())
            self._sessions[secret] = _Session(info, self._clock())
        return secret

    def close(self, client: str) -> None:
        """Forget session ``client``; releases the lease if it holds it."""
        self.release(client)
        with self._lock:
            self._sessions.pop(client, None)

    def info(self, client: str) -> ClientInfo | None:
        with self._lock:
            s = self._sessions.get(client)
            return s.info if s is not None else None

    def label(self, client: str) -> str:
        """The readable name of session ``client``; any other string is a name the server
        chose itself (an API e-stop without a lease) and is returned as is."""
        info = self.info(client)
        return info.label if info is not None else client

    def _prune(self, now: float) -> None:
        def droppable(key: str, s: _Session) -> bool:
            return s.info.kind is not ClientKind.PAGE and key != self._live_owner(now)

        for key, s in list(self._sessions.items()):
            if droppable(key, s) and now - s.used > SESSION_IDLE_S:
                del self._sessions[key]
        if len(self._sessions) >= MAX_SESSIONS:
            spare = sorted((s.used, k) for k, s in self._sessions.items() if droppable(k, s))
            for _used, key in spare[: len(self._sessions) - MAX_SESSIONS + 1]:
                del self._sessions[key]

    # -- the lease -----------------------------------------------------------------------------

    def _live_owner(self, now: float) -> str | None:
        if self._owner is not None and now - self._renewed > self._ttl:
            return None
        return self._owner

    def owner(self) -> OwnerInfo | None:
        """The holder's readable identity and since when; None if free or lapsed."""
        with self._lock:
            key = self._live_owner(self._clock())
            if key is None:
                return None
            return OwnerInfo(self._sessions[key].info, self._since)

    def is_owner(self, client: str) -> bool:
        with self._lock:
            return client in self._sessions and self._live_owner(self._clock()) == client

    def require(self, client: str) -> None:
        """Renew ``client``'s lease, taking a free or lapsed one; raise if it is no session
        (UnknownLeaseError) or another session holds the lease (NotOwnerError)."""
        with self._lock:
            now = self._clock()
            session = self._session(client, now)
            holder = self._live_owner(now)
            if holder is not None and holder != client:
                raise NotOwnerError(self._refusal(session, holder))
            change = self._acquire(client, now) if holder is None else None
            self._renewed = now
        if change:
            self._on_change(*change)

    def take(self, client: str) -> None:
        """Take the lease from whoever holds it; the holder's session remembers who and when."""
        with self._lock:
            now = self._clock()
            self._session(client, now)
            holder = self._live_owner(now)
            if holder == client:
                self._renewed = now
                return
            if holder is not None:
                self._sessions[holder].taken = (client, Takeover(self._sessions[client].info, self._wall()))
            change = self._acquire(client, now)
            if holder is not None:
                change = (self._sessions[holder].info, change[1], "takeover")
        self._on_change(*change)

    def renew(self, client: str) -> None:
        """Renew the lease if ``client`` still holds it; never takes it."""
        with self._lock:
            now = self._clock()
            if client in self._sessions and self._live_owner(now) == client:
                self._renewed = now
                self._sessions[client].used = now

    def release(self, client: str) -> None:
        with self._lock:
            if self._owner != client or client not in self._sessions:
                return
            self._owner = None
            info = self._sessions[client].info
        self._on_change(info, None, "released")

    def taken_from(self, client: str) -> Takeover | None:
        """The takeover that ended ``client``'s control while its taker still holds it."""
        with self._lock:
            s = self._sessions.get(client)
            if s is None or s.taken is None or self._live_owner(self._clock()) != s.taken[0]:
                return None
            return s.taken[1]

    # -- helpers (under the lock) --------------------------------------------------------------

    def _session(self, secret: str, now: float) -> _Session:
        s = self._sessions.get(secret)
        if s is None:
            raise UnknownLeaseError(
                "unknown control lease: get one with POST /api/control (header X-Control-Lease)"
            )
        s.used = now
        return s

    def _acquire(self, secret: str, now: float) -> tuple[ClientInfo | None, ClientInfo | None, str]:
        """Make ``secret`` the holder (the old holder is None or lapsed); the change to report."""
        old = self._sessions.get(self._owner) if self._owner is not None else None
        self._owner, self._renewed, self._since = secret, now, self._wall()
        self._sessions[secret].taken = None
        return (old.info if old is not None else None, self._sessions[secret].info, "acquired")

    def _refusal(self, session: _Session, holder: str) -> str:
        if session.taken is not None and session.taken[0] == holder:
            t = session.taken[1]
            return f"control was taken by {t.by.label} at {clock_hms(t.at_s)}"
        return f"control is held by {self._sessions[holder].info.label} since {clock_hms(self._since)}"
