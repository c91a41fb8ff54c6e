"""Drive geometry and mixing: body twist (vx, vy, ω) ↔ per-ball surface speed ↔ duty.

Ball i sits at ``(px, py)`` (m, body frame: x forward, y left) and its motor drives the ball's
surface along the unit direction ``d_i``. Its surface speed is ``s_i = d_i · (v + ω × p_i)``
with ``ω × p = ω · (−py, px)``. Duty = ``sign · (gain · s_i)`` plus a deadband offset, where
``gain`` is duty per m/s of surface speed (duty is in [-1, 1]).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt
from omniball.planner.errors import InvalidParameter
from omniball.planner.params import require_finite, require_positive_finite

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: A sample counts as saturated when a motor would need more than this much duty.
SATURATION_TOLERANCE = 1e-12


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
        if not isinstance(self.name, str) or not self.name:
            raise InvalidParameter("name", self.name, "must be a non-empty string")
        for f in ("px_m", "py_m", "dir_x", "dir_y"):
            require_finite(f"{self.name}.{f}", getattr(self, f))
        norm = math.hypot(self.dir_x, self.dir_y)
        if abs(norm - 1.0) > 1e-6:
            raise InvalidParameter(f"{self.name}.dir", (self.dir_x, self.dir_y), "must be a unit vector")
        require_positive_finite(f"{self.name}.gain_duty_per_m_s", self.gain_duty_per_m_s)
        if isinstance(self.sign, bool) or not isinstance(self.sign, int) or self.sign not in (1, -1):
            raise InvalidParameter(f"{self.name}.sign", self.sign, "must be 1 or -1")
        db = require_finite(f"{self.name}.deadband_duty", self.deadband_duty)
        if not 0.0 <= db < 1.0:
            raise InvalidParameter(f"{self.name}.deadband_duty", db, "must be in [0, 1)")


_BALL_FIELDS = tuple(f.name for f in fields(Ball))
_BALL_REQUIRED = ("name", "px_m", "py_m", "dir_x", "dir_y")


@dataclass(frozen=True, slots=True)
class DriveGeometry:
    """A named set of balls. The kinematic matrix maps (vx, vy, ω) to surface speeds."""

    name: str
    balls: tuple[Ball, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.balls, tuple) or not all(isinstance(b, Ball) for b in self.balls):
            raise InvalidParameter("balls", self.balls, "must be a tuple of Ball")
        if len(self.balls) < 3:
            raise InvalidParameter("balls", len(self.balls), "needs at least 3 balls")
        names = [b.name for b in self.balls]
        if len(set(names)) != len(names):
            raise InvalidParameter("balls", names, "ball names must be unique")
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
        """Parse the edge form; errors name ``geometry.balls[i].field``."""
        if not isinstance(data, Mapping):
            raise InvalidParameter("geometry", data, "must be an object")
        balls_raw = data.get("balls")
        if not isinstance(balls_raw, Sequence) or isinstance(balls_raw, str | bytes):
            raise InvalidParameter("geometry.balls", balls_raw, "must be a list")
        balls = [_ball_from_json(b, f"geometry.balls[{i}]") for i, b in enumerate(balls_raw)]
        name = data.get("name", "custom")
        if not isinstance(name, str):
            raise InvalidParameter("geometry.name", name, "must be a string")
        try:
            return DriveGeometry(name=name, balls=tuple(balls))
        except InvalidParameter as exc:
            raise InvalidParameter(f"geometry.{exc.field}", exc.value, exc.rule) from None


def _ball_from_json(raw: object, where: str) -> Ball:
    if not isinstance(raw, Mapping):
        raise InvalidParameter(where, raw, "must be an object")
    for key in raw:
        if key not in _BALL_FIELDS:
            raise InvalidParameter(f"{where}.{key}", raw[key], f"is not a ball field {list(_BALL_FIELDS)}")
    for key in _BALL_REQUIRED:
        if key not in raw:
            raise InvalidParameter(f"{where}.{key}", None, "is required")
    name = raw["name"]
    try:
        return Ball(**{str(k): v for k, v in raw.items()})
    except InvalidParameter as exc:
        # Ball names its fields "<name>.<field>"; the edge form names them by position.
        suffix = exc.field[len(name) :] if isinstance(name, str) and exc.field.startswith(name) else ""
        raise InvalidParameter(f"{where}{suffix or '.' + exc.field}", exc.value, exc.rule) from None


@dataclass(frozen=True, slots=True)
class MixResult:
    """Duty per sample and motor in [-1, 1] (shape (N, n)) and a saturation flag per sample."""

    duty: FloatArray
    saturated: BoolArray
    #: Factor (≤ 1) applied to the linear part of the duty; 1 where nothing saturated.
    scale: FloatArray


@dataclass(frozen=True, slots=True)
class MixTable:
    """Per-motor constants of :func:`mix`: duty per unit twist (n, 3), 1/(1 − deadband), deadband."""

    duty_matrix: FloatArray
    inv_headroom: FloatArray
    deadband: FloatArray
    has_deadband: bool

    @staticmethod
    def of(geometry: DriveGeometry) -> MixTable:
        """The table of ``geometry`` (cached: geometries are immutable and hashable)."""
        last, table = _LAST_MIX_TABLE[0]
        if last is geometry:  # the common case, without hashing every ball
            return table
        table = _mix_table(geometry)
        _LAST_MIX_TABLE[0] = (geometry, table)  # one tuple: threads see a matching pair
        return table


#: The last (geometry, table) pair :meth:`MixTable.of` returned.
_LAST_MIX_TABLE: list[tuple[object, MixTable]] = [(None, None)]  # type: ignore[list-item]


@functools.lru_cache(maxsize=64)
def _mix_table(geometry: DriveGeometry) -> MixTable:
    gain = np.array([b.gain_duty_per_m_s * b.sign for b in geometry.balls], dtype=np.float64)
    dead = np.array([b.deadband_duty for b in geometry.balls], dtype=np.float64)
    table = MixTable(geometry.kinematic_matrix() * gain[:, None], 1.0 / (1.0 - dead), dead, bool(dead.any()))
    for a in (table.duty_matrix, table.inv_headroom, table.deadband):
        a.setflags(write=False)
    return table


def surface_speeds(geometry: DriveGeometry, vx: FloatArray, vy: FloatArray, wz: FloatArray) -> FloatArray:
    """Surface speed (m/s) of each ball, shape (N, n), for body twists (m/s, m/s, rad/s)."""
    m = geometry.kinematic_matrix()
    x, y, w = _twist_arrays(vx, vy, wz)
    out = np.empty((x.shape[0], m.shape[0]), dtype=np.float64)
    for i, row in enumerate(m):
        out[:, i] = row[0] * x + row[1] * y + row[2] * w
    return out


def _twist_arrays(vx: object, vy: object, wz: object) -> tuple[FloatArray, FloatArray, FloatArray]:
    x, y, w = (np.asarray(a, dtype=np.float64) for a in (vx, vy, wz))
    if x.ndim == 1 and x.shape == y.shape == w.shape:
        return x, y, w
    x, y, w = np.broadcast_arrays(np.atleast_1d(x), np.atleast_1d(y), np.atleast_1d(w))
    return x, y, w


def mix(geometry: DriveGeometry, vx: FloatArray, vy: FloatArray, wz: FloatArray) -> MixResult:
    """Body twist → duty. If any motor would exceed ±1, all linear parts are scaled by the same
    factor (direction of motion kept, ArduPilot-style) and the sample is flagged saturated."""
    x, y, w = _twist_arrays(vx, vy, wz)
    n = x.shape[0]
    duty = np.empty((n, geometry.motor_count), dtype=np.float64)
    saturated = np.empty(n, dtype=np.bool_)
    scale = np.empty(n, dtype=np.float64)
    mix_into(MixTable.of(geometry), x, y, w, duty, saturated, scale)
    return MixResult(duty=duty, saturated=saturated, scale=scale)


def mix_into(
    table: MixTable,
    vx: FloatArray,
    vy: FloatArray,
    wz: FloatArray,
    duty: FloatArray,
    saturated: BoolArray,
    scale: FloatArray,
) -> None:
    """:func:`mix` writing into preallocated ``duty`` (m, n), ``saturated`` (m,) and ``scale`` (m,).

    The plan calls this block by block so the temporaries stay in cache.
    """
    if vx.shape[0] <= _SMALL:
        _mix_small(table, np.stack((vx, vy, wz)), duty, saturated, scale)
    else:
        _mix_columns(table, vx, vy, wz, duty, saturated, scale)


def mix_twist_into(
    table: MixTable, twist: FloatArray, duty: FloatArray, saturated: BoolArray, scale: FloatArray
) -> None:
    """:func:`mix_into` of body twists held as the rows (3, m) of ``twist``: vx, vy (m/s), wz (rad/s)."""
    if twist.shape[1] <= _SMALL:
        _mix_small(table, twist, duty, saturated, scale)
    else:
        _mix_columns(table, twist[0], twist[1], twist[2], duty, saturated, scale)


def _mix_columns(
    table: MixTable,
    vx: FloatArray,
    vy: FloatArray,
    wz: FloatArray,
    duty: FloatArray,
    saturated: BoolArray,
    scale: FloatArray,
) -> None:
    """:func:`mix_into` for many samples, motor by motor."""
    n_motors = table.duty_matrix.shape[0]
    lin = np.empty((n_motors, vx.shape[0]), dtype=np.float64)
    tmp = np.empty(vx.shape[0], dtype=np.float64)
    need = scale  # |duty| each sample would need, before it becomes the scale factor
    for i in range(n_motors):
        row = lin[i]
        first = True
        for coef, src in zip(table.duty_matrix[i], (vx, vy, wz), strict=True):
            if coef == 0.0:
                continue  # diamond-4 has two zero terms per motor: skip them
            if first:
                np.multiply(src, coef, out=row)
                first = False
            else:
                np.multiply(src, coef, out=tmp)
                row += tmp
        if first:
            row.fill(0.0)
        np.abs(row, out=tmp)
        if table.inv_headroom[i] != 1.0:
            tmp *= table.inv_headroom[i]
        if i == 0:
            need[:] = tmp
        else:
            np.maximum(need, tmp, out=need)
    np.greater(need, 1.0 + SATURATION_TOLERANCE, out=saturated)
    over = bool(need.max() > 1.0) if need.shape[0] else False
    if over:
        np.maximum(need, 1.0, out=need)
        np.divide(1.0, need, out=scale)
        lin *= scale
    else:
        scale.fill(1.0)
    if table.has_deadband:
        for i in range(n_motors):
            dead = table.deadband[i]
            if dead > 0.0:
                row = lin[i]
                # A motor that should turn gets the static-friction offset; one at rest none.
                moving = np.abs(row) > 1e-9
                row += np.where(moving, np.copysign(dead, row), 0.0)
                row[~moving] = 0.0
    if over or table.has_deadband:
        # Scaled or offset duty may round a hair past ±1.
        np.clip(lin, -1.0, 1.0, out=lin)
    for i in range(n_motors):
        duty[:, i] = lin[i]  # column by column: 2× faster than one transposed copy


#: Up to this many samples (a control-loop call) one matrix product beats the column loops.
_SMALL = 160


def _mix_small(
    table: MixTable, twist: FloatArray, duty: FloatArray, saturated: BoolArray, scale: FloatArray
) -> None:
    """:func:`mix_into` for a few samples (``twist`` rows vx, vy, wz): the same rules in about
    ten numpy calls, motor by row (a reduction over 4 contiguous rows is 3x faster than one
    along rows of 4)."""
    lin = table.duty_matrix @ twist
    need = np.abs(lin)
    if table.has_deadband:
        need *= table.inv_headroom[:, None]  # 1 for every motor without a deadband
    need = np.maximum.reduce(need, axis=0)
    np.greater(need, 1.0 + SATURATION_TOLERANCE, out=saturated)
    over = need.shape[0] > 0 and np.maximum.reduce(need) > 1.0
    if over:
        np.maximum(need, 1.0, out=need)
        np.divide(1.0, need, out=scale)
        lin *= scale
    else:
        scale.fill(1.0)  # and nothing to scale: |duty| <= need <= 1
    if table.has_deadband:
        dead = table.deadband[:, None]
        lin = np.where(np.abs(lin) > 1e-9, lin + np.copysign(dead, lin), 0.0)
    # Into the (samples, motors) output, clipped to ±1 when scaled or offset duty may round a
    # hair past it (np.clip's wrapper costs 3 µs more than the two calls).
    out = duty.T
    if over or table.has_deadband:
        np.maximum(lin, -1.0, out=out)
        np.minimum(out, 1.0, out=out)
    else:
        out[...] = lin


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
    # Balls on a circle, each driving tangentially (counter-clockwise).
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
    # Angles from +x (forward), counter-clockwise: the front ball straight ahead.
    "triangle-3": _ring("triangle-3", 0.22, (0.0, 120.0, 240.0), ("front", "rear-left", "rear-right")),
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
