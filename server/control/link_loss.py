"""When the control loop counts the robot link as lost during a run."""

from __future__ import annotations

from omniball.drivers.motor_driver import DriverStatus, LinkState
from omniball.drivers.protocol import ControllerState

LINK_LOSS_S = 0.2
"""Telemetry stale for longer than this (s, the firmware watchdog) counts as link loss mid-run;
a shorter gap (3 missed periods is "stale") is tolerated on a loaded host."""


class LinkLoss:
    """Tracks how long telemetry has been stale. Not locked: the loop calls it under its lock."""

    def __init__(self) -> None:
        self._stale_since: float | None = None

    def observe(self, now: float, link: LinkState) -> None:
        if link is LinkState.STALE:
            if self._stale_since is None:
                self._stale_since = now
        else:
            self._stale_since = None

    def lost(self, now: float, status: DriverStatus) -> str | None:
        """Why the link counts as lost at ``now`` (disconnected, stale for over LINK_LOSS_S, or
        the controller in FAULT), as the run's fault text; None while it holds."""
        link, state = status.link, status.state
        stale_too_long = self._stale_since is not None and now - self._stale_since > LINK_LOSS_S
        if not (link is LinkState.DISCONNECTED or stale_too_long or state is ControllerState.FAULT):
            return None
        faults = status.telemetry.faults if status.telemetry is not None else None
        flags = f" (faults {faults.name})" if faults else ""
        quiet = now - self._stale_since if self._stale_since is not None else None
        stale = f", no telemetry for {quiet:.2f} s" if quiet is not None else ""
        ctrl = state.name if state else "unknown"
        return f"link {link.value}{stale}, controller {ctrl}{flags}"
