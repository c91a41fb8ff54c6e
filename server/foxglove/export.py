"""A stored run as MCAP on the console's Foxglove channels (``channels.py``), at the stored sample
rate, in log-time order. Log times are UNIX ns: the run's start plus the sample time ``t_s``.

Per sample: ``world → planned`` and ``/pose/planned`` where the plan has a pose,
``world → base_link`` and ``/pose/measured`` where a pose was measured, ``/cmd/twist``,
``/cmd/duty`` and ``/telemetry``. ``/scene`` at the first sample and every ``SCENE_EVERY_S``
(a player that seeks finds one near), ``/run/events`` at each event of the run. The run's
records (parameter set, geometry, waypoints, metrics, meta) and the software versions are
MCAP metadata ``omniball.run`` and ``omniball.versions``.
"""

from __future__ import annotations

import io
import json
import math
import platform
from importlib import metadata
from typing import Any

import foxglove
import numpy as np
from foxglove.mcap import MCAPWriteOptions
from omniball.drivers.protocol import ControllerState
from omniball.server.foxglove.channels import BASE_LINK, PLANNED, PoseXY, RunChannels
from omniball.server.foxglove.scene import SceneSpec, balls_of, scene_update, waypoints_of
from omniball.server.storage import Database, Event, Run, SampleTable

#: Seconds between two ``/scene`` updates in an export.
SCENE_EVERY_S = 10.0
LINK_NAMES = ("disconnected", "connecting", "connected", "stale")


def versions() -> dict[str, str]:
    """The software that wrote the file."""

    def ver(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "unknown"

    return {
        "omniball": ver("omniball"),
        "foxglove_sdk": ver("foxglove-sdk"),
        "python": platform.python_version(),
    }


def run_metadata(db: Database, run: Run, sample_rate_hz: float | None) -> dict[str, str]:
    """``omniball.run``: every value a string (JSON for the structured ones)."""
    meta: dict[str, str] = {
        "run_id": str(run.id),
        "kind": run.kind.value,
        "status": run.status.value,
        "started_at_unix_s": repr(run.started_at),
        "ended_at_unix_s": "" if run.ended_at is None else repr(run.ended_at),
        "sample_rate_hz": "" if sample_rate_hz is None else f"{sample_rate_hz:.6g}",
        "path_id": "" if run.path_id is None else str(run.path_id),
        "path_version": "" if run.path_version is None else str(run.path_version),
        "waypoints": json.dumps(run.meta.get("waypoints", [])),
        "metrics": json.dumps(run.metrics),
        "meta": json.dumps({k: v for k, v in run.meta.items() if k != "waypoints"}),
        "parameters": "null",
        "geometry": "null",
    }
    if run.param_set_id is not None:
        meta["parameters"] = json.dumps(db.get_param_set(run.param_set_id).params)
    if run.geometry_id is not None:
        meta["geometry"] = json.dumps(db.get_geometry(run.geometry_id).geometry)
    return meta


def _controller(code: float) -> str | None:
    if not math.isfinite(code):
        return None
    try:
        return ControllerState(int(code)).name
    except ValueError:
        return None


def _link(code: float) -> str:
    return (
        LINK_NAMES[int(code)] if math.isfinite(code) and 0 <= int(code) < len(LINK_NAMES) else "disconnected"
    )


def _events(db: Database, run: Run) -> list[Event]:
    return db.list_events(run_id=run.id, limit=10000)


def run_mcap(db: Database, run: Run, table: SampleTable, *, arena_half_size_m: float) -> bytes:
    """MCAP bytes of ``run`` (zstd chunks). ``arena_half_size_m``: the arena drawn in ``/scene``."""
    buf = io.BytesIO()
    context = foxglove.Context()  # this file's own channels: nothing else logs into it
    writer = foxglove.open_mcap(buf, context=context, writer_options=MCAPWriteOptions(compression_threads=0))
    ch = RunChannels(context)
    try:
        _write(db, run, table, ch, arena_half_size_m, writer)
    finally:
        writer.close()
        ch.close()
    return buf.getvalue()


def _sample_rate_hz(t: list[float]) -> float | None:
    if len(t) < 2 or t[-1] <= t[0]:
        return None
    return (len(t) - 1) / (t[-1] - t[0])


def _write(db: Database, run: Run, table: SampleTable, ch: RunChannels, arena_m: float, writer: Any) -> None:
    cols = {c: i for i, c in enumerate(table.columns)}
    d = table.data

    def col(name: str) -> list[float]:
        return [float(v) for v in d[:, cols[name]]] if name in cols and len(d) else [math.nan] * len(d)

    t = col("t_s")
    writer.write_metadata("omniball.run", run_metadata(db, run, _sample_rate_hz(t)))
    writer.write_metadata("omniball.versions", versions())
    px, py = col("plan_x_m"), col("plan_y_m")
    ph = col("plan_heading_rad")
    mx, my = col("meas_x_m"), col("meas_y_m")
    mh = col("meas_heading_rad")
    vx, vy, wz = col("cmd_vx_m_s"), col("cmd_vy_m_s"), col("cmd_wz_rad_s")
    duty = d[:, [i for c, i in cols.items() if c.startswith("duty_")]].tolist()
    applied = d[:, [i for c, i in cols.items() if c.startswith("applied_duty_")]].tolist()
    link, ctrl, rtt, age = col("link_code"), col("controller_state"), col("rtt_ms"), col("telemetry_age_s")
    plan_xy = np.column_stack([px, py]) if len(d) else np.zeros((0, 2))
    plan_xy = plan_xy[np.isfinite(plan_xy).all(axis=1)] if len(plan_xy) else plan_xy
    geometry = db.get_geometry(run.geometry_id).geometry if run.geometry_id is not None else None
    spec = SceneSpec(balls_of(geometry), waypoints_of(run.meta.get("waypoints")), plan_xy, arena_m)
    events = _events(db, run)
    ei = 0
    t0_ns = int(run.started_at * 1e9)
    next_scene_s = -math.inf
    for i, ts in enumerate(t):
        ns = t0_ns + round(ts * 1e9)
        while ei < len(events) and int(events[ei].t * 1e9) <= ns:
            _log_event(ch, events[ei], max(int(events[ei].t * 1e9), t0_ns))
            ei += 1
        if ts >= next_scene_s:
            ch.scene.log(scene_update(ns, spec, planned=len(plan_xy) > 0), log_time=ns)
            next_scene_s = ts + SCENE_EVERY_S
        if math.isfinite(px[i]) and math.isfinite(py[i]) and math.isfinite(ph[i]):
            ch.log_pose(ns, PLANNED, PoseXY(px[i], py[i], ph[i]))
        if math.isfinite(mx[i]) and math.isfinite(my[i]) and math.isfinite(mh[i]):
            ch.log_pose(ns, BASE_LINK, PoseXY(mx[i], my[i], mh[i]))
        ch.log_command(ns, vx[i], vy[i], wz[i], duty[i])
        ch.log_telemetry(
            ns,
            {
                "applied_duty_frac": applied[i],  # NaN (not reported) is written as null
                "link": _link(link[i]),
                "controller": _controller(ctrl[i]),
                "rtt_ms": rtt[i],
                "telemetry_age_s": age[i],
            },
        )
    last_ns = t0_ns + round(t[-1] * 1e9) if t else t0_ns
    for e in events[ei:]:
        last_ns = max(last_ns, int(e.t * 1e9))
        _log_event(ch, e, last_ns)


def _log_event(ch: RunChannels, e: Event, ns: int) -> None:
    ch.log_event(ns, e.kind.value, e.run_id, e.t, e.detail)
