"""The composition root: builds storage, hardware, service, API and the viser page.

``create_app(settings)`` returns a FastAPI app whose lifespan starts everything in order and
stops it in reverse; viser runs its own server thread beside uvicorn.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import TYPE_CHECKING

from fastapi import FastAPI, Query, Request
from fastapi.responses import HTMLResponse
from omniball.drivers.realtime import raise_nice
from omniball.planner.geometry import preset
from omniball.server.console.calibrations import Calibrations
from omniball.server.console.controls import Controls
from omniball.server.console.event_log import EventLog, LinkWatch
from omniball.server.console.events import FaultEvents, ownership_logger
from omniball.server.console.ownership import Ownership
from omniball.server.console.records import Records
from omniball.server.console.run_ledger import RunLedger
from omniball.server.console.runs import Runs
from omniball.server.console.service import ConsoleParts, ConsoleService
from omniball.server.control.hosts import ControlHost, ThreadHost
from omniball.server.control.process import ProcessHost
from omniball.server.http.calibration_routes import calibration_router
from omniball.server.http.docs import install_docs
from omniball.server.http.errors import ACCESS_ERRORS, install_error_handlers
from omniball.server.http.routes import router
from omniball.server.http.security import AccessPolicy, install, load_or_create_token
from omniball.server.http.viser_guard import check_pinned_viser, guarded_start
from omniball.server.http.ws import ws_router
from omniball.server.settings import RobotKind, Settings
from omniball.server.startup_errors import port_in_use, startup_error
from omniball.server.storage import Database, open_database
from omniball.server.storage.lock import acquire as acquire_db_lock

if TYPE_CHECKING:  # imported where they start: only when enabled (viser, the Foxglove SDK)
    from omniball.server.foxglove.live import FoxgloveBridge
    from omniball.web.page import ConsolePage

STATIC = Path(__file__).resolve().parent.parent / "web" / "static"


def _robot_line(settings: Settings) -> str:
    """What drives the robot, as ``serve`` announces it: ``serial``, ``roboclaw``, or for the
    simulated robot its controller (``sim``, ``sim (C firmware on simavr)``, ``sim (emulated
    RoboClaws)``)."""
    if settings.robot is not RobotKind.SIM:
        return settings.robot.value
    if settings.controller == "roboclaw":
        return "sim (emulated RoboClaws)"
    return "sim (C firmware on simavr)" if settings.mcu == "avr" else "sim"


def open_console(settings: Settings, db: Database, *, api_base: str) -> ConsoleService:
    """The console service on ``db``, built from its parts in the order they depend on each
    other (``start()`` it, ``close()`` it). ``api_base`` is the HTTP base URL the browser can
    reach. DatabaseInUse (a StorageError) when another process runs a console on ``db``."""
    # One console per database, before anything here writes to it or touches the robot.
    db_lock = acquire_db_lock(db.path)
    events: EventLog | None = None
    host: ControlHost | None = None
    try:
        db.sample_writer().max_buffer_bytes = settings.sample_buffer_bytes
        events = EventLog(db)
        lease = Ownership(ownership_logger(db))
        records = Records(settings, db, lease)  # stores the factory set when there is none
        ledger = RunLedger(db)
        geometry = preset(settings.geometry)
        host_cls = ProcessHost if settings.control == "process" else ThreadHost
        host = host_cls(settings, geometry, records.jog_limits(), ledger.rows, ledger.finished)
        runs = Runs(settings, db, host, ledger, lease, records, geometry)
        controls = Controls(host, db, events, lease, records, runs)
        faults = FaultEvents(host, db, events, lease.require, controls.clear_estop, lease.label)
        link_watch = LinkWatch(host.driver_status, faults.link_changed, on_fault=faults.controller_faulted)
        calibrations = Calibrations(settings, db, host, lease, runs)
    except BaseException:
        with contextlib.ExitStack() as undo:  # each runs even if one before it fails
            undo.callback(db_lock.release)
            if events is not None:
                undo.callback(events.close)
            if host is not None:
                undo.callback(host.stop)  # a process host's child runs from its construction
        raise
    parts = ConsoleParts(
        settings=settings, db=db, db_lock=db_lock, events=events, lease=lease, records=records,
        ledger=ledger, host=host, runs=runs, controls=controls, faults=faults, link_watch=link_watch,
        calibrations=calibrations,
    )  # fmt: skip
    return ConsoleService(parts, api_base=api_base)


@dataclasses.dataclass(slots=True)
class _Stack:
    """What the lifespan has started, stopped in reverse order (:meth:`shutdown`)."""

    db: Database | None = None
    service: ConsoleService | None = None
    page: ConsolePage | None = None
    bridge: FoxgloveBridge | None = None

    def shutdown(self) -> None:
        _shutdown(self.page, self.service, self.db, self.bridge)


def create_app(settings: Settings, *, announce: bool = True) -> FastAPI:
    token: str | None = None
    if not settings.is_loopback:
        token, created = load_or_create_token(settings.token_path)
        if created and announce:
            print(f"access token (created, stored in {settings.token_path}): {token}", flush=True)
    policy = AccessPolicy.from_settings(settings, token)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        stack = _Stack()
        try:
            _start(app, stack, settings, policy, token, announce)
        except Exception as exc:
            stack.shutdown()
            # `omniball serve` prints it (one line, exit 2) once uvicorn has returned.
            app.state.startup_error = error = startup_error(exc, settings)
            if error is exc:
                raise
            raise error from exc
        try:
            yield
        finally:
            stack.shutdown()

    # docs_url/redoc_url None: server.http.docs serves both pages from local assets.
    app = FastAPI(
        title="omniball console API", version="0.1.0", lifespan=lifespan, docs_url=None, redoc_url=None
    )
    install(app, policy)
    install_error_handlers(app)
    install_docs(app)

    app.include_router(router, responses=ACCESS_ERRORS)
    app.include_router(ws_router)
    app.include_router(calibration_router, responses=ACCESS_ERRORS)
    app.get("/pad", response_class=HTMLResponse, include_in_schema=False)(_pad)
    return app


def _start(
    app: FastAPI, stack: _Stack, settings: Settings, policy: AccessPolicy, token: str | None, announce: bool
) -> None:
    """Start the database, the console, the page and the Foxglove bridge in order, each into
    ``stack`` once it runs; then (``announce``) print where they answer."""
    # Before the control process starts, which then raises itself to real time.
    web_scheduling = f"omniball web server (pid {os.getpid()}): {raise_nice()}"
    stack.db = db = open_database(settings.db)
    if settings.viser:
        check_pinned_viser()  # before anything starts: the page must be guardable
    host = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    stack.service = service = open_console(settings, db, api_base=f"http://{host}:{settings.http_port}")
    service.start()
    app.state.service = service
    if settings.viser:
        from omniball.web.page import ConsolePage

        stack.page = page = ConsolePage(
            service, host=settings.host, port=settings.viser_port, floor_plan=settings.floor_plan_image()
        )
        # The page's port answers only through the access policy (server/http/viser_guard.py).
        guarded_start(page.start, policy.decide)
        app.state.page = page
        if settings.viser_port and page.port != settings.viser_port:  # viser moved up
            raise port_in_use("viser_port", settings.host, settings.viser_port)
        policy.set_page_port(page.port)
    if settings.foxglove:
        from omniball.server.foxglove.live import FoxgloveBridge

        # Loopback unless --host says otherwise; handshakes through the access policy.
        stack.bridge = bridge = FoxgloveBridge(
            service, host=settings.host, port=settings.foxglove_port, policy=policy.decide
        )
        bridge.start()
        app.state.foxglove = bridge
    if announce:
        _announce(settings, host, token, service, stack, web_scheduling)


def _announce(
    settings: Settings,
    host: str,
    token: str | None,
    service: ConsoleService,
    stack: _Stack,
    web_scheduling: str,
) -> None:
    """Print where the console answers (page, API docs, the token link, Foxglove) and its robot."""
    page, bridge = stack.page, stack.bridge
    viser_url = f"http://{host}:{page.port}/" if page else "(viser disabled)"
    print(f"omniball console: {viser_url}", flush=True)
    print(f"API docs:         http://{host}:{settings.http_port}/docs", flush=True)
    if token is not None:
        link = viser_url if page else f"http://{host}:{settings.http_port}/docs"
        print(f"open with token:  {link}?token={token}", flush=True)
    if bridge is not None:
        query = f"?token={token}" if token is not None else ""
        print(f"Foxglove:         {bridge.url(host)}{query}", flush=True)
    print(f"robot:            {_robot_line(settings)} on {service.host.device}", flush=True)
    for line in (web_scheduling, *service.host.scheduling):
        print(line, flush=True)


def _pad(request: Request, lease: str = Query("", max_length=128)) -> HTMLResponse:
    """The on-screen joystick page of one page session (``?lease=``, as its jog socket);
    it reads its socket parameters from its own URL."""
    if not request.app.state.service.has_session(lease):
        return HTMLResponse("<p>unknown lease: open the console page</p>", status_code=403)
    path = STATIC / "pad.html"
    if not path.exists():
        return HTMLResponse("<p>pad page missing</p>", status_code=404)
    return HTMLResponse(path.read_text(encoding="utf-8"))


def _shutdown(page: object, service: ConsoleService | None, db: object, bridge: object = None) -> None:
    """Stop in reverse order of start; each step runs even if an earlier one fails."""
    steps = [
        getattr(bridge, "stop", None),
        getattr(page, "stop", None),
        getattr(service, "close", None),
        getattr(db, "close", None),
    ]
    for step in steps:
        if step is None:
            continue
        try:
            step()
        except Exception as exc:
            eprint(f"warning: during shutdown: {exc}")


def eprint(msg: str) -> None:
    print(msg, file=sys.stderr)
