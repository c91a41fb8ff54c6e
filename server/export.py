"""Run export: CSV (one column per stored quantity) and MCAP with JSON-schema channels
(``/pose/planned``, ``/pose/measured``, ``/cmd/duty``, ``/telemetry``) for Foxglove."""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any

import numpy as np
from mcap.writer import Writer
from omniball.server.storage import Database, Run, SampleTable


def run_csv(table: SampleTable) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(table.columns)
    for row in table.data:
        w.writerow(["" if not math.isfinite(v) else repr(float(v)) for v in row])
    return buf.getvalue()


_POSE_SCHEMA = {
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "x_m": {"type": "number"},
        "y_m": {"type": "number"},
        "heading_deg": {"type": "number"},
    },
}
_DUTY_SCHEMA = {"type": "object", "properties": {"duty": {"type": "array", "items": {"type": "number"}}}}
_TEL_SCHEMA = {
    "type": "object",
    "properties": {
        "applied_duty": {"type": "array", "items": {"type": "number"}},
        "link_code": {"type": "number"},
        "controller_state": {"type": "number"},
        "rtt_ms": {"type": ["number", "null"]},
    },
}


def _ts(t: float) -> dict[str, int]:
    sec = math.floor(t)
    return {"sec": int(sec), "nsec": int((t - sec) * 1e9)}


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def run_mcap(db: Database, run: Run, table: SampleTable) -> bytes:
    """MCAP bytes for ``run``. Log times are UNIX ns (run start + sample time)."""
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="", library="omniball")
    sid = {
        name: w.register_schema(name=name, encoding="jsonschema", data=json.dumps(s).encode())
        for name, s in (
            ("omniball.Pose2D", _POSE_SCHEMA),
            ("omniball.Duty", _DUTY_SCHEMA),
            ("omniball.Telemetry", _TEL_SCHEMA),
        )
    }
    ch = {
        "/pose/planned": w.register_channel("/pose/planned", "json", sid["omniball.Pose2D"]),
        "/pose/measured": w.register_channel("/pose/measured", "json", sid["omniball.Pose2D"]),
        "/cmd/duty": w.register_channel("/cmd/duty", "json", sid["omniball.Duty"]),
        "/telemetry": w.register_channel("/telemetry", "json", sid["omniball.Telemetry"]),
    }
    meta: dict[str, str] = {"run_id": str(run.id), "kind": run.kind.value, "status": run.status.value}
    if run.param_set_id is not None:
        meta["parameters"] = json.dumps(db.get_param_set(run.param_set_id).params)
    if run.geometry_id is not None:
        meta["geometry"] = json.dumps(db.get_geometry(run.geometry_id).geometry)
    meta["waypoints"] = json.dumps(run.meta.get("waypoints", []))
    meta["metrics"] = json.dumps(run.metrics)
    w.add_metadata("omniball.run", meta)
    cols = {c: i for i, c in enumerate(table.columns)}
    duty_idx = [i for c, i in cols.items() if c.startswith("duty_")]
    applied_idx = [i for c, i in cols.items() if c.startswith("applied_duty_")]
    d = table.data
    seq = 0

    def put(channel: str, t: float, msg: dict[str, Any]) -> None:
        nonlocal seq
        ns = int((run.started_at + t) * 1e9)
        w.add_message(ch[channel], log_time=ns, publish_time=ns, data=json.dumps(msg).encode(), sequence=seq)
        seq += 1

    for row in d:
        t = float(row[cols["t_s"]])
        ts = _ts(run.started_at + t)
        if math.isfinite(row[cols["plan_x_m"]]):
            put(
                "/pose/planned",
                t,
                {
                    "timestamp": ts,
                    "x_m": float(row[cols["plan_x_m"]]),
                    "y_m": float(row[cols["plan_y_m"]]),
                    "heading_deg": math.degrees(float(row[cols["plan_heading_rad"]])),
                },
            )
        if math.isfinite(row[cols["meas_x_m"]]):
            put(
                "/pose/measured",
                t,
                {
                    "timestamp": ts,
                    "x_m": float(row[cols["meas_x_m"]]),
                    "y_m": float(row[cols["meas_y_m"]]),
                    "heading_deg": math.degrees(float(row[cols["meas_heading_rad"]])),
                },
            )
        put("/cmd/duty", t, {"duty": [float(row[i]) for i in duty_idx]})
        put(
            "/telemetry",
            t,
            {
                "applied_duty": [_num(row[i]) for i in applied_idx],
                "link_code": _num(row[cols["link_code"]]),
                "controller_state": _num(row[cols["controller_state"]]),
                "rtt_ms": _num(row[cols["rtt_ms"]]),
            },
        )
    w.finish()  # type: ignore[no-untyped-call]
    return buf.getvalue()


def columns_dict(table: SampleTable) -> dict[str, Any]:
    """Column-major JSON form: ``{"columns": [...], "data": {name: [values, NaN → null]}}``."""
    out: dict[str, Any] = {}
    for i, c in enumerate(table.columns):
        col = table.data[:, i] if table.data.size else np.zeros(0)
        out[c] = [None if not math.isfinite(v) else float(v) for v in col]
    return {"columns": list(table.columns), "count": int(table.data.shape[0]), "data": out}
