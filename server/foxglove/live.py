"""The live Foxglove bridge: the console's channels (``channels.py``) streamed while it runs.

A daemon thread reads the loop's snapshot and the driver status ``LIVE_RATE_HZ`` times a
second, the same cached reads the 3D page makes (never a call that waits on the loop's
work), and logs them into its own SDK context, whose only sink is the SDK's WebSocket server on
a private loopback port; :class:`~omniball.server.foxglove.guard.GuardedPort` puts the access
policy in front of it on the console's Foxglove port. While no client subscribes to anything
the thread reads nothing. ``/scene`` is sent when a client subscribes to it, when the run, the
geometry or the arena changes, and every ``SCENE_EVERY_S``; ``/run/events`` carries the event
log's new entries every ``EVENTS_EVERY_S``. Log times are UNIX ns at the read.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol

import foxglove
import numpy as np
from foxglove.websocket import ChannelView, Client, ServerListener
from omniball.drivers.motor_driver import DriverStatus
from omniball.drivers.protocol import counts_to_duty
from omniball.planner.geometry import DriveGeometry
from omniball.planner.params import MotionParams
from omniball.planner.plan import WaypointMode, plan_path
from omniball.planner.waypoints import waypoints_from_json
from omniball.server.control.status import LoopSnapshot
from omniball.server.foxglove.channels import BASE_LINK, PLANNED, TOPIC_SCENE, PoseXY, RunChannels
from omniball.server.foxglove.guard import GuardedPort, Policy
from omniball.server.foxglove.scene import SceneSpec, scene_update, waypoints_of
from omniball.server.storage import Database

_log = logging.getLogger("omniball.foxglove")

LIVE_RATE_HZ = 50.0
SCENE_EVERY_S = 1.0
EVENTS_EVERY_S = 0.5


class _Host(Protocol):
    def snapshot(self) -> LoopSnapshot: ...
    def driver_status(self) -> DriverStatus: ...


class BridgeSource(Protocol):
    """What the bridge reads of the console (``ConsoleService`` has it all)."""

    @property
    def host(self) -> _Host: ...
    @property
    def db(self) -> Database: ...
    def geometry(self) -> DriveGeometry: ...
    def arena_half_size_m(self) -> float: ...


class _Subscriptions(ServerListener):
    """The SDK server's listener: counts subscriptions; flags a new ``/scene`` subscriber."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._count = 0
        self.scene_wanted = threading.Event()

    @property
    def count(self) -> int:
        with self._lock:
            return self._count

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self._count += 1
        if channel.topic == TOPIC_SCENE:
            self.scene_wanted.set()

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self._count = max(0, self._count - 1)


@dataclass(frozen=True, slots=True)
class _RunScene:
    run_id: int | None
    geometry: DriveGeometry
    arena_half_size_m: float


def planned_path(meta: dict[str, Any], geometry: DriveGeometry) -> np.ndarray:
    """(n, 2) planned positions (m) of a plan run from its stored meta (waypoints, params, mode,
    dt_s), planned again as the console planned it; empty when the run has no plan."""
    try:
        wps = waypoints_from_json({"waypoints": meta["waypoints"]})
        params = MotionParams.from_json(meta["params"])
        plan = plan_path(
            wps, params, geometry, float(meta.get("dt_s", 0.01)), WaypointMode(meta.get("mode", "stop"))
        )
    except Exception:  # a run without a plan (jog, schedule) or one this planner cannot redo
        return np.zeros((0, 2))
    return np.column_stack([plan.samples.x_m, plan.samples.y_m])


