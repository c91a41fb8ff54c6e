"""The simulated "true robot": duty → ball surface speed → body twist → pose, plus encoders.

Model (the paper's, §V, with the truth's values instead of the planner's):

1. Duty → surface speed per ball: ``|duty|`` clipped at ``duty_saturation``; nothing moves
   below the ball's deadband, above it ``s = sign · sgn(duty) · (|duty| − deadband) / gain``
   (the exact inverse of ``omniball.planner.geometry.mix`` with the true gain, sign and deadband).
2. Commanded body twist = least-squares twist of those speeds (pseudo-inverse of the true
   kinematic matrix), capped at the true max speeds (|v| and |ω|).
3. The velocity follows the command at the true rate limits of the planner's two DOFs, per
   DOF ``accel`` while the speed grows and ``decel`` while it shrinks. Linear: the velocity
   vector in the world frame, since the limit stands for the traction the ground gives (§IV,
   "a single resultant force vector"): spinning while translating needs none, a curve at
   constant wheel speeds does. A command beyond zero brakes to the point of the straight path
   closest to zero first (angular: to zero), then speeds up.
4. Ground slip (``slip_sigma``): Gauss-Markov noise, updated every 10 ms, scales the speed,
   turns the direction of travel and scales the yaw rate of the body's motion.
5. Position integrates the world velocity, heading the yaw rate (without turning this is
   ``omniball.planner.state.propagate``). Encoders count ball surface travel of the pre-slip twist.

Integration is event-driven, so that pure Python runs many hundred times faster than real
time: ``step`` only adds up time; the work is done when the duty changes or something is
observed. Without turning, each DOF's speed is linear in time until it reaches its target,
then constant, and a piece of any length is exact. Turning while translating, the target
velocity turns with the heading and pieces are cut so that the error, about ``|c|·ω²·h³/12``
(``|c|·ω·(ω + a/(|c| + 0.5 m/s))·h³/12`` while still catching up), stays below
``LOCAL_ERROR_TOL_M``: 0.6 ms at full speed and yaw rate, 10 ms at most; meanwhile the chase
heads straight for the target at accel if that makes it faster, else decel. Measured: a 3 s
spiral (0.53 m/s, 1.07 rad/s) in one ``step`` agrees with 0.1 ms observation to 0.1 µm and
with a 10 µs brute-force integration to 5 µm; the paper's three experiments agree with 1000×
finer pieces to 2 µm; a streamed spin-while-translating plan to 0.1 mm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from omniball.drivers.sim.plant_pieces import (
    ROUND_OFF_SPEED,
    angular_piece,
    ball_tables,
    bisector,
    chase_midpoint,
    ramp_angular,
    ramp_linear,
    slip_noise,
    to_body,
)
from omniball.drivers.sim.truth import TruthParams
from omniball.planner.errors import InvalidParameter
from omniball.planner.state import Pose2D, Twist2D

LOCAL_ERROR_TOL_M = 1e-10
"""Target position error per turning-and-translating piece (m); sets their length."""
NOISE_INTERVAL_S = 0.01
"""Slip noise is held constant for this long (s) between updates."""
_ZERO = ROUND_OFF_SPEED  # a commanded speed below this is round-off
_SLIVER_S = 1e-12
_V_REF = 0.5  # m/s: below it a chase's error shrinks with the commanded speed
MAX_TURNING_PIECE_S = 0.01
"""Longest piece while the robot both turns and translates (s)."""


class SimulatedRobot:
    """The true robot; implements the firmware emulator's ``Plant`` protocol.

    ``motor_count``, if given, must equal the truth geometry's (the emulator's ``--motors``).
    ``seed`` overrides ``truth.seed`` for the slip noise. Time only advances through ``step``.
    """

    steps_any_span = True
    """``step`` is exact for any ``dt_s``: the emulators hold a duty for a whole span in one call."""

    def __init__(
        self,
        truth: TruthParams,
        motor_count: int | None = None,
        *,
        seed: int | None = None,
        pose: Pose2D | None = None,
    ) -> None:
        if not isinstance(truth, TruthParams):
            raise InvalidParameter("truth", truth, "must be TruthParams")
        n = truth.geometry.motor_count
        if motor_count is not None and motor_count != n:
            raise InvalidParameter("motor_count", motor_count, f"the truth robot has {n} motors")
        self._truth = truth
        self._n = n
        self._ball_table, self._enc_rows = ball_tables(truth)
        lim = truth.limits
        self._v_max, self._a_lin, self._d_lin = lim.linear.max_speed, lim.linear.accel, lim.linear.decel
        self._w_max, self._a_ang, self._d_ang = lim.angular.max_speed, lim.angular.accel, lim.angular.decel
        self._sat = truth.duty_saturation
        self._sigma = truth.slip_sigma
        phi = math.exp(-NOISE_INTERVAL_S / truth.slip_tau_s)
        q = truth.slip_sigma * math.sqrt(1.0 - phi * phi)
        # Started in its stationary distribution, so every run is alike.
        self._noise = slip_noise(truth.seed if seed is None else seed, self._sigma, phi, q).__next__
        start = Pose2D(0.0, 0.0, 0.0) if pose is None else pose
        self._x, self._y, self._th = start.x_m, start.y_m, start.heading_rad
        self._cos_th, self._sin_th = math.cos(self._th), math.sin(self._th)  # kept with _th
        self._t = 0.0
        self._pending = 0.0
        self._vx = self._vy = self._w = 0.0  # pre-slip velocity: world frame, and yaw rate
        self._cx = self._cy = self._cw = 0.0  # commanded body twist
        self._ex = self._ey = self._ew = 0.0  # ∫ pre-slip body twist dt (encoder travel)
        self._duty_ref: object = None
        self._duty: tuple[float, ...] = (0.0,) * n
        self._ns, self._nr, self._nw = self._noise()
        self._noise_index = 1
        self._next_noise_s = NOISE_INTERVAL_S

    # --- Plant protocol -------------------------------------------------------------------
    @property
    def motor_count(self) -> int:
        return self._n

    def step(self, duty: Sequence[float], dt_s: float) -> None:
        """Hold ``duty`` (one value in [-1, 1] per motor) for ``dt_s`` seconds."""
        # Same tuple object as last time (the emulator re-sends its own): nothing to check.
        if duty is not self._duty_ref:
            self._set_duty(duty)
        if not 0.0 <= dt_s < math.inf:
            raise InvalidParameter("dt_s", dt_s, "must be >= 0 and finite")
        self._pending += dt_s

    def encoder_counts(self) -> tuple[int, ...]:
        """Cumulative counts per motor: ``sign · counts_per_m ·`` ball surface travel (m)."""
        if self._pending > 0.0:
            self._flush()
        ex, ey, ew = self._ex, self._ey, self._ew
        return tuple([round(a * ex + b * ey + c * ew) for a, b, c in self._enc_rows])

    # --- observation ----------------------------------------------------------------------
    @property
    def elapsed_s(self) -> float:
        """Simulated time since construction (s)."""
        return self._t + self._pending

    @property
    def truth(self) -> TruthParams:
        return self._truth

    def true_pose(self) -> Pose2D:
        """World pose now (m, m, rad unwrapped)."""
        if self._pending > 0.0:
            self._flush()
        return Pose2D(self._x, self._y, self._th)

    def true_twist(self) -> Twist2D:
        """Body twist now, slip included (m/s, m/s, rad/s)."""
        self._flush()
        g, nr = 1.0 + self._ns, self._nr
        vx, vy = self._vx, self._vy
        bx, by = to_body(g * vx - nr * vy, g * vy + nr * vx, self._th)
        return Twist2D(bx, by, (1.0 + self._nw) * self._w)

    def drive_twist(self) -> Twist2D:
        """Body twist before ground slip (the balls' motion, what the encoders see)."""
        self._flush()
        bx, by = to_body(self._vx, self._vy, self._th)
        return Twist2D(bx, by, self._w)

    def commanded_twist(self) -> Twist2D:
        """Twist the current duty asks for on this robot (after deadband and saturation)."""
        return Twist2D(self._cx, self._cy, self._cw)

    def reset(self, pose: Pose2D | None = None) -> None:
        """Put the robot down at ``pose`` (default the origin), at rest. Encoders keep counting
        from where they are, as real ones would; the duty in force still applies."""
        self._flush()
        start = Pose2D(0.0, 0.0, 0.0) if pose is None else pose
        self._x, self._y, self._th = start.x_m, start.y_m, start.heading_rad
        self._cos_th, self._sin_th = math.cos(self._th), math.sin(self._th)
        self._vx = self._vy = self._w = 0.0

    # --- internals ------------------------------------------------------------------------
    def _set_duty(self, duty: Sequence[float]) -> None:
        try:
            vals = tuple(map(float, duty))
        except (TypeError, ValueError):
            raise InvalidParameter("duty", duty, "must be a sequence of numbers") from None
        if vals != self._duty:
            if len(vals) != self._n:
                raise InvalidParameter("duty", duty, f"needs {self._n} values, one per motor")
            total = sum(vals)
            if total - total != 0.0:  # some value is inf or nan (or they overflow): name it
                for i, d in enumerate(vals):
                    if not math.isfinite(d) or abs(d) > 1e300:
                        raise InvalidParameter(f"duty[{i}]", d, "must be finite")
            self._command(vals)
        # Only a valid, immutable tuple may be recognised by identity next time.
        self._duty_ref = duty if type(duty) is tuple else None

    def _command(self, vals: tuple[float, ...]) -> None:
        self._flush()
        self._duty = vals
        sat = self._sat
        cx = cy = cw = 0.0
        # Lengths were checked above; strict=True would cost a third of this loop.
        for d, (k, dead, p0, p1, p2) in zip(vals, self._ball_table, strict=False):
            if d > dead:
                s = ((d if d < sat else sat) - dead) * k
            elif d < -dead:
                s = ((d if d > -sat else -sat) + dead) * k
            else:
                continue
            cx += p0 * s
            cy += p1 * s
            cw += p2 * s
        # Round-off of a twist that cancels (left and right balls equal): exactly zero.
        if -_ZERO < cx < _ZERO:
            cx = 0.0
        if -_ZERO < cy < _ZERO:
            cy = 0.0
        if -_ZERO < cw < _ZERO:
            cw = 0.0
        vm, wm = self._v_max, self._w_max
        if cx * cx + cy * cy > vm * vm:
            f = vm / math.hypot(cx, cy)
            cx *= f
            cy *= f
        self._cx, self._cy = cx, cy
        self._cw = cw if -wm <= cw <= wm else math.copysign(wm, cw)

    def _coast(self, h: float) -> None:
        """No slip, no turning, at the commanded velocity: ``h`` seconds in one exact step."""
        vx, vy = self._vx, self._vy
        self._t += h
        if vx != 0.0 or vy != 0.0:
            c, s = self._cos_th, self._sin_th
            bx, by = c * vx + s * vy, -s * vx + c * vy
            self._ex += bx * h
            self._ey += by * h
            self._x += vx * h
            self._y += vy * h

    def _flush(self) -> None:
        """Integrate the time accumulated by ``step`` (see the module docstring): piece by
        piece, each cut at the slip-noise grid, at a ramp's end and while turning and
        translating at the length that keeps its error in bound."""
        remaining = self._pending
        if remaining <= 0.0:
            return
        self._pending = 0.0
        cbx, cby = self._cx, self._cy
        if self._sigma == 0.0 and self._w == 0.0 and self._cw == 0.0:
            c, s = self._cos_th, self._sin_th
            if self._vx == c * cbx - s * cby and self._vy == s * cbx + c * cby:
                self._coast(remaining)
                return
        c_abs = math.hypot(cbx, cby)
        noisy = self._sigma > 0.0
        t = self._t
        while remaining > 0.0:
            h = remaining
            if noisy:  # cut at the next noise update (_next_noise)
                if self._next_noise_s - t <= 1e-6:
                    self._next_noise()
                due = self._next_noise_s - t
                h = due if due < h else h
            if c_abs > 0.0 and (self._w != 0.0 or self._cw != 0.0):
                h = self._turning_piece(h, remaining, c_abs)
            else:
                h = self._straight_piece(h, remaining)
            t += h
            remaining -= h
        self._t = t

    def _next_noise(self) -> None:
        """The slip noise's update due now. Updates are due on a fixed 10 ms grid (``_flush``
        cuts pieces there); one due within 1 µs is taken now rather than cutting a sliver of a
        piece (callers step on the same grid)."""
        self._ns, self._nr, self._nw = self._noise()
        self._noise_index += 1
        self._next_noise_s = self._noise_index * NOISE_INTERVAL_S

    def _angular_cut(self, h: float) -> tuple[float, float, float, float]:
        """The angular DOF's ramp: (the piece's length, at most ``h``; rate; the speed it
        heads for; how long it takes to get there). A brake to zero ends the piece: speeding
        up the other way is a new one."""
        w, cw = self._w, self._cw
        if w == cw:
            return h, 0.0, cw, math.inf
        ang, pw = ramp_angular(w, cw, self._a_ang, self._d_ang)
        h_ang = abs(pw - w) / ang
        if pw != cw and h_ang < h:
            h = h_ang
        return h, ang, pw, h_ang

    def _straight_piece(self, h: float, remaining: float) -> float:
        """One piece without turning while translating (no rotation, or no linear command):
        the linear DOF ramps straight at the command turned to the piece's end heading. Returns
        the piece's length."""
        h, ang, pw, h_ang = self._angular_cut(h) if self._w != self._cw else (h, 0.0, self._cw, math.inf)
        if remaining - h < _SLIVER_S:
            # Do not leave a sliver of round-off for a piece of its own: overshooting an
            # event by < 1 ps is far below any effect, a piece costs microseconds.
            h = remaining
        w, vx, vy, th = self._w, self._vx, self._vy, self._th
        cbx, cby = self._cx, self._cy
        cos_th, sin_th = self._cos_th, self._sin_th
        nw, mw = angular_piece(w, pw, ang, h_ang, h)
        dth = (1.0 + self._nw) * mw * h
        c1, s1 = (math.cos(th + dth), math.sin(th + dth)) if dth != 0.0 else (cos_th, sin_th)
        tx, ty = c1 * cbx - s1 * cby, s1 * cbx + c1 * cby
        nvx, nvy, mx, my = vx, vy, vx, vy
        if vx != tx or vy != ty:
            lin, px, py, dist = ramp_linear(vx, vy, tx, ty, self._a_lin, self._d_lin)
            h_lin = dist / lin
            if (px != tx or py != ty) and h_lin < h:
                # Braking to the point closest to zero, then speeding up: two pieces.
                h = h_lin
                nw, mw = angular_piece(w, pw, ang, h_ang, h)
                dth = (1.0 + self._nw) * mw * h
                c1, s1 = (math.cos(th + dth), math.sin(th + dth)) if dth != 0.0 else (cos_th, sin_th)
            if h >= h_lin:
                f = 0.5 * h_lin / h  # ramp for h_lin, then hold the target
                nvx, nvy = px, py
                mx, my = (vx + px) * f + (px + px) * (0.5 - f), (vy + py) * f + (py + py) * (0.5 - f)
            else:
                f = lin * h / dist
                nvx, nvy = vx + (px - vx) * f, vy + (py - vy) * f
                mx, my = 0.5 * (vx + nvx), 0.5 * (vy + nvy)
        self._integrate(h, mx, my, mw, dth, c1, s1, cos_th, sin_th)
        self._vx, self._vy, self._w = nvx, nvy, nw
        return h

    def _turning_piece(self, h: float, remaining: float, c_abs: float) -> float:
        """One piece while turning and translating: the target velocity turns with the
        heading, so the piece is cut to keep the chase's error in bound (module docstring).
        Returns the piece's length. (``_angular_cut`` and ``angular_piece`` written out: this
        runs once or twice a tick.)"""
        w, cw, vx, vy, th = self._w, self._cw, self._vx, self._vy, self._th
        cbx, cby = self._cx, self._cy
        cos_th, sin_th = self._cos_th, self._sin_th
        a_lin, d_lin = self._a_lin, self._d_lin
        ang = pw = h_ang = 0.0
        if w != cw:
            ang, pw = ramp_angular(w, cw, self._a_ang, self._d_ang)
            h_ang = abs(pw - w) / ang
            if pw != cw and h_ang < h:
                h = h_ang
        # The target moves at |c|·ω in velocity space: keep the chase's error (in proportion
        # to that) in bound.
        w_big = abs(w) if abs(w) > abs(cw) else abs(cw)
        k = c_abs * w_big * w_big  # chord for arc, while it keeps up with the target
        if vx != cos_th * cbx - sin_th * cby or vy != sin_th * cbx + cos_th * cby:
            k += c_abs * w_big * (a_lin if a_lin > d_lin else d_lin) / (c_abs + _V_REF)  # still chasing
        h_turn = (12.0 * LOCAL_ERROR_TOL_M / k) ** (1.0 / 3.0)
        h = h_turn if h_turn < h else h
        h = MAX_TURNING_PIECE_S if h > MAX_TURNING_PIECE_S else h
        if remaining - h < _SLIVER_S:
            h = remaining  # no sliver of round-off for a piece of its own (_straight_piece)
        if ang == 0.0:
            nw = mw = w
        elif h >= h_ang:
            nw, mw = pw, pw + (w - pw) * 0.5 * h_ang / h
        else:
            nw = w + math.copysign(ang * h, pw - w)
            mw = 0.5 * (w + nw)
        dth = (1.0 + self._nw) * mw * h
        c1, s1 = cos_th, sin_th
        if dth != 0.0:
            c1, s1 = math.cos(th + dth), math.sin(th + dth)
        # Reaching the target is judged against its end-of-piece value; a chase that does not
        # reach it heads for its mid-piece value (the mean direction, so that no velocity error
        # of O(h²) builds up per piece). No braking point: straight at the end target, at
        # accel if that is faster than now, else decel (following a target that turns at
        # constant speed is the limit of both).
        tx, ty = c1 * cbx - s1 * cby, s1 * cbx + c1 * cby
        nvx, nvy, mx, my = vx, vy, vx, vy
        mid = None  # the mid-piece direction, once computed
        if vx != tx or vy != ty:
            dist = math.hypot(tx - vx, ty - vy)
            lin = a_lin if tx * tx + ty * ty > vx * vx + vy * vy else d_lin
            h_lin = dist / lin
            if h >= h_lin:
                # Ramp for h_lin, then hold the target, which keeps turning with the heading.
                a_q = th + dth * h_lin / h
                cq, sq = math.cos(a_q), math.sin(a_q)
                rx, ry = cq * cbx - sq * cby, sq * cbx + cq * cby
                f = 0.5 * h_lin / h
                nvx, nvy = tx, ty
                mx = (vx + rx) * f + (rx + tx) * (0.5 - f)
                my = (vy + ry) * f + (ry + ty) * (0.5 - f)
            else:  # still catching up
                mid = bisector(cos_th, sin_th, c1, s1)
                nvx, nvy, mx, my = chase_midpoint(vx, vy, cbx, cby, mid[0], mid[1], lin, h)
        self._integrate(h, mx, my, mw, dth, c1, s1, cos_th, sin_th, mid)
        self._vx, self._vy, self._w = nvx, nvy, nw
        return h

    def _integrate(
        self, h: float, mx: float, my: float, mw: float, dth: float,
        c1: float, s1: float, c0: float, s0: float, mid: tuple[float, float] | None = None,
    ) -> None:  # fmt: skip
        """Add a piece of ``h`` s at the mean world velocity (mx, my) and yaw rate ``mw`` to the
        pose (slip applied) and to the encoder travel (pre-slip, body frame, at the mid-piece
        heading ``mid``, computed here if None); the heading turns by ``dth`` from the angle of
        cosine ``c0`` and sine ``s0`` to that of ``c1`` and ``s1``."""
        if mx != 0.0 or my != 0.0:
            g, nr = 1.0 + self._ns, self._nr
            self._x += (g * mx - nr * my) * h
            self._y += (g * my + nr * mx) * h
            if dth == 0.0:
                cm, sm = c0, s0
            else:
                cm, sm = bisector(c0, s0, c1, s1) if mid is None else mid
            self._ex += (cm * mx + sm * my) * h
            self._ey += (cm * my - sm * mx) * h
        self._ew += mw * h
        self._th += dth
        self._cos_th, self._sin_th = c1, s1
