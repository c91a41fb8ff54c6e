"""``planner.geometry.mix`` of one twist per tick, without allocating its arrays each time."""

from __future__ import annotations

import numpy as np
from omniball.planner.geometry import DriveGeometry, MixTable, mix_into
from omniball.planner.state import Twist2D


class TwistMixer:
    """The duty (one per motor, in [-1, 1]) of a body twist on ``geometry``, exactly as
    ``mix`` gives it, through buffers kept with the geometry. Not thread-safe."""

    def __init__(self, geometry: DriveGeometry) -> None:
        self._table = MixTable.of(geometry)
        self._vx, self._vy, self._wz = np.zeros(1), np.zeros(1), np.zeros(1)
        self._duty = np.zeros((1, geometry.motor_count))
        self._saturated = np.zeros(1, dtype=np.bool_)
        self._scale = np.zeros(1)

    def duty(self, c: Twist2D) -> tuple[float, ...]:
        self._vx[0], self._vy[0], self._wz[0] = c.vx_m_s, c.vy_m_s, c.wz_rad_s
        mix_into(self._table, self._vx, self._vy, self._wz, self._duty, self._saturated, self._scale)
        return tuple(self._duty[0].tolist())
