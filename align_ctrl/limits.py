"""The controller's limits: rows ``l ≤ C dq ≤ u`` that compute their own bounds.

Every bound includes ``dq = 0``, so the QP is always feasible.

* :class:`JointVelocityLimit`   ``max(−s v_max, (q_min − q)/T) ≤ dq ≤ min(s v_max, (q_max − q)/T)``
  (position part only for joints 2, 4, 6), each bound clipped to include 0: the box rows.
* :class:`TiltRateLimit`        ``|e_iᵀ ω| ≤ max_tilt_rate`` (``e_1`` along the demanded tilt).
* :class:`TotalTiltLimit`       ``d/dt ∠(z_G, z_G,start) ≤ max(0, (max_total_tilt − ∠)/T)``.
* :class:`TotalShiftLimit`      ``d/dt |p − p_start| ≤ max(0, (max_total_shift − |Δp|)/T)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from align_ctrl.kinematics import N_JOINTS, Gen3Kinematics
from align_ctrl.qp import LINEAR, BoxLimit, TwistLimit
from align_ctrl.tilt import TiltLaw
from align_ctrl.vec3 import MIN_AXIS_NORM

_UNBOUNDED = ((0.0, 0.0, 0.0), (-math.inf,), (math.inf,))  # a zero row, no bound


class JointVelocityLimit(BoxLimit):
    """Joint velocity bounds with the position limits folded in over a horizon T (7 rows); the
    position parts include zero, so a reading just past a limit keeps the QP feasible."""

    def __init__(self, kinematics: Gen3Kinematics, velocity_scale: float, horizon_s: float):
        self.v_max = velocity_scale * kinematics.velocity_limits  # rad/s
        self.q_min, self.q_max = kinematics.lower_limits, kinematics.upper_limits  # rad, or ±inf
        self.horizon_s = horizon_s
        columns = self.q_min.tolist(), self.q_max.tolist(), self.v_max.tolist()
        joints = zip(range(N_JOINTS), *columns, strict=True)  # (joint, q_min, q_max, v_max)
        self._position_limited = [j for j in joints if math.isfinite(j[1]) or math.isfinite(j[2])]

    def prepare(self, lower: NDArray[np.float64], upper: NDArray[np.float64]) -> None:
        lower[:] = -self.v_max
        upper[:] = self.v_max

    def fill(self, tick, lower, upper) -> None:
        q, T = tick.state.q.tolist(), self.horizon_s
        for i, q_min, q_max, v_max in self._position_limited:  # 3 joints: floats beat arrays
            upper[i] = min(v_max, max((q_max - q[i]) / T, 0.0))
            lower[i] = max(-v_max, min((q_min - q[i]) / T, 0.0))


class TiltRateLimit(TwistLimit):
    """``|e_iᵀ ω| ≤ max_tilt_rate`` (2 rows, rad/s) about the tilt law's axes: exact along the
    demanded ω_tilt, at most √2 × max_tilt_rate diagonally."""

    n_rows = 2
    names = ("tilt_rate", "tilt_rate")

    def __init__(self, max_tilt_rate_rad_s: float, law: TiltLaw) -> None:
        self.bound, self.law = float(max_tilt_rate_rad_s), law
        self._lower, self._upper = (-self.bound,) * 2, (self.bound,) * 2

    def directions(self, tick):
        e1, e2 = self.law.at(tick).e_perp
        return e1 + e2, self._lower, self._upper


class _FromStartLimit(TwistLimit):
    """``âᵀ x ≤ max(0, (maximum − amount)/T)`` along the unit ``â`` away from the start (1 row;
    inactive at the start); ``amount``: the last call's, for the controller's diagnostics."""

    n_rows = 1

    def __init__(self, start_base: NDArray[np.float64], maximum: float, horizon_s: float):
        self.start = tuple(np.asarray(start_base, dtype=float).tolist())
        self.maximum, self.horizon_s, self.amount = maximum, horizon_s, math.nan

    def row(self, a0: float, a1: float, a2: float, norm: float):
        """The row along ``(a0, a1, a2) / norm``, none while ``norm`` is about zero."""
        if norm < MIN_AXIS_NORM:
            return _UNBOUNDED
        upper = max(0.0, (self.maximum - self.amount) / self.horizon_s)
        return (a0 / norm, a1 / norm, a2 / norm), (-math.inf,), (upper,)


class TotalTiltLimit(_FromStartLimit):
    """``âᵀ ω ≤ max(0, (max_total_tilt − ∠)/T)``, ``â = z_G,start × z_G / |…|`` (rad/s; amount:
    ∠, rad)."""

    names = ("total_tilt",)

    def directions(self, tick):
        (z0, z1, z2), (s0, s1, s2) = tick.z, self.start
        a0, a1, a2 = s1 * z2 - s2 * z1, s2 * z0 - s0 * z2, s0 * z1 - s1 * z0  # z_start × z_G
        s = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        self.amount = math.atan2(s, z0 * s0 + z1 * s1 + z2 * s2)
        return self.row(a0, a1, a2, s)


class TotalShiftLimit(_FromStartLimit):
    """``êᵀ v ≤ max(0, (max_total_shift − |Δp|)/T)``, ``ê = Δp / |Δp|`` (m/s; amount: |Δp|, m)."""

    part = LINEAR
    names = ("total_shift",)

    def directions(self, tick):
        (p0, p1, p2), (s0, s1, s2) = tick.state.p_base_tool.tolist(), self.start
        d0, d1, d2 = p0 - s0, p1 - s1, p2 - s2
        self.amount = d = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        return self.row(d0, d1, d2, d)
