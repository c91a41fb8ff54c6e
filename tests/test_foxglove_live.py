"""The live Foxglove bridge, headless: a ``websockets`` client with subprotocol
``foxglove.sdk.v1`` gets ``serverInfo`` and ``advertise``, subscribes and decodes binary frames.

In-process (a scripted console): the handshake runs the console's access policy (Host, Origin,
token; Foxglove's web app allowed; the old subprotocol refused with 400), nothing is read while
nobody subscribes, the transform follows the pose. End to end (``omniball serve
--foxglove-port``): a jog on the real jog socket moves ``world → base_link``."""

from __future__ import annotations

import json
import math
import threading
import time
import types
from collections.abc import Iterator
from typing import Any

import pytest
from omniball.drivers.motor_driver import DriverStatus, LinkState, LinkStats
from omniball.drivers.protocol import Fault
from omniball.planner.geometry import preset
from omniball.planner.state import Pose2D, Twist2D
from omniball.server.foxglove.channels import JSON_CHANNELS
from omniball.server.foxglove.live import FoxgloveBridge
from omniball.server.http.access_policy import AccessConfig, decide
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from tests.foxglove_util import LiveClient
from tests.serverproc import ServerProc, free_port, start_server, wait_for

WELL_KNOWN = {
    "/tf": "foxglove.FrameTransform",
    "/pose/measured": "foxglove.PoseInFrame",
    "/pose/planned": "foxglove.PoseInFrame",
    "/scene": "foxglove.SceneUpdate",
}
TOPICS = len(WELL_KNOWN) + len(JSON_CHANNELS)
TOKEN = "fox-token-0123456789abcdef"


class ScriptedHost:
    """The loop snapshot and driver status the bridge reads; counts the reads."""

    def __init__(self) -> None:
        self.pose = Pose2D(0.0, 0.0, 0.0)
        self.reads = 0

    def snapshot(self) -> Any:
        self.reads += 1
        return types.SimpleNamespace(
            measured_pose=self.pose,
            planned_pose=None,
            command=Twist2D(0.1, 0.0, 0.2),
            duty=(0.1,) * 4,
            run_id=None,
        )

    def driver_status(self) -> DriverStatus:
        return DriverStatus(LinkState.CONNECTED, None, Fault.NONE, None, None, False, LinkStats())


class ScriptedConsole:
    def __init__(self) -> None:
        self.host = ScriptedHost()
        self.db = types.SimpleNamespace(list_events=lambda since, limit: [])

    def geometry(self) -> Any:
        return preset("diamond-4")

    def arena_half_size_m(self) -> float:
        return 3.0


@pytest.fixture
def bridge() -> Iterator[tuple[FoxgloveBridge, ScriptedConsole]]:
    console = ScriptedConsole()
    cfg = AccessConfig(bound_host="127.0.0.1", http_port=1)
    b = FoxgloveBridge(console, host="127.0.0.1", port=0, policy=lambda r: decide(cfg, r))  # type: ignore[arg-type]
    b.start()
    yield b, console
    b.stop()


def _status(url: str, **kw: Any) -> int:
    """The HTTP status a handshake was refused with, or 101 when it was accepted."""
    try:
        with connect(url, open_timeout=5, **kw):
            return 101
    except InvalidStatus as exc:
        return int(exc.response.status_code)


def test_handshake_runs_the_access_policy(bridge: Any) -> None:
    b, _ = bridge
    url = f"ws://127.0.0.1:{b.port}"
    sdk = {"subprotocols": ["foxglove.sdk.v1"]}
    assert _status(url, **sdk) == 101
    assert _status(url, subprotocols=["foxglove.websocket.v1"]) == 400  # as the SDK answers it
    assert _status(url) == 400
    assert _status(url, additional_headers={"Host": "evil.example"}, **sdk) == 421  # DNS rebinding
    assert _status(url, origin="https://evil.example", **sdk) == 403  # cross-site websocket
    assert _status(url, origin="null", **sdk) == 403
    assert _status(url, origin="https://app.foxglove.dev", **sdk) == 101  # Foxglove's web app


def test_off_loopback_the_token_is_needed() -> None:
    console = ScriptedConsole()
    cfg = AccessConfig(bound_host="127.0.0.1", http_port=1, token=TOKEN)
    b = FoxgloveBridge(console, host="127.0.0.1", port=0, policy=lambda r: decide(cfg, r))  # type: ignore[arg-type]
    b.start()
    try:
        url = f"ws://127.0.0.1:{b.port}"
        sdk = {"subprotocols": ["foxglove.sdk.v1"]}
        assert _status(url, **sdk) == 401
        assert _status(url + "?token=wrong-token-0123456789", **sdk) == 401
        assert _status(url + f"?token={TOKEN}", **sdk) == 101
        assert _status(url, additional_headers={"Authorization": f"Bearer {TOKEN}"}, **sdk) == 101
        assert _status(url + f"?token={TOKEN}", origin="https://app.foxglove.dev", **sdk) == 101
    finally:
        b.stop()


