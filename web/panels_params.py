"""The Params tab: edit the active limits (m/s, m/s², deg/s, deg/s²) and save them as a new
version, activate an older version, version history with provenance, diff of two versions,
and the drive-geometry preset."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import viser
from omniball.planner.params import MotionParams
from omniball.web.editing import EditRefused
from omniball.web.formatting import param_history_md, params_diff_md
from omniball.web.gui_util import set_value
from omniball.web.service import ParamSetInfo

if TYPE_CHECKING:
    from omniball.web.panel_host import PanelHost

NONE = "–"
#: (label, edge field) of the six number inputs.
FIELDS = (
    ("linear max speed (m/s)", "linear.max_speed_m_s"),
    ("linear accel (m/s²)", "linear.accel_m_s2"),
    ("linear decel (m/s²)", "linear.decel_m_s2"),
    ("angular max speed (°/s)", "angular.max_speed_deg_s"),
    ("angular accel (°/s²)", "angular.accel_deg_s2"),
    ("angular decel (°/s²)", "angular.decel_deg_s2"),
)


def params_from_inputs(values: dict[str, float]) -> MotionParams:
    """MotionParams from the edge-unit inputs; raises InvalidParameter naming the field."""
    return MotionParams.from_json(
        {
            "linear": {k.split(".")[1]: v for k, v in values.items() if k.startswith("linear.")},
            "angular": {k.split(".")[1]: v for k, v in values.items() if k.startswith("angular.")},
        }
    )


def activate_label(chosen: ParamSetInfo | None) -> str:
    """The Activate button's label, from the version picked in "Version" (never a placeholder)."""
    if chosen is None:
        return "Activate: pick a version above"
    return f"Activate #{chosen.param_set_id} “{chosen.name}”" + (" (active now)" if chosen.active else "")


def _label(p: ParamSetInfo) -> str:
    return f"#{p.param_set_id} {p.name}" + (" (active)" if p.active else "")


class ParamsPanel:
    def __init__(self, session: PanelHost) -> None:
        self.s = session
        gui = session.gui
        self._sets: dict[str, ParamSetInfo] = {}
        self.active = gui.add_markdown("")
        self.inputs: dict[str, viser.GuiNumberHandle[float]] = {}
        for label, field in FIELDS:
            step = 0.001 if field.startswith("linear.") else 0.01  # shows 1.143 m/s, 43.82 °/s²
            self.inputs[field] = session.owned(gui.add_number(label, 1.0, step=step))
        self.name = session.owned(gui.add_text("Version name", ""))
        self.activate_new = session.owned(gui.add_checkbox("Activate after saving", True))
        self.save = session.owned(gui.add_button("Save as new version", icon=viser.Icon.DEVICE_FLOPPY))
        session.on_click(self.save, self._save, "Parameters refused")
        with gui.add_folder("History and diff"):
            self.history = gui.add_markdown("")
            self.version_a = gui.add_dropdown("Version", (NONE,))
            self.version_b = gui.add_dropdown("Compare with", (NONE,))
            for h in (self.version_a, self.version_b):
                session.on_user_update(h, self._diff)
            self.diff = gui.add_markdown("")
            self.activate = session.owned(gui.add_button(activate_label(None)))
            session.on_click(self.activate, self._activate, "Activate refused")
        with gui.add_folder("Drive geometry"):
            presets = tuple(session.service.geometry_presets()) or (NONE,)
            current = session.service.geometry().name
            self.geometry = gui.add_dropdown(
                "Geometry", presets, initial_value=current if current in presets else presets[0]
            )
            self.apply_geometry = session.owned(gui.add_button("Apply geometry"))
            session.on_click(self.apply_geometry, self._set_geometry, "Geometry refused")
        self.refresh()

    def _save(self) -> None:
        values = {field: float(h.value) for field, h in self.inputs.items()}
        params = params_from_inputs(values)
        name = self.name.value.strip() or f"{self.s.service.active_params().name}-edit"
        info = self.s.service.save_params(params, name, self.s.key)
        if self.activate_new.value and not info.active:
            self.s.service.activate_params(info.param_set_id, self.s.key)
        state = "saved and active" if self.activate_new.value else "saved (not active)"
        self.s.notify("Parameters", f"version #{info.param_set_id} “{info.name}” {state}", error=False)
        self.s.page.params_changed()

    def _activate(self) -> None:
        chosen = self._sets.get(self.version_a.value)
        if chosen is None:
            raise EditRefused("pick a version first")
        self.s.service.activate_params(chosen.param_set_id, self.s.key)
        self.s.page.params_changed()

    def _set_geometry(self) -> None:
        self.s.service.set_geometry(self.geometry.value, self.s.key)
        self.s.page.geometry_changed()

    def _diff(self) -> None:
        a, b = self._sets.get(self.version_a.value), self._sets.get(self.version_b.value)
        self.activate.label = activate_label(a)
        self.diff.content = params_diff_md(a, b) if a and b else "_pick two versions to compare_"

    def refresh(self) -> None:
        """Reload the active set, the history and the geometry name from the service."""
        try:
            active = self.s.service.active_params()
            sets = list(self.s.service.list_param_sets())
            geometry = self.s.service.geometry().name
        except Exception as exc:  # shown in the tab; editing stays possible after a refresh
            self.active.content = f"_parameters unavailable: {exc}_"
            return
        lin, ang = active.params.linear, active.params.angular
        values = {
            "linear.max_speed_m_s": lin.max_speed,
            "linear.accel_m_s2": lin.accel,
            "linear.decel_m_s2": lin.decel,
            "angular.max_speed_deg_s": math.degrees(ang.max_speed),
            "angular.accel_deg_s2": math.degrees(ang.accel),
            "angular.decel_deg_s2": math.degrees(ang.decel),
        }
        for field, h in self.inputs.items():
            set_value(h, round(values[field], 4))
        self.active.content = (
            f"**Active:** #{active.param_set_id} “{active.name}” — {active.provenance}"
        )
        self.history.content = param_history_md(sets)
        self._sets = {_label(p): p for p in sets}
        options = (NONE, *self._sets)
        self.version_a.options = options
        self.version_b.options = options
        self.activate.label = activate_label(self._sets.get(self.version_a.value))
        if geometry in self.geometry.options:
            set_value(self.geometry, geometry)

