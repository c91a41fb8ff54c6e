"""Value types of the Table I calibration loop: its configuration and the API body that makes
one (``config_from_json``), the progress reported after every run, and the result."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from omniball.drivers.sim.truth import TruthParams, truth_preset
from omniball.planner.calibrate_update import ProbeSettings
from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import preset
from omniball.planner.params import require_finite
from omniball.server.lab.experiments import EXPERIMENTS, ParamChange


class Stage(StrEnum):
    VALIDATING = "validating"
    PROBING = "probing"
    DONE = "done"


class Outcome(StrEnum):
    CONVERGED = "converged"
    STABLE = "stable"
    MAX_ITERATIONS = "max_iterations"
    ABORTED = "aborted"


@dataclass(frozen=True, slots=True)
class CalibrationConfig:
    """Experiments to validate with, repeats (probes default to the same), iteration limit,
    residual thresholds (m, deg), the relative limit change that counts as settled, the
    simulated robot of the virtual clock (None: runs on the console's robot) and the base
    seed, the planner geometry preset, probe settings."""

    experiments: tuple[str, ...] = ("rotate90", "line3m", "lpath")
    repeat: int = 5
    probe_repeat: int | None = None
    max_iterations: int = 5
    threshold_m: float = 0.02
    threshold_deg: float = 1.0
    param_tolerance: float = 0.02
    truth: TruthParams | None = field(default_factory=lambda: truth_preset("atom"))
    seed: int = 0
    geometry: str = "diamond-4"
    probe: ProbeSettings = field(default_factory=ProbeSettings)
    name: str | None = None

    def __post_init__(self) -> None:
        for e in self.experiments:
            if e not in EXPERIMENTS:
                raise InvalidParameter("experiments", e, f"must be among {sorted(EXPERIMENTS)}")
        if not self.experiments:
            raise InvalidParameter("experiments", (), "needs at least one experiment")
        for name, lo, hi in (("repeat", 1, 100), ("max_iterations", 1, 50), ("probe_repeat", 1, 100)):
            n = getattr(self, name)
            if name == "probe_repeat" and n is None:
                continue
            if isinstance(n, bool) or not isinstance(n, int) or not lo <= n <= hi:
                raise InvalidParameter(name, n, f"must be an integer within [{lo}, {hi}]")
        for key, top in (("threshold_m", 10.0), ("threshold_deg", 180.0), ("param_tolerance", 1.0)):
            x = getattr(self, key)
            if not (isinstance(x, int | float) and 0.0 < x <= top):
                raise InvalidParameter(key, x, f"must be within (0, {top}]")
        preset(self.geometry)
        if self.name is not None and not (isinstance(self.name, str) and self.name.strip()):
            raise InvalidParameter("name", self.name, "must be a non-empty string")

    def to_json(self) -> dict[str, Any]:
        return {
            "experiments": list(self.experiments), "repeat": self.repeat, "probe_repeat": self.probes,
            "max_iterations": self.max_iterations, "threshold_m": self.threshold_m,
            "threshold_deg": self.threshold_deg, "param_tolerance": self.param_tolerance,
            "truth": self.truth.to_json() if self.truth is not None else None, "seed": self.seed,
            "geometry": self.geometry,
            "probe": {"levels": list(self.probe.levels), "excitation": self.probe.excitation,
                      "plateau_s": self.probe.plateau_s, "rest_s": self.probe.rest_s},
        }  # fmt: skip

    @property
    def probes(self) -> int:
        return self.repeat if self.probe_repeat is None else self.probe_repeat


_BODY_KEYS = ("experiments", "repeat", "probe_repeat", "max_iterations", "threshold_cm", "threshold_deg",
              "seed", "geometry", "name")  # fmt: skip


def config_from_json(data: object, truth: TruthParams | None) -> CalibrationConfig:
    """A request body (every key optional: ``experiments`` list, ``repeat``, ``probe_repeat``,
    ``max_iterations``, ``threshold_cm``, ``threshold_deg``, ``seed``, ``geometry``, ``name``)
    → config on ``truth`` (None: the console's robot). Unknown keys and bad values raise
    InvalidParameter naming them."""
    if not isinstance(data, Mapping):
        raise InvalidParameter("body", data, "must be an object")
    for key in data:
        if key not in _BODY_KEYS:
            raise InvalidParameter(key, data[key], f"unknown field; expected {list(_BODY_KEYS)}")
    kw: dict[str, Any] = {
        k: data[k] for k in ("repeat", "probe_repeat", "max_iterations", "name") if k in data
    }
    exps = data.get("experiments", list(EXPERIMENTS))
    if not isinstance(exps, list) or not all(isinstance(e, str) for e in exps):
        raise InvalidParameter("experiments", exps, "must be a list of names")
    kw["experiments"] = tuple(exps)
    if "threshold_cm" in data:
        kw["threshold_m"] = require_finite("threshold_cm", data["threshold_cm"]) / 100.0
    if "threshold_deg" in data:
        kw["threshold_deg"] = require_finite("threshold_deg", data["threshold_deg"])
    if "geometry" in data:
        kw["geometry"] = str(data["geometry"])
    seed = data.get("seed", truth.seed if truth is not None else 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**31:
        raise InvalidParameter("seed", seed, "must be an integer within [0, 2**31)")
    return CalibrationConfig(truth=truth, seed=seed, **kw)


@dataclass(frozen=True, slots=True)
class CalibrationProgress:
    """Reported after every run: where the loop is, runs done of the most it may run, the
    newest residual (m, deg; None before the first) and the limits in use (edge JSON)."""

    session_id: int
    iteration: int
    max_iterations: int
    stage: Stage
    runs_done: int
    runs_max: int
    message: str
    residual_m: float | None
    residual_deg: float | None
    params: dict[str, Any]


@dataclass(frozen=True, slots=True)
class CalibrationResult:
    session_id: int
    outcome: Outcome
    iterations: tuple[dict[str, Any], ...]
    old_param_set_id: int
    new_param_set_id: int | None
    old_params: dict[str, Any]
    new_params: dict[str, Any] | None
    diff: tuple[ParamChange, ...]

    def to_json(self) -> dict[str, Any]:
        return {
            "session_id": self.session_id, "outcome": self.outcome.value, "iterations": list(self.iterations),
            "old_param_set_id": self.old_param_set_id, "new_param_set_id": self.new_param_set_id,
            "old_params": self.old_params, "new_params": self.new_params,
            "diff": [{"name": c.name, "old": c.old, "new": c.new, "sigma": c.sigma,
                      "change_pct": c.change_pct} for c in self.diff],
        }  # fmt: skip