class FoxgloveBridge:
    """The live server on ``(host, port)`` under ``policy`` (``AccessPolicy.decide``)."""

    def __init__(
        self, source: BridgeSource, *, host: str, port: int, policy: Policy, rate_hz: float = LIVE_RATE_HZ
    ) -> None:
        self._source = source
        self._host = host
        self._policy = policy
        self._period_s = 1.0 / rate_hz
        self._requested_port = port
        self._subs = _Subscriptions()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._guard: GuardedPort | None = None
        self._context = foxglove.Context()
        self._channels = RunChannels(self._context)
        self._scene_key: _RunScene | None = None
        self._scene_spec: SceneSpec | None = None
        self._next_scene_s = 0.0
        self._next_events_s = 0.0
        self._events_since = time.time()
        self.ticks = 0

    @property
    def port(self) -> int:
        return self._guard.port if self._guard is not None else self._requested_port

    def url(self, shown_host: str) -> str:
        return f"ws://{shown_host}:{self.port}"

    def start(self) -> None:
        """Start the SDK server, the guarded port and the publishing thread."""
        self._server = foxglove.start_server(
            name="omniball", host="127.0.0.1", port=0, context=self._context, server_listener=self._subs
        )
        self._guard = GuardedPort(self._policy, self._host, self._requested_port, int(self._server.port))
        try:
            self._guard.start()
        except BaseException:
            self._server.stop()
            raise
        self._thread = threading.Thread(target=self._run, name="omniball-foxglove", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        if self._guard is not None:
            self._guard.stop()
        if self._server is not None:
            self._server.stop()
        self._channels.close()

    def _run(self) -> None:
        next_t = time.monotonic()
        failures = 0
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            now = time.monotonic()
            next_t = max(next_t + self._period_s, now)  # a late tick is not made up for
            if self._subs.count == 0:
                continue
            try:
                self.tick(now)
                failures = 0
            except Exception:
                failures += 1
                if failures in (1, 100) or failures % 1000 == 0:
                    _log.exception("foxglove bridge: publishing failed (%d in a row)", failures)

    def tick(self, now_s: float) -> None:
        """One read of the console and the messages it makes."""
        host = self._source.host
        snap = host.snapshot()
        drv = host.driver_status()
        ns = time.time_ns()
        ch = self._channels
        if snap.measured_pose is not None:
            p = snap.measured_pose
            ch.log_pose(ns, BASE_LINK, PoseXY(p.x_m, p.y_m, p.heading_rad))
        if snap.planned_pose is not None:
            p = snap.planned_pose
            ch.log_pose(ns, PLANNED, PoseXY(p.x_m, p.y_m, p.heading_rad))
        cmd = snap.command
        ch.log_command(ns, cmd.vx_m_s, cmd.vy_m_s, cmd.wz_rad_s, snap.duty)
        ch.log_telemetry(ns, telemetry_message(drv))
        self._maybe_scene(ns, now_s, snap)
        if now_s >= self._next_events_s:
            self._next_events_s = now_s + EVENTS_EVERY_S
            self._log_events(ns)
        self.ticks += 1

    def _maybe_scene(self, ns: int, now_s: float, snap: LoopSnapshot) -> None:
        src = self._source
        key = _RunScene(snap.run_id, src.geometry(), src.arena_half_size_m())
        wanted = self._subs.scene_wanted.is_set()
        if key == self._scene_key and not wanted and now_s < self._next_scene_s:
            return
        self._subs.scene_wanted.clear()
        if key != self._scene_key or self._scene_spec is None:
            self._scene_spec = self._spec(key)
            self._scene_key = key
        self._next_scene_s = now_s + SCENE_EVERY_S
        ch = self._channels
        ch.scene.log(scene_update(ns, self._scene_spec, planned=snap.planned_pose is not None), log_time=ns)

    def _spec(self, key: _RunScene) -> SceneSpec:
        balls = tuple((b.px_m, b.py_m) for b in key.geometry.balls)
        waypoints: tuple[PoseXY, ...] = ()
        path = np.zeros((0, 2))
        if key.run_id is not None:
            try:
                meta = self._source.db.get_run(key.run_id).meta
            except Exception:
                meta = {}
            waypoints = waypoints_of(meta.get("waypoints"))
            path = planned_path(meta, key.geometry)
        return SceneSpec(balls, waypoints, path, key.arena_half_size_m)

    def _log_events(self, ns: int) -> None:
        events = self._source.db.list_events(since=self._events_since, limit=1000)
        for e in events:
            self._channels.log_event(ns, e.kind.value, e.run_id, e.t, e.detail)
            self._events_since = max(self._events_since, e.t)


def telemetry_message(drv: DriverStatus) -> dict[str, Any]:
    """``/telemetry`` from a driver status (the same fields an export has)."""
    tel = drv.telemetry
    applied: list[float | None] = [counts_to_duty(d) for d in tel.duty] if tel is not None else []
    rtt = drv.stats.rtt_ms_p50
    age = drv.telemetry_age_s
    return {
        "applied_duty_frac": applied,
        "link": drv.link.value,
        "controller": drv.state.name if drv.state is not None else None,
        "rtt_ms": rtt if rtt is not None and math.isfinite(rtt) else None,
        "telemetry_age_s": age if age is not None and math.isfinite(age) else None,
    }