def test_advertise_subscribe_decode_and_follow_the_pose(bridge: Any) -> None:
    b, console = bridge
    with LiveClient(f"ws://127.0.0.1:{b.port}") as fx:
        chans = fx.read_advertised(TOPICS)
        assert fx.server_info["name"] == "omniball"
        assert {t: c["schemaName"] for t, c in chans.items() if t in WELL_KNOWN} == WELL_KNOWN
        assert {t for t, c in chans.items() if c["encoding"] == "json"} == set(JSON_CHANNELS)
        time.sleep(0.3)
        assert console.host.reads == 0  # nobody subscribed: nothing read
        fx.subscribe()
        seen: dict[str, Any] = {}
        while len(seen) < TOPICS - 2:  # no plan: nothing on /pose/planned; no events
            topic, _, msg, _ = fx.message()
            seen[topic] = msg
        assert seen["/tf"].child_frame_id == "base_link" and seen["/tf"].translation.x == 0.0
        assert seen["/cmd/twist"] == {
            "vx_m_s": 0.1,
            "vy_m_s": 0.0,
            "wz_rad_s": 0.2,
            "wz_deg_s": pytest.approx(11.459, abs=1e-3),
        }
        balls = sorted(
            (s.pose.position.x, s.pose.position.y)
            for s in next(e for e in seen["/scene"].entities if e.id == "robot").spheres
        )
        assert balls == sorted((b.px_m, b.py_m) for b in preset("diamond-4").balls)
        assert "planned_robot" in {d.id for d in seen["/scene"].deletions}  # no plan: no ghost
        console.host.pose = Pose2D(1.5, -0.5, math.pi / 2)
        moved = None
        deadline = time.monotonic() + 5
        while moved is None and time.monotonic() < deadline:
            topic, _log_ns, msg, _ = fx.message()
            if topic == "/tf" and msg.translation.x == 1.5:
                moved = msg
        assert moved is not None and moved.translation.y == -0.5
        assert moved.rotation.z == pytest.approx(math.sqrt(0.5)) and moved.rotation.w == pytest.approx(
            math.sqrt(0.5)
        )
    reads = console.host.reads
    time.sleep(0.3)
    assert console.host.reads - reads <= 1  # the client left: reading stopped


# -- end to end ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServerProc, int]]:
    port = free_port()
    srv = start_server(tmp_path_factory.mktemp("fxlive"), "--foxglove-port", str(port))
    yield srv, port
    assert srv.stop() == 0, srv.output()


def _jog(srv: ServerProc, stop: threading.Event) -> None:
    with srv.client() as c:
        r = c.post("/api/control", json={"takeover": True})
        assert r.status_code == 200, r.text
        lease = r.json().get("lease")
    url = f"ws://127.0.0.1:{srv.http_port}/api/jog" + (f"?lease={lease}" if lease else "")
    with connect(url) as ws:
        while not stop.wait(0.05):
            ws.send(json.dumps({"vx": 0.3, "vy": 0.0, "wz": 0.0}))


def test_serve_announces_the_bridge_and_a_jog_moves_base_link(served: tuple[ServerProc, int]) -> None:
    srv, port = served
    assert f"Foxglove:         ws://127.0.0.1:{port}" in srv.output()
    with LiveClient(f"ws://127.0.0.1:{port}") as fx:
        fx.read_advertised(TOPICS)
        fx.subscribe({"/tf", "/scene", "/run/events"})

        def base_link() -> tuple[float, float]:
            while True:
                topic, _, msg, _ = fx.message()
                if topic == "/tf" and msg.child_frame_id == "base_link":
                    return msg.translation.x, msg.translation.y

        x0, y0 = base_link()
        stop = threading.Event()
        jogger = threading.Thread(target=_jog, args=(srv, stop), daemon=True)
        jogger.start()
        try:
            assert wait_for(lambda: base_link()[0] > x0 + 0.1, 15.0, 0.0), "world → base_link did not move"
        finally:
            stop.set()
            jogger.join(5)
        _, y = base_link()
        assert abs(y - y0) < 0.05  # it went forward (+x), as jogged
