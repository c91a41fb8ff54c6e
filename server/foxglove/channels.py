"""The console's Foxglove channels, one set for the MCAP export and the live bridge.

Frames are REP-103 (x forward, y left, z up; headings CCW about +z). ``/tf`` carries
``world → base_link`` (the measured pose) and ``world → planned`` (the plan's pose now), so the
3D panel draws the robot footprint (``/scene``, entity ``robot`` in ``base_link``) where it is
and a ghost where it should be. Foxglove's well-known schemas (protobuf, ``foxglove.*``) carry
transforms, poses and the scene; the console's own quantities are JSON with a JSON schema
whose every field name carries its unit. Log times are UNIX ns.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import foxglove
import orjson
from foxglove.channels import FrameTransformChannel, PoseInFrameChannel, SceneUpdateChannel
from foxglove.messages import FrameTransform, Pose, PoseInFrame, Quaternion, Timestamp, Vector3

WORLD = "world"
BASE_LINK = "base_link"
PLANNED = "planned"

TOPIC_TF = "/tf"
TOPIC_POSE_MEASURED = "/pose/measured"
TOPIC_POSE_PLANNED = "/pose/planned"
TOPIC_SCENE = "/scene"
TOPIC_TWIST = "/cmd/twist"
TOPIC_DUTY = "/cmd/duty"
TOPIC_TELEMETRY = "/telemetry"
TOPIC_EVENTS = "/run/events"

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_STR_OR_NULL = {"type": ["string", "null"]}

TWIST_SCHEMA: dict[str, Any] = {
    "title": "omniball.Twist2D",
    "description": "Commanded body twist (robot frame, REP-103)",
    "type": "object",
    "properties": {
        "vx_m_s": {**_NUM_OR_NULL, "description": "forward speed, m/s"},
        "vy_m_s": {**_NUM_OR_NULL, "description": "leftward speed, m/s"},
        "wz_rad_s": {**_NUM_OR_NULL, "description": "yaw rate, rad/s, CCW positive"},
        "wz_deg_s": {**_NUM_OR_NULL, "description": "yaw rate, deg/s, CCW positive"},
    },
    "required": ["vx_m_s", "vy_m_s", "wz_rad_s", "wz_deg_s"],
}
DUTY_SCHEMA: dict[str, Any] = {
    "title": "omniball.Duty",
    "description": "Commanded motor duty, one per ball in the drive geometry's order",
    "type": "object",
    "properties": {
        "duty_frac": {
            "type": "array",
            "items": _NUM_OR_NULL,
            "description": "fraction of full scale, [-1, 1]",
        },
    },
    "required": ["duty_frac"],
}
TELEMETRY_SCHEMA: dict[str, Any] = {
    "title": "omniball.Telemetry",
    "description": "What the controller reported and how the link is",
    "type": "object",
    "properties": {
        "applied_duty_frac": {
            "type": "array",
            "items": _NUM_OR_NULL,
            "description": "duty the controller applied, fraction of full scale [-1, 1]; null: unknown",
        },
        "link": {"type": "string", "description": "disconnected | connecting | connected | stale"},
        "controller": {**_STR_OR_NULL, "description": "DISARMED | ARMED | FAULT | ESTOP; null: unknown"},
        "rtt_ms": {**_NUM_OR_NULL, "description": "link round-trip time (median), ms"},
        "telemetry_age_s": {**_NUM_OR_NULL, "description": "age of the newest telemetry frame, s"},
    },
    "required": ["applied_duty_frac", "link", "controller", "rtt_ms"],
}
EVENT_SCHEMA: dict[str, Any] = {
    "title": "omniball.RunEvent",
    "description": "One entry of the console's event log",
    "type": "object",
    "properties": {
        "kind": {
            "type": "string",
            "description": "estop | estop_clear | fault | link_up | link_down | ownership | run",
        },
        "run_id": {"type": ["integer", "null"], "description": "the run it belongs to, if any"},
        "t_unix_s": {**_NUM, "description": "when it happened, UNIX s"},
        "detail": {"type": "object", "description": "kind-specific fields (units in their names)"},
    },
    "required": ["kind", "run_id", "t_unix_s", "detail"],
}

#: Topic → JSON schema of the console's own channels.
JSON_CHANNELS: Mapping[str, dict[str, Any]] = {
    TOPIC_TWIST: TWIST_SCHEMA,
    TOPIC_DUTY: DUTY_SCHEMA,
    TOPIC_TELEMETRY: TELEMETRY_SCHEMA,
    TOPIC_EVENTS: EVENT_SCHEMA,
}


@dataclass(frozen=True, slots=True)
class PoseXY:
    """A world-frame pose: x, y (m), heading (rad, CCW from +x)."""

    x_m: float
    y_m: float
    heading_rad: float


def heading_quaternion(heading_rad: float) -> Quaternion:
    """The rotation by ``heading_rad`` about +z."""
    half = 0.5 * heading_rad
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def timestamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def pose_of(p: PoseXY, z_m: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=p.x_m, y=p.y_m, z=z_m), orientation=heading_quaternion(p.heading_rad))


class RunChannels:
    """The channels of one sink set (``context``: an MCAP writer's or the live server's)."""

    def __init__(self, context: foxglove.Context) -> None:
        #: The last heading logged per frame: each new one is unwrapped against it, so the
        #: quaternions of one frame are continuous (no sign flip at ±180°).
        self._heading: dict[str, float] = {}
        self.tf = FrameTransformChannel(TOPIC_TF, context=context)
        self.measured = PoseInFrameChannel(TOPIC_POSE_MEASURED, context=context)
        self.planned = PoseInFrameChannel(TOPIC_POSE_PLANNED, context=context)
        self.scene = SceneUpdateChannel(TOPIC_SCENE, context=context)
        self.twist, self.duty, self.telemetry, self.events = (
            foxglove.Channel(topic, schema=schema, context=context) for topic, schema in JSON_CHANNELS.items()
        )

    def log_pose(self, ns: int, frame: str, pose: PoseXY) -> None:
        """``world → frame`` on ``/tf`` and the pose on ``/pose/measured`` or ``/pose/planned``."""
        last = self._heading.get(frame)
        h = pose.heading_rad
        if last is not None:
            h = last + math.remainder(h - last, math.tau)
        self._heading[frame] = h
        pose = PoseXY(pose.x_m, pose.y_m, h)
        ts = timestamp(ns)
        tf = FrameTransform(
            timestamp=ts,
            parent_frame_id=WORLD,
            child_frame_id=frame,
            translation=Vector3(x=pose.x_m, y=pose.y_m, z=0.0),
            rotation=heading_quaternion(pose.heading_rad),
        )
        self.tf.log(tf, log_time=ns)
        target = self.measured if frame == BASE_LINK else self.planned
        target.log(PoseInFrame(timestamp=ts, frame_id=WORLD, pose=pose_of(pose)), log_time=ns)

    def log_command(
        self, ns: int, vx_m_s: float, vy_m_s: float, wz_rad_s: float, duty: Sequence[float]
    ) -> None:
        """``/cmd/twist`` and ``/cmd/duty``; a non-finite value is null (orjson writes NaN as null)."""
        twist = {"vx_m_s": vx_m_s, "vy_m_s": vy_m_s, "wz_rad_s": wz_rad_s, "wz_deg_s": math.degrees(wz_rad_s)}
        self.twist.log(_json(twist), log_time=ns)
        self.duty.log(_json({"duty_frac": list(duty)}), log_time=ns)

    def log_telemetry(self, ns: int, message: Mapping[str, Any]) -> None:
        self.telemetry.log(_json(message), log_time=ns)

    def log_event(
        self, ns: int, kind: str, run_id: int | None, t_unix_s: float, detail: Mapping[str, Any]
    ) -> None:
        msg = {"kind": kind, "run_id": run_id, "t_unix_s": t_unix_s, "detail": dict(detail)}
        self.events.log(_json(msg), log_time=ns)

    def close(self) -> None:
        """Close every channel (unadvertised from live clients) and forget the JSON ones."""
        typed = (self.tf, self.measured, self.planned, self.scene)
        json_channels = (self.twist, self.duty, self.telemetry, self.events)
        for ch in (*typed, *json_channels):
            ch.close()
        # foxglove-sdk 0.30 keeps every foxglove.Channel in a module registry for good
        # (foxglove.channel._channels_by_id): about 60 kB per export without this.
        registry = getattr(foxglove.channel, "_channels_by_id", None)
        if isinstance(registry, dict):
            for ch in json_channels:
                registry.pop(ch.id(), None)


def _json(msg: Mapping[str, Any]) -> bytes:
    # orjson: several times faster than json.dumps (the export's hot path), NaN and inf as null.
    return orjson.dumps(msg, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS)
