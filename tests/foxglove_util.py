"""Helpers for the Foxglove tests and bench: a synthetic stored run, decoding MCAP and
live-socket messages (protobuf from the channel's FileDescriptorSet, JSON otherwise)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from omniball.planner.geometry import preset
from omniball.server.lab.metrics import sample_columns
from omniball.server.storage import Database, Run, RunKind, RunStatus

RATE_HZ = 100.0


def synthetic_run(db: Database, duration_s: float, *, rate_hz: float = RATE_HZ) -> Run:
    """A stored run of ``duration_s`` at ``rate_hz``: the plan drives a circle of radius 2 m
    while turning (the heading passes ±180° every 20 s); the measured pose lags it by 50 ms
    and is missing (NaN) in every tenth row, as between camera frames."""
    g = preset("diamond-4")
    geometry = db.create_geometry(g.name, g.to_json())
    n = g.motor_count
    cols = sample_columns(n)
    waypoints = [{"x_m": 2.0 * math.cos(a), "y_m": 2.0 * math.sin(a), "heading_deg": 0.0} for a in (0, 2, 4)]
    run = db.start_run(
        RunKind.EXPERIMENT,
        sample_columns=cols,
        geometry_id=geometry.id,
        meta={"waypoints": waypoints, "mode": "stop"},
    )
    rows = int(duration_s * rate_hz) + 1
    t = np.arange(rows) / rate_hz
    data = np.full((rows, len(cols)), math.nan)
    c = {name: i for i, name in enumerate(cols)}
    w = 2 * math.pi / 60.0  # one lap a minute

    def pose(tt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h = np.remainder(2 * math.pi / 20.0 * tt + math.pi, 2 * math.pi) - math.pi
        return 2.0 * np.cos(w * tt), 2.0 * np.sin(w * tt), h

    data[:, c["t_s"]] = t
    data[:, c["plan_x_m"]], data[:, c["plan_y_m"]], data[:, c["plan_heading_rad"]] = pose(t)
    mx, my, mh = pose(np.maximum(t - 0.05, 0.0))
    keep = np.arange(rows) % 10 != 9
    data[keep, c["meas_x_m"]], data[keep, c["meas_y_m"]], data[keep, c["meas_heading_rad"]] = (
        mx[keep],
        my[keep],
        mh[keep],
    )
    data[keep, c["meas_t_s"]] = t[keep] - 0.05
    data[:, c["cmd_vx_m_s"]] = 2.0 * w
    data[:, c["cmd_vy_m_s"]] = 0.0
    data[:, c["cmd_wz_rad_s"]] = 2 * math.pi / 20.0
    for i in range(n):
        data[:, c[f"duty_{i}"]] = 0.3 * np.sin(t + i)
        data[:, c[f"applied_duty_{i}"]] = np.round(0.3 * np.sin(t + i) * 32767) / 32767
    data[:, c["link_code"]] = 2.0
    data[:, c["controller_state"]] = 1.0
    data[:, c["rtt_ms"]] = 3.0
    data[:, c["telemetry_age_s"]] = 0.004
    db.append_samples(run.id, data)
    db.flush_samples()
    db.add_event("run", {"status": "started", "kind": run.kind.value}, run_id=run.id, t=run.started_at)
    db.finish_run(run.id, RunStatus.COMPLETED, {"duration_s": duration_s})
    db.add_event("run", {"status": "completed"}, run_id=run.id, t=run.started_at + duration_s)
    return db.get_run(run.id)


def protobuf_decoder(schema_name: str, fds_bytes: bytes) -> Callable[[bytes], Any]:
    """A decoder of ``schema_name`` messages from a serialized FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(fds_bytes)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
    return cls.FromString  # type: ignore[no-any-return]


def decoder(encoding: str, schema_name: str, schema_data: bytes) -> Callable[[bytes], Any]:
    if encoding == "protobuf":
        return protobuf_decoder(schema_name, schema_data)
    if encoding == "json":
        return lambda data: json.loads(data)
    raise AssertionError(f"unexpected message encoding {encoding!r}")


class LiveClient:
    """A headless Foxglove client of the live bridge (subprotocol ``foxglove.sdk.v1``): reads
    ``serverInfo`` and ``advertise``, subscribes, and yields decoded binary message frames
    (opcode 0x01, ``<IQ`` subscription id and log time ns, then the payload)."""

    def __init__(self, url: str, *, timeout_s: float = 10.0, **kw: Any) -> None:
        from websockets.sync.client import connect

        self.ws = connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None, open_timeout=timeout_s, **kw)
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}
        self._subs: dict[int, tuple[str, Callable[[bytes], Any]]] = {}

    def __enter__(self) -> LiveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.ws.close()

    def read_advertised(self, topics: int, timeout_s: float = 10.0) -> dict[str, dict[str, Any]]:
        """Read text frames until ``topics`` channels are advertised; topic → channel."""
        import time

        deadline = time.monotonic() + timeout_s
        while len(self.channels) < topics:
            msg = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(msg, str):
                j = json.loads(msg)
                if j["op"] == "serverInfo":
                    self.server_info = j
                elif j["op"] == "advertise":
                    self.channels.update({int(c["id"]): c for c in j["channels"]})
        return {c["topic"]: c for c in self.channels.values()}

    def subscribe(self, topics: set[str] | None = None) -> None:
        import base64

        subs = []
        for cid, c in self.channels.items():
            if topics is not None and c["topic"] not in topics:
                continue
            sid = len(self._subs) + 1
            data = base64.b64decode(c["schema"]) if c["encoding"] == "protobuf" else b""
            self._subs[sid] = (c["topic"], decoder(c["encoding"], c["schemaName"], data))
            subs.append({"id": sid, "channelId": cid})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def message(self, timeout_s: float = 5.0) -> tuple[str, int, Any, int]:
        """The next message frame: (topic, log time ns, decoded message, receive time ns)."""
        import struct
        import time

        while True:
            msg = self.ws.recv(timeout=timeout_s)
            if isinstance(msg, bytes) and msg[:1] == b"\x01":
                received = time.time_ns()
                sid, log_ns = struct.unpack_from("<IQ", msg, 1)
                topic, decode = self._subs[sid]
                return topic, log_ns, decode(msg[13:]), received
