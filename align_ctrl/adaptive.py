"""The adaptive axis-estimation peer: Karayiannidis et al. (IEEE T-RO 2016), rotational part.

Karayiannidis, Smith, Viña, Ögren and Kragic, "An Adaptive Control Approach for Opening Doors
and Drawers under Uncertainties" (T-RO 32(1), 2016); their rotational law, in this project's
signs (the torque is the contact's on the gripper, base axes):

    ω_ref = ω_d ẑ + ω_c                                  (turn about the estimate, comply)
    ω_c   = P(ẑ) (α τ + β ∫ P(ẑ) τ dt)                   (torque ⊥ ẑ regulated to zero)
    dẑ/dt = γ ω_d P(ẑ) ω,   then ẑ ← ẑ / |ẑ|             (the adaptive law)

``P(ẑ) = I − ẑ ẑᵀ``, ``ω`` the tool's measured angular velocity. Where the mechanism constrains
the motion to its axis z, ``d(ẑ·z)/dt = γ ω_d² (1 − (ẑ·z)²) ≥ 0``: ẑ converges to the axis.
For the valve (docs/controller.md, "The adaptive peer") the translational part is replaced by
the lateral force law, and z_G is also tilted onto ẑ, that commanded rate being taken out of
the motion the law sees. SI units: rad, rad/s, N·m, base axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class AdaptiveSettings:
    """α, β, γ of the laws above (``[controller] adaptive_*``) and ``max_rate_rad_s``, the bound
    on β ∫τ dt (no wind-up beyond what the tilt clip would pass)."""

    torque_gain: float
    torque_integral_gain: float
    axis_gain: float
    max_rate_rad_s: float


def _perp(v: NDArray[np.float64], z: NDArray[np.float64]) -> NDArray[np.float64]:
    """``P(z) v = v − (v·z) z`` for unit ``z``."""
    return v - float(v @ z) * z


def adapt_axis(
    z_hat_base: NDArray[np.float64],
    omega_base: NDArray[np.float64],
    turn_rate_rad_s: float,
    axis_gain: float,
    dt: float,
) -> NDArray[np.float64]:
    """One explicit-Euler step of the adaptive law: ``normalise(ẑ + γ ω_d dt P(ẑ) ω)``."""
    z = z_hat_base + (axis_gain * turn_rate_rad_s * dt) * _perp(omega_base, z_hat_base)
    return z / math.sqrt(float(z @ z))


def compliance_rate(
    torque_base: NDArray[np.float64],
    integral_base: NDArray[np.float64],
    z_hat_base: NDArray[np.float64],
    settings: AdaptiveSettings,
) -> NDArray[np.float64]:
    """``ω_c = P(ẑ)(α τ + β ∫τ)``, rad/s: yield to the torque ⊥ ẑ."""
    demand = settings.torque_gain * torque_base + settings.torque_integral_gain * integral_base
    return _perp(demand, z_hat_base)


class AdaptiveAxis:
    """The peer's state: the axis estimate ẑ (from the tool axis ``z_hat_base``, normalised) and
    the torque integral, both base axes."""

    def __init__(self, z_hat_base: NDArray[np.float64], settings: AdaptiveSettings) -> None:
        self.settings = settings
        self.z_hat_base = np.array(z_hat_base, dtype=float) / np.linalg.norm(z_hat_base)
        self.torque_integral_base = np.zeros(3)  # ∫ P(ẑ) τ dt, N·m·s
        self._t_torque: float | None = None  # time of the last torque sample, s
        self._t_axis: float | None = None  # time of the last axis update, s

    def add_torque(self, t: float, torque_base: NDArray[np.float64]) -> None:
        """Integrate a torque sample (N·m) over the samples' spacing; β |∫τ| ≤ max_rate."""
        s = self.settings
        if self._t_torque is not None and s.torque_integral_gain > 0.0:
            gap = min(max(t - self._t_torque, 0.0), 0.1)  # a stalled clock adds nothing wild
            integral = self.torque_integral_base + gap * _perp(torque_base, self.z_hat_base)
            limit = s.max_rate_rad_s / s.torque_integral_gain
            norm = math.sqrt(float(integral @ integral))
            if norm > limit:
                integral *= limit / norm
            self.torque_integral_base = integral
        self._t_torque = t

    def compliance(self, torque_base: NDArray[np.float64]) -> NDArray[np.float64]:
        """ω_c for the newest torque (N·m, base axes), rad/s."""
        return compliance_rate(
            torque_base, self.torque_integral_base, self.z_hat_base, self.settings
        )

    def update_axis(
        self, t: float, omega_base: NDArray[np.float64], turn_rate_rad_s: float
    ) -> NDArray[np.float64]:
        """The adaptive law over the time since the last call, on the motion ``omega_base``."""
        if self._t_axis is not None and math.isfinite(float(omega_base @ omega_base)):
            dt = min(max(t - self._t_axis, 0.0), 0.1)
            gain = self.settings.axis_gain
            self.z_hat_base = adapt_axis(self.z_hat_base, omega_base, turn_rate_rad_s, gain, dt)
        self._t_axis = t
        return self.z_hat_base
