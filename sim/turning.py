"""Streams of a valve turn for the estimator: tilt motion, friction, slip and contact loss.

The gripper turns at constant speed; its axis may tilt at a constant rate; Coulomb friction
makes the gripper lead the frictionless equilibrium by φ = τ_f / K (K: the grasp's torsional
stiffness); the fingers may slip, the contact may be lost, the reported axis may be noisy.
The valve frame is the base frame here (``R_base_sensor = I``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from align_ctrl.model import ValveContact, gripper_frame


@dataclass(frozen=True)
class TurnStream:
    """Samples of a simulated turn over time (wrench_sensor in {V}, N and N·m) and the
    constant torque bias that was added."""

    t: NDArray[np.float64]
    theta: NDArray[np.float64]
    wrench_sensor: NDArray[np.float64]
    z_gripper_base: NDArray[np.float64]
    n_true: NDArray[np.float64]
    torque_bias_Nm: NDArray[np.float64]


def simulate_turn(
    n_start: tuple[float, float],
    turns: float = 0.5,
    speed_rad_s: float = 2.0 * math.pi / 10.0,
    rate_hz: float = 1000.0,
    torque_noise_Nm: float = 2.5e-4,
    force_noise_N: float = 0.01,
    seed: int = 0,
    *,
    model: ValveContact,
    theta0: float = 0.0,
    torque_bias_Nm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    tilt_rate_per_s: tuple[float, float] = (0.0, 0.0),
    friction_Nm: float = 0.0,
    slip_at_s: float | None = None,
    slip_rad: float = 0.0,
    contact_lost_at_s: float | None = None,
    z_noise_rad: float = 0.0,
) -> TurnStream:
    """``turns`` of the gripper from θ0 at ``speed_rad_s`` (signed) on the contact ``model``."""
    if not isinstance(model, ValveContact):
        raise TypeError(f"model must be a ValveContact; got {type(model).__name__}")
    if not (math.isfinite(turns) and turns > 0 and speed_rad_s != 0 and rate_hz > 0):
        raise ValueError("turns and rate_hz must be > 0 and speed_rad_s nonzero")
    duration = turns * 2.0 * math.pi / abs(speed_rad_s)
    t = np.arange(round(duration * rate_hz) + 1) / rate_hz
    n = np.asarray(n_start, dtype=float) + np.outer(t, np.asarray(tilt_rate_per_s, dtype=float))
    n1, n2 = n[:, 0], n[:, 1]

    lead = math.copysign(friction_Nm / model.K, speed_rad_s) if friction_Nm else 0.0
    theta_cmd = theta0 + speed_rad_s * t
    # Valve angle whose equilibrium the gripper leads by `lead`: θ = θ*(α) + lead.
    alpha = model.alpha_for_theta(theta_cmd - lead, n1, n2)
    if slip_at_s is not None:  # after a slip the fingers hold the valve Δ further back
        alpha = alpha - np.where(t >= slip_at_s, slip_rad, 0.0)
    force, tau = model.wrench_at(alpha, theta_cmd, n1, n2)

    rng = np.random.default_rng(seed)
    if contact_lost_at_s is not None:
        force[t >= contact_lost_at_s] = tau[t >= contact_lost_at_s] = 0.0
    bias = np.asarray(torque_bias_Nm, dtype=float)
    wrench = np.hstack([force, tau + bias])
    wrench[:, :3] += force_noise_N * rng.standard_normal((t.size, 3))
    wrench[:, 3:] += torque_noise_Nm * rng.standard_normal((t.size, 3))
    z = gripper_frame(n1, n2)[..., :, 2]
    if z_noise_rad > 0.0:  # white noise of the reported axis (FK of noisy encoders)
        z = z + z_noise_rad * rng.standard_normal(z.shape)
        z /= np.linalg.norm(z, axis=1, keepdims=True)
    return TurnStream(t, theta_cmd, wrench, z, n, bias)
