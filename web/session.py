"""One browser's GUI: the e-stop/status bar above the tabs and the tab panels.

A reload is a new client, so everything here is rebuilt in ``on_client_connect``. Controls
that change the robot or the shared path are "owner-only": disabled unless this client holds
the control lease. The e-stop works for everyone.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import viser
from omniball.planner.errors import PlannerError
from omniball.web.editing import EditRefused
from omniball.web.formatting import holder_text, progress_text, status_md, taken_text
from omniball.web.gui_util import set_value
from omniball.web.panel_host import Disableable, H, PageActions
from omniball.web.service import ConsoleStatus, OwnerInfo, RunSummary, ServiceError, Takeover
from omniball.web.shortcuts import OPEN_HELP_JS, help_source
from omniball.web.teleop import estop_source, run_js
from omniball.web.urls import as_seen_by

if TYPE_CHECKING:
    from omniball.web.panels_calibrate import CalibratePanel
    from omniball.web.panels_events import EventsPanel, FaultPanel
    from omniball.web.panels_jog import JogPanel
    from omniball.web.panels_params import ParamsPanel
    from omniball.web.panels_path import PathPanel
    from omniball.web.panels_run import PreviewPanel, RunPanel
    from omniball.web.panels_runs import RunsPanel
    from omniball.web.service import EventInfo, FaultInfo
    from omniball.web.shared_path import PathSnapshot, PlanResult


STATUS_MIN_INTERVAL_S = 0.5
#: Errors shown to the operator as a notification instead of propagating.
OPERATOR_ERRORS = (ServiceError, EditRefused, PlannerError)


class ClientSession:
    """The GUI handles and per-client state of one connected browser."""

    def __init__(
        self, page: PageActions, client: viser.ClientHandle, key: str, browser_host: str | None = None
    ) -> None:
        self.page = page
        #: The host name this browser reached the page by: API URLs sent to it use it.
        self.browser_host = browser_host
        self.service = page.service
        self.client = client
        self.gui = client.gui
        self.key = key
        self.is_owner = False
        #: The takeover that took control from this page (shown until it holds control again).
        self.taken: Takeover | None = None
        self._taken_lock = threading.Lock()
        self._owner_only: list[Disableable] = []
        self._last_status_md = ""
        self._status_sent = -float("inf")

    # ----- helpers for panels
    def url(self, service_url: str) -> str:
        """``service_url`` (an API URL) as this browser can reach it: on the host it used."""
        return as_seen_by(service_url, self.browser_host)

    def notify(self, title: str, body: str, *, error: bool = True) -> None:
        self.client.add_notification(
            title, body, auto_close_seconds=6.0 if error else 3.0, color="red" if error else "green"
        )

    def guard(self, action: Callable[[], object], title: str = "Refused") -> bool:
        """Run ``action``; an operator error becomes a notification. True if it succeeded."""
        try:
            action()
        except OPERATOR_ERRORS as exc:
            self.notify(title, str(exc))
            return False
        return True

    def owned(self, handle: H) -> H:
        """Register ``handle`` as owner-only and return it."""
        handle.disabled = not self.is_owner
        self._owner_only.append(handle)
        return handle

    def on_click(self, button: Any, action: Callable[[], object], title: str = "Refused") -> None:
        """Call ``action`` (guarded) when a button or button group is clicked."""
        button.on_click(lambda _ev: self.guard(action, title))

    def on_user_update(self, handle: Any, action: Callable[[], object], title: str = "Refused") -> None:
        """Call ``action`` (guarded) when the user changes ``handle``, not when the page sets it."""

        def cb(ev: viser.GuiEvent[Any]) -> None:
            if ev.client is not None:
                self.guard(action, title)

        handle.on_update(cb)

    # ----- build
    def build(self, snap: PathSnapshot, plan: PlanResult) -> None:
        from omniball.web.panels_calibrate import CalibratePanel
        from omniball.web.panels_events import EventsPanel, FaultPanel
        from omniball.web.panels_jog import JogPanel
        from omniball.web.panels_params import ParamsPanel
        from omniball.web.panels_path import PathPanel
        from omniball.web.panels_run import PreviewPanel, RunPanel
        from omniball.web.panels_runs import RunsPanel

        self.is_owner = self.service.is_owner(self.key)
        gui = self.gui
        with self.client.atomic():
            self.estop = gui.add_button(
                "E-STOP",
                color="red",
                icon=viser.Icon.HAND_STOP,
                hint="Stop the robot now (anyone; also the space bar)",
            )
            self.on_click(self.estop, lambda: self.service.estop(self.key), "E-stop failed")
            # The button scrolls with the panel; the pinned overlay (static/estop.js, injected
            # below) and the space bar stop the robot from anywhere.
            self.estop_key = gui.add_command(
                "E-STOP", description="Stop the robot now", hotkey="space", icon=viser.Icon.HAND_STOP
            )
            self.estop_key.on_trigger(self._estop_hotkey)
            self.clear_estop = self.owned(gui.add_button("Clear e-stop", color="gray", visible=False))
            self.on_click(self.clear_estop, lambda: self.service.clear_estop(self.key))
            self.take = gui.add_button(
                "Take control", color="blue", icon=viser.Icon.STEERING_WHEEL, visible=not self.is_owner
            )
            self.on_click(self.take, self._take)
            self.release = gui.add_button("Release control", color="gray", visible=self.is_owner)
            self.on_click(self.release, self._release)
            self.help = gui.add_button(
                "Keyboard shortcuts (?)", color="gray", icon=viser.Icon.KEYBOARD, hint="Jog, E-STOP, camera"
            )
            self.help.on_click(lambda _ev: run_js(self.client, OPEN_HELP_JS))
            self.status = gui.add_markdown("_connecting…_")
            self.progress = gui.add_progress_bar(0.0, visible=False)
            self.fault: FaultPanel = FaultPanel(self)
            tabs = gui.add_tab_group()
            with tabs.add_tab("Path", viser.Icon.ROUTE):
                self.path: PathPanel = PathPanel(self)
                # The same preview as on the Run tab, so the plan can be judged while editing.
                with gui.add_folder("Profile preview", expand_by_default=False) as folder:
                    self.path_preview: PreviewPanel = PreviewPanel(self, folder)
            with tabs.add_tab("Run", viser.Icon.PLAYER_PLAY):
                self.run: RunPanel = RunPanel(self)
                with gui.add_folder("Profile preview") as folder:
                    self.preview: PreviewPanel = PreviewPanel(self, folder)
            with tabs.add_tab("Jog", viser.Icon.DEVICE_GAMEPAD):
                self.jog: JogPanel = JogPanel(self)
            with tabs.add_tab("Runs", viser.Icon.HISTORY):
                self.runs: RunsPanel = RunsPanel(self)
            with tabs.add_tab("Params", viser.Icon.ADJUSTMENTS):
                self.params: ParamsPanel = ParamsPanel(self)
            with tabs.add_tab("Calibrate", viser.Icon.TARGET):
                self.calibrate: CalibratePanel = CalibratePanel(self)
            with tabs.add_tab("Events", viser.Icon.LIST_DETAILS):
                self.events: EventsPanel = EventsPanel(self)
        run_js(self.client, estop_source(self.url(self.service.api_base_url())))
        run_js(self.client, help_source())
        self.apply_ownership()
        self.show_path(snap)
        self.show_plan(plan)
        self.guard(self._show_stored_runs, "Runs unavailable")
        now = time.time()
        self.show_fault(self.page.safety.fault, now)
        self.show_events(self.page.safety.events, now)

    def _show_stored_runs(self) -> None:
        runs = list(self.service.list_runs())
        finished = [r for r in runs if r.kind != "jog" and r.status != "running"]
        self.show_runs(runs, finished[0] if finished else None)

    def _estop_hotkey(self, _ev: viser.CommandEvent) -> None:
        self.guard(lambda: self.service.estop(self.key), "E-stop failed")

    # ----- control lease
    def _take(self) -> None:
        """Take control; when another client holds it, ask first (a modal)."""
        holder = self.service.owner()
        if holder is None or self.service.is_owner(self.key):
            self._take_now()
        else:
            self._confirm_takeover(holder)

    def _take_now(self) -> None:
        self.service.take_control(self.key)
        self.page_ownership_changed()

    def _confirm_takeover(self, holder: OwnerInfo) -> None:
        with self.gui.add_modal("Take control?") as modal:
            self.gui.add_markdown(f"{holder_text(holder)}. Take over?")
            yes = self.gui.add_button("Take over", color="red", icon=viser.Icon.STEERING_WHEEL)
            no = self.gui.add_button("Cancel", color="gray")

        def take_over() -> None:
            modal.close()
            now = self.service.owner()
            # Someone else took control while the dialog was open: ask again about them.
            if now is not None and now != holder and not self.service.is_owner(self.key):
                self._confirm_takeover(now)
            else:
                self._take_now()

        self.on_click(yes, take_over, "Take control failed")
        no.on_click(lambda _ev: modal.close())

    def _release(self) -> None:
        self.service.release_control(self.key)
        self.page_ownership_changed()

    def page_ownership_changed(self) -> None:
        self.page.ownership_changed()

    def apply_ownership(self) -> None:
        """Enable owner-only controls if this client holds the lease, else disable them."""
        try:
            owner = self.service.is_owner(self.key)
        except ServiceError:
            owner = False
        self.is_owner = owner
        self._notice_takeover(owner)
        with self.client.atomic():
            for h in self._owner_only:
                h.disabled = not owner
            self.take.visible = not owner
            self.release.visible = owner
            self.jog.set_enabled(owner)

    def _notice_takeover(self, owner: bool) -> None:
        """Tell this page once who took control from it and when."""
        if owner:
            self.taken = None
            return
        try:
            taken = self.service.taken_from(self.key)
        except ServiceError:
            return
        with self._taken_lock:  # the page thread and callbacks both get here
            new = taken is not None and taken != self.taken
            if taken is not None:
                self.taken = taken
        if new and taken is not None:
            self.client.add_notification(
                "Control taken", f"{taken_text(taken)}.", auto_close_seconds=None, color="yellow"
            )

    # ----- page → session updates
    def show_status(self, status: ConsoleStatus) -> None:
        text = status_md(status, self.is_owner, self.taken)
        now = time.monotonic()
        # RTT and frame counters change on every call; 2 Hz is plenty for reading them.
        if text != self._last_status_md and now - self._status_sent >= STATUS_MIN_INTERVAL_S:
            self._last_status_md, self._status_sent = text, now
            self.status.content = text
        self.clear_estop.visible = status.estopped
        wps = self.page.path.snapshot().waypoints
        offset = None
        if wps and status.pose is not None:
            offset = math.hypot(status.pose.x_m - wps[0].x_m, status.pose.y_m - wps[0].y_m)
        self.run.show_start_offset(offset if status.run is None else None)
        run = status.run
        if run is not None and run.kind == "jog":
            self.progress.visible = False
            self.run.show_progress(None, f"Jogging (session #{run.run_id}), {run.elapsed_s:.1f} s")
        elif run is not None:
            value, caption = progress_text(run.elapsed_s, run.planned_s)
            self.progress.visible = True
            set_value(self.progress, value)
            self.run.show_progress(value, f"Run #{run.run_id}: {caption}")
        else:
            self.progress.visible = False
            self.run.show_progress(None, None)

    def show_path(self, snap: PathSnapshot) -> None:
        self.path.show(snap)
        self.run.show_mode(snap)

    def show_plan(self, result: PlanResult) -> None:
        self.preview.show(result)
        self.path_preview.show(result)
        self.run.show_plan(result)

    def show_runs(self, runs: list[RunSummary], latest: RunSummary | None) -> None:
        self.runs.show(runs)
        if latest is not None:
            self.run.show_metrics(latest)

    def show_params(self) -> None:
        self.params.refresh()
        self.jog.refresh_limits()

    def show_calibration(self, job: dict[str, Any] | None) -> None:
        self.calibrate.show(job)

    def tick_replay(self, dt_s: float) -> None:
        self.runs.tick(dt_s)

    def show_fault(self, info: FaultInfo | None, now_s: float) -> None:
        self.fault.show(info, now_s)

    def show_events(self, events: Sequence[EventInfo], now_s: float) -> None:
        self.events.show(events, now_s)
