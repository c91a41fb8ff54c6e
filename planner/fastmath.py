"""Vectorised sin and cos of the same angles, in plain numpy arithmetic.

numpy's float64 ``sin``/``cos`` run a scalar libm loop on CPUs without AVX-512 (about 20 ns
per element here); the sampler needs both for every sample. This computes them together with
the fdlibm/musl method: reduce to r in [−π/4, π/4] with ``x = r + k·π/2`` (π/2 split into a
33-bit head and a tail, so ``k·head`` is exact), evaluate the degree-13 sine and degree-14
cosine kernels on r, and pick and sign them by the quadrant ``k mod 4``. Error ≤ 1 ulp of 1
for |x| ≤ ``MAX_ABS``; larger angles fall back to numpy.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Above this |x| (rad) the two-part π/2 reduction loses accuracy: use numpy instead.
MAX_ABS = 1.0e5

_INV_PIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00  # first 33 bits of π/2
_PIO2_1T = 6.07710050650619224932e-11  # π/2 − _PIO2_1
_S = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


def sincos(x: FloatArray, sin_out: FloatArray, cos_out: FloatArray) -> None:
    """Write sin(x) and cos(x) (x in rad, 1-D) into ``sin_out`` and ``cos_out``."""
    n = x.shape[0]
    if n == 0:
        return
    if not float(np.max(np.abs(x))) <= MAX_ABS:
        np.sin(x, out=sin_out)
        np.cos(x, out=cos_out)
        return
    k, r, t, z = (np.empty(n) for _ in range(4))
    # x = r + k·π/2 with |r| ≤ π/4: k·_PIO2_1 is exact (33-bit head, |k| < 2^17).
    np.multiply(x, _INV_PIO2, out=k)
    np.rint(k, out=k)
    np.multiply(k, _PIO2_1, out=r)
    np.subtract(x, r, out=r)
    np.multiply(k, _PIO2_1T, out=t)
    r -= t
    np.multiply(r, r, out=z)
    # sin r = r + r·z·(S1 + z·(S2 + … + z·S6))
    s = sin_out
    np.multiply(z, _S[5], out=s)
    for coef in _S[4:0:-1]:
        s += coef
        s *= z
    s += _S[0]
    s *= z
    s *= r
    s += r
    # cos r = w + (((1 − w) − z/2) + z²·(C1 + z·(C2 + … + z·C6))), w = 1 − z/2  (musl)
    c = cos_out
    np.multiply(z, _C[5], out=c)
    for coef in _C[4::-1]:
        c += coef
        c *= z
    c *= z
    np.multiply(z, 0.5, out=t)  # z/2
    np.subtract(1.0, t, out=z)  # w (z is not needed any more)
    np.subtract(1.0, z, out=r)  # 1 − w (nor is r)
    r -= t
    c += r
    c += z
    # Quadrant q = k mod 4: (sin, cos) of x = (s, c), (c, −s), (−s, −c), (−c, s). Selected by
    # exact arithmetic with 0/1 and ±1 factors: masked copies cost 20× more here.
    np.multiply(k, 0.25, out=t)
    np.floor(t, out=t)
    t *= 4.0
    k -= t  # q
    np.multiply(k, 0.5, out=t)
    np.floor(t, out=t)  # hi = 0, 0, 1, 1
    k -= t
    k -= t  # swap = 0, 1, 0, 1
    t *= -2.0
    t += 1.0  # sign = +1, +1, −1, −1
    np.multiply(s, k, out=r)  # s·swap
    np.multiply(c, k, out=z)  # c·swap
    s -= r  # s·(1 − swap), exactly: s − s or s − 0
    c -= z
    s += z  # one of the two terms is exactly 0
    c -= r
    s *= t
    c *= t
