"""What :class:`~align_ctrl.estimator.TangencyEstimator` accumulates from its samples.

:class:`SufficientStatistics`: ``Λ = Σ h hᵀ``, ``η = Σ h y``, ``Σ |y|²`` with optional
forgetting (so the estimate follows the *current* misalignment in closed loop).
:class:`TiltTracker`: the gripper's own tilt Δn from the low-passed z_G, and the tilt activity
that decides whether K may be learnt. Torques and n in {V}; ``z_gripper_base`` in the base.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def regressors(theta: float, dn1: float, dn2: float, harmonics: int, turn: bool) -> list[float]:
    """Basis at θ: h = (1, cos 2hθ, sin 2hθ; h = 1..H), then h × Δn1, h × Δn2, and with the
    turn harmonic (``turn``) cos θ, sin θ last."""
    c2, s2 = math.cos(2.0 * theta), math.sin(2.0 * theta)
    h = [1.0]
    c, s = c2, s2
    for _ in range(harmonics):
        h += (c, s)
        c, s = c * c2 - s * s2, s * c2 + c * s2
    row = [*h, *[dn1 * v for v in h], *[dn2 * v for v in h]]
    return [*row, math.cos(theta), math.sin(theta)] if turn else row


def slope_change(z, ref) -> tuple[float, float]:
    """Change of n = (z_x/z_z, z_y/z_z) (eq. 2) from axis ``ref`` to axis ``z``, same frame."""
    return float(z[0] / z[2] - ref[0] / ref[2]), float(z[1] / z[2] - ref[1] / ref[2])


class SufficientStatistics:
    """Λ, η and Σ|y|², the sample count, time and θ coverage; rows are folded in by one matrix
    product every ``batch`` samples (or on :meth:`flush`), decaying with the forgetting."""

    batch = 32

    def __init__(self, n_basis: int, n_base: int, forgetting_time_s: float) -> None:
        self.n_basis, self.n_base, self.forgetting_time_s = n_basis, n_base, forgetting_time_s
        self.reset()

    def reset(self) -> None:
        b = self.n_basis
        self.gram = np.zeros((b, b))  # Λ
        self.moments = np.zeros((b, 2))  # η
        self.sum_squares = 0.0  # Σ |y|², folded in
        self.weight = 0.0  # samples folded in (fractional with forgetting)
        self.count = 0
        self.t = math.nan  # the last sample's time
        self.t_first: float | None = None  # the first sample's time: messages count from it
        self.theta_min, self.theta_max = math.inf, -math.inf
        self._rows = np.zeros((self.batch, b))
        self._values = np.zeros((self.batch, 2))
        self._pending, self._sum_squares_pending, self._t_flush = 0, 0.0, math.nan

    @property
    def turns(self) -> float:
        """The rotation the samples span, turns."""
        return (self.theta_max - self.theta_min) / (2 * math.pi) if self.count else 0.0

    def add(self, h: list[float], tx: float, ty: float, theta: float, t: float) -> float:
        """Add one sample's regressors and torque; the previous sample's time."""
        if self.t_first is None:
            self.t_first = t
        row = self._pending
        self._rows[row] = h
        self._values[row] = (tx, ty)
        self._pending = row + 1
        if self._pending == self.batch:
            self.flush()
        self._sum_squares_pending += tx * tx + ty * ty
        self.count += 1
        t_prev, self.t = self.t, t
        self.theta_min, self.theta_max = min(self.theta_min, theta), max(self.theta_max, theta)
        return t_prev

    def flush(self) -> None:
        """Fold the buffered rows into the statistics (one matrix product)."""
        k = self._pending
        if k:
            tau = self.forgetting_time_s
            if math.isfinite(tau) and math.isfinite(self._t_flush):
                decay = math.exp(-(self.t - self._t_flush) / tau)
                self.gram *= decay
                self.moments *= decay
                self.sum_squares *= decay
                self.weight *= decay
            H, Y = self._rows[:k], self._values[:k]
            self.gram += H.T @ H
            self.moments += H.T @ Y
            self.sum_squares += self._sum_squares_pending
            self.weight += k
            self._pending, self._sum_squares_pending, self._t_flush = 0, 0.0, self.t

    def reanchor(self, d1: float, d2: float) -> None:
        """Express the statistics in Δn' = Δn − d: h' = M h, so Λ' = M Λ Mᵀ and η' = M η."""
        i = b = self.n_base
        M = np.eye(self.n_basis)
        M[i : i + b, 0:b] -= d1 * np.eye(b)
        M[i + b : i + 2 * b, 0:b] -= d2 * np.eye(b)
        self.gram = M @ self.gram @ M.T
        self.moments = M @ self.moments


class TiltTracker:
    """The gripper's tilt from z_G: the low-passed axis, Δn since the reference axis, and the
    tilt activity since the origin. Float arithmetic: a NumPy call per 3-vector costs more
    than the rest of a sample."""

    def __init__(self, R_base_sensor: NDArray, tilt_filter_s: float, forgetting_time_s: float):
        self.R_base_sensor = R_base_sensor
        self._rows = R_base_sensor.T.tolist()  # sensor ← base, for the float arithmetic
        self.tilt_filter_s, self.forgetting_time_s = tilt_filter_s, forgetting_time_s
        self.reset()

    def reset(self) -> None:
        self.ref_base: NDArray | None = None  # reference axis, base frame
        self._ref_sensor: tuple[float, float, float] | None = None
        self._filtered: tuple[float, float, float] | None = None  # low-passed z_G, base
        self._filtered_sensor: tuple[float, float, float] | None = None
        self._origin_sensor: tuple[float, float, float] | None = None
        self.dn = (0.0, 0.0)  # Δn of the last accepted sample
        self._square_sum, self._samples = 0.0, 0
        self._moments = (0.0, 0.0, 0.0)  # forgetting means of a1, a2, |a|²

    def change(self, z, t: float, t_prev: float) -> tuple[float, float]:
        """Low-pass the axis ``z`` (base frame, or None: no tilt) at time ``t``; its Δn."""
        if z is None:
            return 0.0, 0.0
        z0, z1, z2 = z
        if self._ref_sensor is None:
            self.ref_base = np.array((z0, z1, z2), dtype=float)
            self._ref_sensor = tuple((self.R_base_sensor.T @ self.ref_base).tolist())
            self._origin_sensor = self._ref_sensor
            f0, f1, f2 = self.ref_base.tolist()
        else:  # first-order low-pass with the sample spacing as the step
            step = min(max(t - t_prev, 0.0) / self.tilt_filter_s, 1.0)
            f0, f1, f2 = self._filtered
            f0, f1, f2 = f0 + step * (z0 - f0), f1 + step * (z1 - f1), f2 + step * (z2 - f2)
        self._filtered = (f0, f1, f2)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._rows
        self._filtered_sensor = (
            r00 * f0 + r01 * f1 + r02 * f2,
            r10 * f0 + r11 * f1 + r12 * f2,
            r20 * f0 + r21 * f1 + r22 * f2,
        )
        return slope_change(self._filtered_sensor, self._ref_sensor)

    def accept(self, dn: tuple[float, float], count: bool, t_prev: float, t: float) -> None:
        """The sample of Δn ``dn`` went in; with ``count`` its tilt from the origin counts as
        tilt activity (with the statistics' forgetting)."""
        self.dn = dn
        if not count:
            return
        a1, a2 = slope_change(self._filtered_sensor, self._origin_sensor)
        square = a1 * a1 + a2 * a2
        self._square_sum += square
        self._samples += 1
        tau = self.forgetting_time_s
        if math.isfinite(tau) and math.isfinite(t_prev):
            w = min(max(t - t_prev, 0.0) / tau, 1.0)
        else:
            w = 1.0 / max(self._samples, 1)
        m1, m2, mm = self._moments
        self._moments = (m1 + w * (a1 - m1), m2 + w * (a2 - m2), mm + w * (square - mm))

    def rms(self) -> float:
        """RMS tilt from the origin over the counted samples, rad."""
        return math.sqrt(self._square_sum / max(self._samples, 1))

    def distance(self) -> float:
        """RMS distance of the current tilt from the counted tilts (spread² + |a_now − mean|²)."""
        m1, m2, mm = self._moments
        if self._origin_sensor is not None:  # set with the first filtered tilt
            a1, a2 = slope_change(self._filtered_sensor, self._origin_sensor)
        else:
            a1, a2 = m1, m2
        return math.sqrt(max(mm - 2.0 * (a1 * m1 + a2 * m2) + a1 * a1 + a2 * a2, 0.0))

    def restart_origin(self) -> None:
        """Count tilt activity from the current axis on (forget the activity so far)."""
        if self._ref_sensor is not None:
            self._origin_sensor = self._filtered_sensor
            self._square_sum, self._samples = 0.0, 0
            self._moments = (0.0, 0.0, 0.0)

    def reanchor(self) -> tuple[float, float] | None:
        """Move the reference to the current filtered axis; the Δn it moved by, or None."""
        if self._ref_sensor is None:
            return None
        d1, d2 = self.dn
        if d1 == 0.0 and d2 == 0.0:
            return None
        self.ref_base = np.array(self._filtered)
        self._ref_sensor = tuple((self.R_base_sensor.T @ self.ref_base).tolist())
        self.dn = (0.0, 0.0)
        return d1, d2

    def valve_axis_base(self, n0: NDArray) -> NDArray[np.float64] | None:
        """z_V = b z_G − n1 x_V − n2 y_V at the reference (eq. 2), base frame; None without z_G."""
        if self.ref_base is None:
            return None
        x_v, y_v = self.R_base_sensor[:, 0], self.R_base_sensor[:, 1]
        b = math.sqrt(1.0 + float(n0 @ n0))
        z_v = b * self.ref_base - n0[0] * x_v - n0[1] * y_v
        return z_v / np.linalg.norm(z_v)
