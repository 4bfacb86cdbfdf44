"""The reference methods the online estimator is compared with (docs/benchmarks.md): a θ-blind
circle fit of the τ_x–τ_y loop (b), the robot's reported z_G the kinematic average (c) reads,
and the Cramér–Rao bound on the direction of n (d)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.model import ValveContact


def circle_fit_misalignment(tau_xy_Nm: ArrayLike, torque_scale_Nm: float) -> NDArray[np.float64]:
    """n from the circle through the τ_x–τ_y points (θ-blind, bias ignored): to first order
    the loop is centred on (K/2)·(n turned −90°), so n = (2/K)(−c_y, c_x). The centre c is
    Kåsa's algebraic fit: least squares of x² + y² = 2a x + 2b y + c on centred, scaled points
    (well conditioned)."""
    p = np.asarray(tau_xy_Nm, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise ValueError(f"tau_xy_Nm must have shape (N >= 3, 2); got {p.shape}")
    mean = p.mean(axis=0)
    d = p - mean
    scale = math.sqrt(float(np.mean(np.sum(d * d, axis=1)))) or 1.0
    u = d / scale
    A = np.column_stack([u, np.ones(len(u))])
    sol = np.linalg.lstsq(A, np.sum(u * u, axis=1), rcond=None)[0]
    centre = mean + scale * (0.5 * sol[:2])
    return (2.0 / torque_scale_Nm) * np.array([-centre[1], centre[0]])


def tau_xy_at_theta(
    model: ValveContact, theta: ArrayLike, n1: float, n2: float
) -> NDArray[np.float64]:
    """τ_x, τ_y (N·m, {V}) of the exact model at gripper angles ``theta``, (N, 2): the
    noise-free, frictionless stream of :func:`sim.turning.simulate_turn` (same fixed point)."""
    th = np.asarray(theta, dtype=float)
    alpha = th.copy()
    for _ in range(8):
        alpha = alpha + (th - model.theta_star(alpha, n1, n2))
    return model.wrench_at(alpha, th, n1, n2)[1][..., :2]


def crlb_direction_std(
    model: ValveContact,
    theta: ArrayLike,
    n_valve: ArrayLike,
    torque_noise_Nm: float,
    indices: Sequence[int],
) -> NDArray[np.float64]:
    """Cramér–Rao bound on the std of n's direction (rad) from samples 0..i, i in ``indices``:
    parameters (n1, n2, b_x, b_y), K known, white τ_x, τ_y noise; Gᵢ by central differences."""
    th = np.asarray(theta, dtype=float)
    n = np.asarray(n_valve, dtype=float)
    G = np.zeros((th.size, 2, 4))
    step = 1e-6
    for j, d in enumerate(step * np.eye(2)):
        plus, minus = tau_xy_at_theta(model, th, *(n + d)), tau_xy_at_theta(model, th, *(n - d))
        G[:, :, j] = (plus - minus) / (2.0 * step)
    G[:, 0, 2] = G[:, 1, 3] = 1.0
    info = np.cumsum(np.einsum("nap,naq->npq", G, G), axis=0)[list(indices)]
    info /= torque_noise_Nm**2
    norm = float(np.hypot(*n))
    perp = np.array([-n[1], n[0]]) / norm
    covariances = (np.linalg.inv(J)[:2, :2] for J in info)
    return np.array([math.sqrt(float(perp @ cov @ perp)) / norm for cov in covariances])


def _rotation(axis: ArrayLike, angle_rad: float) -> NDArray[np.float64]:
    """Rotation matrix about the unit ``axis`` by ``angle_rad`` (Rodrigues)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    skew = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * skew + (1.0 - math.cos(angle_rad)) * skew @ skew


def reported_z_gripper(
    z_true_base: ArrayLike,
    calibration_axis_base: ArrayLike,
    calibration_error_rad: float,
    noise_rad: float,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """The robot's reported z_G (unit, base frame): the true one turned by a constant
    calibration error about ``calibration_axis_base``, plus white noise, normalised."""
    rotation = _rotation(calibration_axis_base, calibration_error_rad)
    z = np.asarray(z_true_base, dtype=float) @ rotation.T
    if noise_rad > 0:
        z = z + noise_rad * rng.standard_normal(z.shape)
    return z / np.linalg.norm(z, axis=-1, keepdims=True)
