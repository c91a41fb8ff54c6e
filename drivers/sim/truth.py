"""Parameters of the simulated "true robot" (and its overhead camera) and their JSON form.

The planner plans with *assumed* limits and drive geometry (``omniball.planner.params.ATOM_GEN2`` and
``omniball.planner.geometry.preset("diamond-4")``); the simulator drives a robot whose *true* values
differ. Two presets:

* ``ideal``: the true robot equals the planner's defaults, no slip, a perfect camera. An
  open-loop plan is followed exactly (errors well below 1 mm).
* ``atom`` (the default): limits 5–10 % off, motor gains -7 to +7 % off, deadbands of
  0.3–0.4 % duty, 3 % slip noise and the paper's kind of overhead camera (30 Hz, 50 ms,
  σ 5 mm / 0.5°). Tuned so that open-loop errors on the paper's three experiments are of the
  paper's order (§VII). Measured by ``bench/sim_bench.py`` (planner ATOM_GEN2 + diamond-4,
  10 ms, stop mode, camera-measured, mean ± std over seeds 0..4):

  ========== ====================== ======================= =============================
  experiment  position error          heading error           paper §VII
  ========== ====================== ======================= =============================
  rotate 90°  2.3 ± 0.1 cm            -4.4° ± 0.6°            4° ± 1.2°
  line 3 m    13.0 ± 3.6 cm (short)   -0.3° ± 0.1°            12 cm ± 3 cm
  L 3×3 m     17.9 ± 6.2 cm           -5.4° ± 0.9°            4.5° ± 1.5°, 15 cm ± 6 cm (y)
  ========== ====================== ======================= =============================

  A deadband of "a few %" duty, as the factory might quote, is not compatible with the
  paper's 4° on the rotation: the rotation peaks at 0.2 duty, and with the planner's
  deadband of 0 every 1 % of deadband costs about 9° of the 90°.

Inside everything is SI (m, m/s, rad, rad/s, s); the JSON edge form has units in every name.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from omniball.planner.errors import InvalidParameter
from omniball.planner.geometry import Ball, DriveGeometry, preset
from omniball.planner.params import (
    ATOM_GEN2,
    DofLimits,
    MotionParams,
    require_finite,
    require_positive_finite,
)

TRUTH_PRESETS = ("atom", "ideal")
DEFAULT_TRUTH_PRESET = "atom"


@dataclass(frozen=True, slots=True)
class CameraSpec:
    """Overhead camera: frame rate (Hz), capture-to-delivery latency (s), Gaussian noise σ on
    x and y (m, each axis) and on heading (deg)."""

    rate_hz: float = 30.0
    latency_s: float = 0.05
    sigma_m: float = 0.005
    sigma_deg: float = 0.5

    def __post_init__(self) -> None:
        rate = require_positive_finite("camera.rate_hz", self.rate_hz)
        if rate > 1000.0:
            raise InvalidParameter("camera.rate_hz", rate, "must be <= 1000")
        for name, hi in (("latency_s", 10.0), ("sigma_m", 1.0), ("sigma_deg", 90.0)):
            v = require_finite(f"camera.{name}", getattr(self, name))
            if not 0.0 <= v <= hi:
                raise InvalidParameter(f"camera.{name}", v, f"must be within [0, {hi:g}]")

    def to_json(self) -> dict[str, float]:
        return {
            "rate_hz": self.rate_hz,
            "latency_s": self.latency_s,
            "sigma_m": self.sigma_m,
            "sigma_deg": self.sigma_deg,
        }

    @staticmethod
    def from_json(data: object) -> CameraSpec:
        obj = _object("truth.camera", data, ("rate_hz", "latency_s", "sigma_m", "sigma_deg"))
        return CameraSpec(**{str(k): v for k, v in obj.items()})


PERFECT_CAMERA = CameraSpec(sigma_m=0.0, sigma_deg=0.0)


@dataclass(frozen=True, slots=True)
class TruthParams:
    """The simulated robot as it really is.

    ``limits``: true per-DOF max speed, accel (speeding up), decel (slowing down), SI.
    ``geometry``: true balls (position, drive direction, gain in duty per m/s, sign, deadband).
    ``duty_saturation``: |duty| above this gives no more speed (motor driver limit), in (0, 1].
    ``slip_sigma``: stationary σ of the ground slip, a fraction of the speed (0 = none), modelled
    as Gauss-Markov noise with correlation time ``slip_tau_s`` (s) on the speed, the direction
    of travel and the yaw rate. ``encoder_counts_per_m``: counts per metre of ball surface.
    ``seed``: seeds the slip noise. ``camera``: the overhead camera watching the robot.
    """

    limits: MotionParams
    geometry: DriveGeometry
    duty_saturation: float = 1.0
    slip_sigma: float = 0.0
    slip_tau_s: float = 0.3
    encoder_counts_per_m: float = 12_000.0
    seed: int = 0
    camera: CameraSpec = field(default_factory=CameraSpec)
    name: str = "custom"

    def __post_init__(self) -> None:
        if not isinstance(self.limits, MotionParams):
            raise InvalidParameter("truth.limits", self.limits, "must be MotionParams")
        if not isinstance(self.geometry, DriveGeometry):
            raise InvalidParameter("truth.geometry", self.geometry, "must be a DriveGeometry")
        sat = require_positive_finite("truth.duty_saturation", self.duty_saturation)
        if sat > 1.0:
            raise InvalidParameter("truth.duty_saturation", sat, "must be in (0, 1]")
        sigma = require_finite("truth.slip_sigma_fraction", self.slip_sigma)
        if not 0.0 <= sigma <= 0.5:
            raise InvalidParameter("truth.slip_sigma_fraction", sigma, "must be within [0, 0.5]")
        require_positive_finite("truth.slip_tau_s", self.slip_tau_s)
        require_positive_finite("truth.encoder_counts_per_m", self.encoder_counts_per_m)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InvalidParameter("truth.seed", self.seed, "must be an int >= 0")
        if not isinstance(self.camera, CameraSpec):
            raise InvalidParameter("truth.camera", self.camera, "must be a CameraSpec")

    @property
    def motor_count(self) -> int:
        return self.geometry.motor_count

    def with_seed(self, seed: int) -> TruthParams:
        """The same robot with another noise seed."""
        return replace(self, seed=seed)

    def to_json(self) -> dict[str, Any]:
        """The edge form (``limits`` as ``MotionParams.to_json``, geometry as ``DriveGeometry``)."""
        return {
            "name": self.name,
            "limits": self.limits.to_json(),
            "geometry": self.geometry.to_json(),
            "duty_saturation": self.duty_saturation,
            "slip_sigma_fraction": self.slip_sigma,
            "slip_tau_s": self.slip_tau_s,
            "encoder_counts_per_m": self.encoder_counts_per_m,
            "seed": self.seed,
            "camera": self.camera.to_json(),
        }

    @staticmethod
    def from_json(data: object) -> TruthParams:
        """Parse the edge form. ``limits`` and ``geometry`` are required (``geometry`` may also
        be a preset name); the rest default as in the dataclass. Unknown keys are refused.
        Every error is an InvalidParameter naming the field as ``truth.<path>``."""
        keys = (
            "name", "limits", "geometry", "duty_saturation", "slip_sigma_fraction",
            "slip_tau_s", "encoder_counts_per_m", "seed", "camera",
        )  # fmt: skip
        obj = _object("truth", data, keys)
        for required in ("limits", "geometry"):
            if required not in obj:
                raise InvalidParameter(f"truth.{required}", None, "is required")
        limits = _prefixed(lambda: MotionParams.from_json(obj["limits"]), "truth.limits.")
        geo_raw = obj["geometry"]
        if isinstance(geo_raw, str):
            geometry = _prefixed(lambda: preset(geo_raw), "truth.")
        else:
            geometry = _prefixed(lambda: DriveGeometry.from_json(geo_raw), "truth.")
        name = obj.get("name", "custom")
        if not isinstance(name, str):
            raise InvalidParameter("truth.name", name, "must be a string")
        camera = CameraSpec.from_json(obj["camera"]) if "camera" in obj else CameraSpec()
        base = TruthParams(limits, geometry)
        return TruthParams(
            limits=limits,
            geometry=geometry,
            duty_saturation=_number(obj, "duty_saturation", base.duty_saturation),
            slip_sigma=_number(obj, "slip_sigma_fraction", base.slip_sigma),
            slip_tau_s=_number(obj, "slip_tau_s", base.slip_tau_s),
            encoder_counts_per_m=_number(obj, "encoder_counts_per_m", base.encoder_counts_per_m),
            seed=_seed(obj.get("seed", 0)),
            camera=camera,
            name=name,
        )


def _object(where: str, data: object, allowed: tuple[str, ...]) -> Mapping[str, Any]:
    if not isinstance(data, Mapping):
        raise InvalidParameter(where, data, "must be an object")
    for k in data:
        if k not in allowed:
            raise InvalidParameter(f"{where}.{k}", data[k], f"unknown field; expected {list(allowed)}")
    return data


def _prefixed(build: Any, prefix: str) -> Any:
    try:
        return build()
    except InvalidParameter as exc:
        raise InvalidParameter(prefix + exc.field, exc.value, exc.rule) from None


def _number(obj: Mapping[str, Any], key: str, default: float) -> float:
    if key not in obj:
        return default
    # Range rules are checked by TruthParams; here only "is it a finite number".
    return require_finite(f"truth.{key}", obj[key])


def _seed(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise InvalidParameter("truth.seed", value, "must be an int >= 0")
    return value


def _atom_geometry() -> DriveGeometry:
    # Same balls as the planner's diamond-4 (positions, directions, signs); each motor's gain is
    # off the factory 0.625 duty per m/s by -7 to +7 % (left and right within 0.2 % of each
    # other: more mismatch than that makes the robot yaw visibly on a straight line, since
    # yaw = vx · (e_left − e_right) / 4r), and each has a small static-friction deadband.
    base = preset("diamond-4")
    gains = {"front": 0.93, "left": 1.028, "rear": 1.07, "right": 1.03}
    deadbands = {"front": 0.003, "left": 0.004, "rear": 0.003, "right": 0.004}
    balls = tuple(
        Ball(
            b.name, b.px_m, b.py_m, b.dir_x, b.dir_y,
            gain_duty_per_m_s=b.gain_duty_per_m_s * gains[b.name], sign=b.sign,
            deadband_duty=deadbands[b.name],
        )
        for b in base.balls
    )  # fmt: skip
    return DriveGeometry("diamond-4 (atom truth)", balls)


def _atom_limits() -> MotionParams:
    # The paper's measured values (§VI) are what the planner assumes; the real robot on the
    # day is 5–10 % off. Only a true accel or decel *below* the planned one shows up open loop
    # (the robot cannot follow the commanded ramp); a higher one is simply not used.
    a = ATOM_GEN2
    return MotionParams(
        linear=DofLimits(
            max_speed=a.linear.max_speed * 1.05,
            accel=a.linear.accel * 0.94,
            decel=a.linear.decel * 0.92,
        ),
        angular=DofLimits(
            max_speed=a.angular.max_speed * 1.06,
            accel=a.angular.accel * 0.94,
            decel=a.angular.decel * 0.90,
        ),
    )


_IDEAL = TruthParams(
    limits=ATOM_GEN2,
    geometry=preset("diamond-4"),
    camera=PERFECT_CAMERA,
    name="ideal",
)

_ATOM = TruthParams(
    limits=_atom_limits(),
    geometry=_atom_geometry(),
    duty_saturation=0.97,
    slip_sigma=0.03,
    slip_tau_s=0.3,
    camera=CameraSpec(rate_hz=30.0, latency_s=0.05, sigma_m=0.005, sigma_deg=0.5),
    name="atom",
)


def truth_preset(name: str) -> TruthParams:
    """The truth preset ``name`` (``atom`` or ``ideal``); raises InvalidParameter otherwise."""
    if name == "ideal":
        return _IDEAL
    if name == "atom":
        return _ATOM
    raise InvalidParameter("preset", name, f"must be one of {list(TRUTH_PRESETS)}")
