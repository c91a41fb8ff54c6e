"""The closed-form pieces :class:`omniball.drivers.sim.plant.SimulatedRobot` integrates with:
each DOF's ramp towards its command at the true accel/decel limits, the yaw rate over a
piece, the half-angle direction of a turning piece and the midpoint chase of a turning target.
Pure functions of floats (SI units: m/s, rad/s, s), no state; and the slip noise's seeded
stream.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator

import numpy as np
from omniball.drivers.sim.truth import TruthParams

ROUND_OFF_SPEED = 1e-12
"""m/s or rad/s: a speed below this is round-off, not motion."""
BallRow = tuple[float, float, float, float, float]
EncoderRow = tuple[float, float, float]


def ball_tables(truth: TruthParams) -> tuple[tuple[BallRow, ...], tuple[EncoderRow, ...]]:
    """Per ball of ``truth``: (signed inverse gain in m/s per duty, deadband in duty, its
    pseudo-inverse column: body twist per m/s of surface speed), and its encoder row (counts
    per metre of body travel per DOF, signed)."""
    kin = truth.geometry.kinematic_matrix()
    pinv = np.linalg.pinv(kin)
    # Round-off in the pseudo-inverse (1e-17) would turn "straight ahead" into a yaw of
    # 1e-16 rad/s, and with it every piece into a coupled one.
    pinv[np.abs(pinv) < 1e-12] = 0.0
    k = truth.encoder_counts_per_m
    balls = truth.geometry.balls
    col = [(float(pinv[0, i]), float(pinv[1, i]), float(pinv[2, i])) for i in range(len(balls))]
    twist = tuple(
        (b.sign / b.gain_duty_per_m_s, b.deadband_duty, c[0], c[1], c[2])
        for b, c in zip(balls, col, strict=True)
    )
    counts = tuple(
        (b.sign * k * float(kin[i, 0]), b.sign * k * float(kin[i, 1]), b.sign * k * float(kin[i, 2]))
        for i, b in enumerate(balls)
    )
    return twist, counts


def angular_piece(w: float, pw: float, rate: float, h_reach: float, h: float) -> tuple[float, float]:
    """Yaw rate at the end of a piece of ``h`` s and its mean over the piece (exact): ramp
    from ``w`` towards ``pw`` at ``rate`` for ``h_reach`` s, then hold."""
    if rate == 0.0:
        return w, w
    if h >= h_reach:
        return pw, pw + (w - pw) * 0.5 * h_reach / h
    nw = w + math.copysign(rate * h, pw - w)
    return nw, 0.5 * (w + nw)


def bisector(c0: float, s0: float, c1: float, s1: float) -> tuple[float, float]:
    """cos and sin of the angle halfway between two angles given by theirs (less than π apart)."""
    c, s = c0 + c1, s0 + s1
    n = math.hypot(c, s)
    return c / n, s / n


def to_body(wx: float, wy: float, th: float) -> tuple[float, float]:
    """World-frame velocity (wx, wy) in the body frame at heading ``th`` (rad)."""
    c, s = math.cos(th), math.sin(th)
    return c * wx + s * wy, -s * wx + c * wy


def ramp_linear(
    vx: float, vy: float, cx: float, cy: float, accel: float, decel: float
) -> tuple[float, float, float, float]:
    """Linear DOF at (vx, vy) commanded (cx, cy): (rate, the velocity it heads for now, the
    distance to it in m/s). Straight towards the command; at ``accel`` if that makes the speed
    grow all the way, else at ``decel``, stopping first at the point of the straight path
    closest to zero when the speed would shrink and then grow again."""
    dx, dy = cx - vx, cy - vy
    rate = accel if cx * cx + cy * cy > vx * vx + vy * vy else decel
    dot = vx * dx + vy * dy
    if dot < 0.0:
        s = -dot / (dx * dx + dy * dy)
        if s < 1.0 and s * math.hypot(dx, dy) > ROUND_OFF_SPEED:
            px, py = vx + s * dx, vy + s * dy
            return decel, px, py, math.hypot(px - vx, py - vy)
    return rate, cx, cy, math.hypot(dx, dy)


def ramp_angular(w: float, c: float, accel: float, decel: float) -> tuple[float, float]:
    """Angular DOF at ``w`` commanded ``c``: (rate, the speed it heads for now). Speeding up in
    the same direction (or from rest) at ``accel``; anything else slows down at ``decel``, to
    zero first when the command has the other sign."""
    if w * (c - w) >= 0.0 and abs(c) > abs(w):
        return accel, c
    return decel, (0.0 if w * c < 0.0 else c)


def chase_midpoint(
    vx: float, vy: float, cbx: float, cby: float, cm: float, sm: float, rate: float, h: float
) -> tuple[float, float, float, float]:
    """A turning piece of ``h`` s whose chase does not reach the target: the world velocity
    (vx, vy) heads from its mid-piece value for the mid-piece target, the body command (cbx,
    cby) at the heading of cosine ``cm`` and sine ``sm``, at ``rate`` (a midpoint step, second
    order). Returns the end velocity and the piece's mean velocity (m/s)."""
    qx, qy = cm * cbx - sm * cby, sm * cbx + cm * cby
    d0 = math.hypot(qx - vx, qy - vy)
    f = min(1.0, 0.5 * rate * h / d0) if d0 > 0.0 else 0.0
    hx, hy = vx + (qx - vx) * f, vy + (qy - vy) * f
    d1 = math.hypot(qx - hx, qy - hy)
    f = rate * h / d1 if d1 > 0.0 else 0.0
    nvx, nvy = vx + (qx - hx) * f, vy + (qy - hy) * f
    return nvx, nvy, 0.5 * (vx + nvx), 0.5 * (vy + nvy)


def slip_noise(seed: int, sigma: float, phi: float, q: float) -> Iterator[tuple[float, float, float]]:
    """The slip noise (speed scale, direction turn, yaw-rate scale), one triple per update:
    first a draw of the stationary distribution (σ = ``sigma``), then the Gauss-Markov update
    ``n ← phi · n + q · z``. The standard normals z are ``random.Random(seed).gauss``'s, drawn
    as it draws them (Box-Muller, in pairs) without its call per draw: the same numbers."""
    rnd = random.Random(seed).random
    cos, sin, log, sqrt, two_pi = math.cos, math.sin, math.log, math.sqrt, 2.0 * math.pi

    def pair() -> tuple[float, float]:
        x2pi = rnd() * two_pi
        g2rad = sqrt(-2.0 * log(1.0 - rnd()))
        return cos(x2pi) * g2rad, sin(x2pi) * g2rad

    # gauss(mu, sigma) returns mu + z·sigma: 0.0 + z·1.0 (z + 0.0, the same float) for an update.
    z1, z2 = pair()
    z3, carry = pair()
    ns, nr, nw = 0.0 + z1 * sigma, 0.0 + z2 * sigma, 0.0 + z3 * sigma
    yield ns, nr, nw
    while True:  # two updates use three pairs; the last draw carries over, as gauss keeps it
        a, b = pair()
        ns, nr, nw = phi * ns + q * (carry + 0.0), phi * nr + q * (a + 0.0), phi * nw + q * (b + 0.0)
        yield ns, nr, nw
        a, b = pair()
        c, carry = pair()
        ns, nr, nw = phi * ns + q * (a + 0.0), phi * nr + q * (b + 0.0), phi * nw + q * (c + 0.0)
        yield ns, nr, nw
