"""The Jog tab: on-screen joystick iframe, speed scale, jog limits; keyboard/gamepad JS."""

from __future__ import annotations

from typing import TYPE_CHECKING

from omniball.web.formatting import jog_limits_md
from omniball.web.teleop import pad_iframe_html, run_js, set_enabled_source, set_scale_source, teleop_source

if TYPE_CHECKING:
    from omniball.web.panel_host import PanelHost

DEFAULT_SCALE = 0.5


class JogPanel:
    """Per client: the pad URL and the jog socket carry this client's key."""

    def __init__(self, session: PanelHost) -> None:
        self.s = session
        gui = session.gui
        self._enabled: bool | None = None
        self.pad = gui.add_html(pad_iframe_html(session.url(session.service.pad_url(session.key))))
        self.scale = gui.add_slider("Speed scale", min=0.05, max=1.0, step=0.05, initial_value=DEFAULT_SCALE)
        self.scale.on_update(lambda _ev: self._send_scale())
        self.limits = gui.add_markdown("")
        self.note = gui.add_markdown("")
        self.refresh_limits()
        socket_url = session.url(session.service.jog_socket_url(session.key))
        run_js(session.client, teleop_source(socket_url, DEFAULT_SCALE, session.is_owner))

    def _send_scale(self) -> None:
        run_js(self.s.client, set_scale_source(float(self.scale.value)))
        self.refresh_limits()

    def refresh_limits(self) -> None:
        try:
            limits = self.s.service.jog_limits()
        except Exception as exc:  # shown in place of the limits; jogging itself is server-checked
            self.limits.content = f"_jog limits unavailable: {exc}_"
            return
        self.limits.content = jog_limits_md(limits, float(self.scale.value))

    def set_enabled(self, enabled: bool) -> None:
        """Enable keyboard/gamepad/pad streaming for the owner only (the server checks too)."""
        if enabled == self._enabled:
            return
        self._enabled = enabled
        run_js(self.s.client, set_enabled_source(enabled))
        self.note.content = (
            "" if enabled else "**Read-only:** take control to jog (keys and pad are inactive)."
        )
