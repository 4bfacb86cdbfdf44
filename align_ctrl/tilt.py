"""The tilt law: the angular velocity ⊥ z_G that turns the gripper axis onto the valve axis.

``ω_tilt = clip(k_tilt γ â + k_i ∫ γ â dt, max_tilt_rate)``, γ â the rotation vector from z_G
to the valve axis z_V (:func:`tilt_rotation_vector`), the integral only inside its zone; or a
demanded tilt rate; zero without either (the tilt is held). :func:`tilt_rate` is the clipped
proportional law, also batched (the reduced loop, the torque-admittance baseline).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.vec3 import MIN_AXIS_NORM, TINY, Vec3, perp, rotation_vector


def tilt_rotation_vector(z_gripper_base: ArrayLike, z_valve_base: ArrayLike) -> NDArray[np.float64]:
    """Rotation vector (rad, base axes) that takes unit z_G onto unit z_V: γ along z_G × z_V."""
    z = tuple(np.asarray(z_gripper_base, dtype=float).tolist())
    v = tuple(np.asarray(z_valve_base, dtype=float).tolist())
    return np.array(rotation_vector(z, v))


def tilt_rate(
    rotation_error: ArrayLike, gain: ArrayLike, max_rate: ArrayLike
) -> NDArray[np.float64]:
    """The tilt law: ``ω = gain · error`` (rad/s), its norm clipped to ``max_rate``. ``error``
    (..., d), d = 2 or 3: the rotation vector to the valve axis (rad; ``gain`` 1/s) or the
    torque ⊥ z_G (N·m); ``gain`` and ``max_rate``: scalars or arrays of the leading shape."""
    single = type(rotation_error) is tuple or np.ndim(rotation_error) == 1
    if single and type(gain) is float and type(max_rate) is float:
        # One vector (the 1 kHz tick): the same law in floats, cheaper than NumPy at this size.
        values = tuple(rotation_error)
        norm = abs(gain) * math.hypot(*values)  # |gain · error|
        k = gain * max_rate / norm if norm > max_rate else gain
        return np.array([e * k for e in values])
    error = np.asarray(rotation_error, dtype=float)
    gain = np.asarray(gain, dtype=float)[..., None]
    max_rate = np.asarray(max_rate, dtype=float)[..., None]
    demand = gain * error
    norm = np.sqrt(np.sum(demand * demand, axis=-1, keepdims=True))
    return demand * np.minimum(1.0, max_rate / np.maximum(norm, TINY))


_NO_TILT = np.zeros(3)


class TiltDemand(NamedTuple):
    """The tilt law's result for one tick (base axes): ω_tilt (rad/s, ⊥ z_G), ``e_perp`` =
    (e_1, e_2) ⊥ z_G (e_1 along ω_tilt, else the tool's x; e_2 = z_G × e_1), ``error_rad`` =
    ∠(z_G, z_V) (NaN without a valve axis)."""

    omega: Vec3
    e_perp: tuple[Vec3, Vec3]
    error_rad: float


class TiltLaw:
    """The PI tilt law, evaluated once per :class:`align_ctrl.qp.Tick`; each tick first adds
    the previous tick's rotation vector to the integral, or resets it (outside the zone,
    without a valve axis, or with ``integral_gain == 0``)."""

    def __init__(
        self, gain: float, integral_gain: float, integral_zone_rad: float, max_rate: float
    ) -> None:
        self.gain, self.integral_gain = gain, integral_gain
        self.integral_zone_rad, self.max_rate = integral_zone_rad, max_rate
        # k_i ∫ γ â dt (rad/s; None: not running), when it was last added to, and the last
        # tick's rotation vector γ â (rad; None outside the zone).
        self._integral: Vec3 | None = None
        self._rotation: Vec3 | None = None
        self._t_integral, self._tick, self._demand = math.nan, None, None

    def at(self, tick) -> TiltDemand:
        """This tick's demand (computed at the first call of the tick)."""
        if tick is not self._tick:
            self._integrate(tick.t, tick.valve_axis is not None and tick.tilt_rate is None)
            self._demand = self._evaluate(tick)
            self._tick = tick
        return self._demand

    def _integrate(self, t: float, chasing_axis: bool) -> None:
        rotation = self._rotation
        if not chasing_axis or rotation is None or self.integral_gain == 0.0:
            self._integral, self._t_integral = None, t
            return
        integral = self._integral or (0.0, 0.0, 0.0)
        dt = t - self._t_integral if math.isfinite(self._t_integral) else 0.0
        dt = min(max(dt, 0.0), 0.1)  # a stalled or restarted clock adds nothing wild
        ki_dt = self.integral_gain * dt
        i0, i1, i2 = (a + ki_dt * r for a, r in zip(integral, rotation, strict=True))
        norm = math.sqrt(i0 * i0 + i1 * i1 + i2 * i2)
        if norm > self.max_rate:  # never more than the clip lets through
            i0, i1, i2 = (c * self.max_rate / norm for c in (i0, i1, i2))
        self._integral, self._t_integral = (i0, i1, i2), t

    def _evaluate(self, tick) -> TiltDemand:
        z0, z1, z2 = z = tick.z
        error = math.nan
        if tick.tilt_rate is not None:  # a demanded rate: its part ⊥ z_G, clipped
            omega = tilt_rate(perp(tick.tilt_rate.tolist(), z), 1.0, self.max_rate)
        elif tick.valve_axis is not None:
            v0, v1, v2 = tick.valve_axis.tolist()
            k = 1.0 / math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            if v0 * z0 + v1 * z1 + v2 * z2 < 0:
                k = -k  # an axis is a line: take z_G's sense
            r0, r1, r2 = rotation = rotation_vector(z, (v0 * k, v1 * k, v2 * k))
            error = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            self._rotation = rotation if error < self.integral_zone_rad else None
            integral = self._integral
            if integral is None or self._rotation is None:
                omega = tilt_rate(rotation, self.gain, self.max_rate)
            else:  # PI: k_p γ â + k_i ∫ γ â dt (its part ⊥ z_G), then the clip
                g = self.gain
                i0, i1, i2 = perp(integral, z)
                omega = tilt_rate((g * r0 + i0, g * r1 + i1, g * r2 + i2), 1.0, self.max_rate)
        else:
            omega, self._rotation = _NO_TILT, None
        w0, w1, w2 = omega_tilt = tuple(omega.tolist())
        norm = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        # e_1: along ω_tilt, else the tool's x axis
        e0, e1, e2 = (w0 / norm, w1 / norm, w2 / norm) if norm > MIN_AXIS_NORM else tick.x
        e_perp = ((e0, e1, e2), (z1 * e2 - z2 * e1, z2 * e0 - z0 * e2, z0 * e1 - z1 * e0))
        return TiltDemand(omega_tilt, e_perp, error)
