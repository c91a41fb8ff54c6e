"""Drive geometry and mixing: body twist (vx, vy, ω) ↔ per-ball surface speed ↔ duty.

Ball i sits at ``(px, py)`` (m, body frame: x forward, y left) and its motor drives the ball's
surface along the unit direction ``d_i``. Its surface speed is ``s_i = d_i · (v + ω × p_i)``
with ``ω × p = ω · (−py, px)``. Duty = ``sign · (gain · s_i)`` plus a deadband offset, where
``gain`` is duty per m/s of surface speed (duty is in [-1, 1]).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from planner.errors import InvalidParameter
from planner.params import require_finite, require_positive_finite

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class Ball:
    """One driven ball: position (m), unit drive direction, gain (duty per m/s), sign, deadband."""

    name: str
    px_m: float
    py_m: float
    dir_x: float
    dir_y: float
    gain_duty_per_m_s: float = 0.625
    sign: int = 1
    deadband_duty: float = 0.0

    def __post_init__(self) -> None:
        for f in ("px_m", "py_m", "dir_x", "dir_y"):
            require_finite(f"{self.name}.{f}", getattr(self, f))
        norm = math.hypot(self.dir_x, self.dir_y)
        if abs(norm - 1.0) > 1e-6:
            raise InvalidParameter(f"{self.name}.dir", (self.dir_x, self.dir_y), "must be a unit vector")
        require_positive_finite(f"{self.name}.gain_duty_per_m_s", self.gain_duty_per_m_s)
        if self.sign not in (1, -1):
            raise InvalidParameter(f"{self.name}.sign", self.sign, "must be 1 or -1")
        db = require_finite(f"{self.name}.deadband_duty", self.deadband_duty)
        if not 0.0 <= db < 1.0:
            raise InvalidParameter(f"{self.name}.deadband_duty", db, "must be in [0, 1)")


@dataclass(frozen=True, slots=True)
class DriveGeometry:
    """A named set of balls. The kinematic matrix maps (vx, vy, ω) to surface speeds."""

    name: str
    balls: tuple[Ball, ...]

    def __post_init__(self) -> None:
        if len(self.balls) < 3:
            raise InvalidParameter("balls", len(self.balls), "needs at least 3 balls")
        if np.linalg.matrix_rank(self.kinematic_matrix()) < 3:
            raise InvalidParameter("balls", self.name, "cannot produce every body twist (rank < 3)")

    @property
    def motor_count(self) -> int:
        return len(self.balls)

    def kinematic_matrix(self) -> FloatArray:
        """(n, 3) matrix M with surface speed s = M @ (vx, vy, ω)."""
        return np.array(
            [[b.dir_x, b.dir_y, b.dir_y * b.px_m - b.dir_x * b.py_m] for b in self.balls],
            dtype=np.float64,
        )

    def to_json(self) -> dict[str, object]:
        return {
            "name": self.name,
            "balls": [
                {
                    "name": b.name,
                    "px_m": b.px_m,
                    "py_m": b.py_m,
                    "dir_x": b.dir_x,
                    "dir_y": b.dir_y,
                    "gain_duty_per_m_s": b.gain_duty_per_m_s,
                    "sign": b.sign,
                    "deadband_duty": b.deadband_duty,
                }
                for b in self.balls
            ],
        }

    @staticmethod
    def from_json(data: object) -> DriveGeometry:
        if not isinstance(data, Mapping):
            raise InvalidParameter("geometry", data, "must be an object")
        balls_raw = data.get("balls")
        if not isinstance(balls_raw, Sequence) or isinstance(balls_raw, str):
            raise InvalidParameter("geometry.balls", balls_raw, "must be a list")
        balls = []
        for i, b in enumerate(balls_raw):
            if not isinstance(b, Mapping):
                raise InvalidParameter(f"geometry.balls[{i}]", b, "must be an object")
            try:
                balls.append(Ball(**{str(k): v for k, v in b.items()}))
            except TypeError as exc:
                raise InvalidParameter(f"geometry.balls[{i}]", b, str(exc)) from None
        return DriveGeometry(name=str(data.get("name", "custom")), balls=tuple(balls))


@dataclass(frozen=True, slots=True)
class MixResult:
    """Duty per sample and motor in [-1, 1] (shape (N, n)) and a saturation flag per sample."""

    duty: FloatArray
    saturated: BoolArray
    #: Factor (≤ 1) applied to the linear part of the duty; 1 where nothing saturated.
    scale: FloatArray


def surface_speeds(geometry: DriveGeometry, vx: FloatArray, vy: FloatArray, wz: FloatArray) -> FloatArray:
    """Surface speed (m/s) of each ball, shape (N, n), for body twists (m/s, m/s, rad/s)."""
    twist = np.stack([np.asarray(vx, float), np.asarray(vy, float), np.asarray(wz, float)], axis=-1)
    return np.atleast_2d(twist) @ geometry.kinematic_matrix().T


def mix(geometry: DriveGeometry, vx: FloatArray, vy: FloatArray, wz: FloatArray) -> MixResult:
    """Body twist → duty. If any motor would exceed ±1, all linear parts are scaled by the same
    factor (direction of motion kept, ArduPilot-style) and the sample is flagged saturated."""
    s = surface_speeds(geometry, vx, vy, wz)
    gain = np.array([b.gain_duty_per_m_s * b.sign for b in geometry.balls])
    dead = np.array([b.deadband_duty for b in geometry.balls])
    lin = s * gain
    absl = np.abs(lin)
    # Column-wise maximum is much faster than max(axis=1) on a C-ordered (N, n) array.
    need = absl[:, 0] / (1.0 - dead[0])
    for i in range(1, lin.shape[1]):
        need = np.maximum(need, absl[:, i] / (1.0 - dead[i]))
    saturated = need > 1.0 + 1e-12
    scale = 1.0 / np.maximum(need, 1.0)
    lin *= scale[:, None]
    if np.any(dead > 0.0):
        duty = np.where(np.abs(lin) > 1e-9, lin + np.sign(lin) * dead, 0.0)
    else:
        duty = lin
    return MixResult(duty=np.clip(duty, -1.0, 1.0, out=duty), saturated=saturated, scale=scale)


def unmix(geometry: DriveGeometry, duty: FloatArray) -> FloatArray:
    """Duty (N, n) → least-squares body twist (N, 3) (m/s, m/s, rad/s) via the pseudo-inverse."""
    d = np.atleast_2d(np.asarray(duty, dtype=np.float64))
    gain = np.array([b.gain_duty_per_m_s * b.sign for b in geometry.balls])
    dead = np.array([b.deadband_duty for b in geometry.balls])
    lin = np.where(np.abs(d) > dead, d - np.sign(d) * dead, 0.0)
    s = lin / gain
    return forward_kinematics(geometry, s)


def forward_kinematics(geometry: DriveGeometry, surface: FloatArray) -> FloatArray:
    """Surface speeds (N, n) → least-squares body twist (N, 3) via the pseudo-inverse."""
    return np.atleast_2d(surface) @ np.linalg.pinv(geometry.kinematic_matrix()).T


def _ring(name: str, radius_m: float, angles_deg: Sequence[float], names: Sequence[str]) -> DriveGeometry:
    balls = []
    for a, n in zip(angles_deg, names, strict=True):
        r = math.radians(a)
        balls.append(Ball(n, radius_m * math.cos(r), radius_m * math.sin(r), -math.sin(r), math.cos(r)))
    return DriveGeometry(name, tuple(balls))


def _diamond(radius_m: float = 0.25) -> DriveGeometry:
    # Fig. 4: side balls drive along x (forward), front and rear along y (lateral); all add yaw.
    r = radius_m
    return DriveGeometry(
        "diamond-4",
        (
            Ball("front", r, 0.0, 0.0, 1.0),
            Ball("left", 0.0, r, -1.0, 0.0),
            Ball("rear", -r, 0.0, 0.0, -1.0),
            Ball("right", 0.0, -r, 1.0, 0.0),
        ),
    )


#: Geometry presets by name.
PRESETS: dict[str, DriveGeometry] = {
    "diamond-4": _diamond(),
    "triangle-3": _ring("triangle-3", 0.22, (90.0, 210.0, 330.0), ("front", "rear-left", "rear-right")),
    "x-4": _ring(
        "x-4", 0.25, (45.0, 135.0, 225.0, 315.0), ("front-left", "rear-left", "rear-right", "front-right")
    ),
}


def preset(name: str) -> DriveGeometry:
    """The geometry preset called ``name``; raises InvalidParameter listing the valid names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise InvalidParameter("geometry", name, f"must be one of {sorted(PRESETS)}") from None
