"""The tool load on a wrist F/T sensor, identified from static poses (docs/sensing.md).

With gravity ``u_i = R_base_sensor,iᵀ g`` in sensor axes, mass ``m``, centre of mass ``c``
(sensor frame, m) and offsets, a still, untouched wrist sensor reads::

    F_i = −m u_i + f_0,    M_i = [u_i]× (m c) + τ_0    (N, N·m about the sensor origin)

linear in ``x = (m, f_0, m c, τ_0)``: least squares with force and moment rows weighted by
their own residual noise. ``[u]×`` has rank 2, so three gravity directions are needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

_MIN_CONDITION = 1e-3  # smallest / largest singular value of the scaled design, at least
_SAME_DIRECTION_RAD = math.radians(5.0)  # gravity directions this close count as one pose


class ToolLoadError(ValueError):
    """Poses or readings that cannot identify the tool load; the message names the fix."""


@dataclass(frozen=True)
class ToolLoadFit:
    """The identified tool load, sensor frame, standard errors from the residuals; the
    sensor's offsets f_0, τ_0 and the RMS residual per axis of the force and moment rows."""

    mass_kg: float
    mass_std_kg: float
    com_m: tuple[float, float, float]
    com_std_m: tuple[float, float, float]
    force_offset_N: tuple[float, float, float]
    torque_offset_Nm: tuple[float, float, float]
    force_residual_N: float
    torque_residual_Nm: float
    poses: int


def fit_tool_load(
    R_base_sensor: ArrayLike, wrench_sensor: ArrayLike, gravity_base: ArrayLike
) -> ToolLoadFit:
    """The tool load from N static poses without contact: ``R_base_sensor`` (N, 3, 3),
    ``wrench_sensor`` (N, 6; N, N·m, sensor axes), ``gravity_base`` (3,; m/s²). ToolLoadError
    for bad shapes or values, or poses that leave a parameter undetermined."""
    u, W, g_norm = _gravity_in_sensor(R_base_sensor, wrench_sensor, gravity_base)
    n = len(u)
    A, scale = _design(u, g_norm)
    y = W.reshape(-1)
    force_rows = np.tile([True] * 3 + [False] * 3, n)
    weights = np.ones(6 * n)
    for _ in range(2):  # unweighted, then weighted by each half's residual noise
        xs, *_ = np.linalg.lstsq(A * weights[:, None], y * weights, rcond=None)
        r = y - A @ xs
        sigma_f = _rms(r[force_rows], n * 3, 4)
        sigma_t = _rms(r[~force_rows], n * 3, 6)
        weights = np.where(force_rows, 1.0 / max(sigma_f, 1e-12), 1.0 / max(sigma_t, 1e-12))
    Aw = A * weights[:, None]
    covariance = np.linalg.inv(Aw.T @ Aw)  # residuals already in units of their noise
    x = xs * scale
    cov = covariance * np.outer(scale, scale)
    mass = float(x[0])
    if not mass > 0:
        raise ToolLoadError(
            f"the fit gives a tool mass of {mass:.4g} kg: the readings do not carry a weight"
            " (no tool, contact during the poses, or a sign error in the sensor frame). Fix:"
            " check the sensor's mounting and that nothing touches the tool"
        )
    com = x[4:7] / mass
    # c = (m c)/m to first order: J = [−c/m, I/m] over (m, m c).
    J = np.hstack([-com[:, None] / mass, np.eye(3) / mass])
    idx = [0, 4, 5, 6]
    com_cov = J @ cov[np.ix_(idx, idx)] @ J.T
    return ToolLoadFit(
        mass_kg=mass,
        mass_std_kg=float(math.sqrt(max(cov[0, 0], 0.0))),
        com_m=tuple(com.tolist()),
        com_std_m=tuple(np.sqrt(np.clip(np.diag(com_cov), 0.0, None)).tolist()),
        force_offset_N=tuple(x[1:4].tolist()),
        torque_offset_Nm=tuple(x[7:10].tolist()),
        force_residual_N=_rms(r[force_rows], n * 3, 0),
        torque_residual_Nm=_rms(r[~force_rows], n * 3, 0),
        poses=n,
    )


def _gravity_in_sensor(
    R_base_sensor: ArrayLike, wrench_sensor: ArrayLike, gravity_base: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Gravity in sensor axes per pose (N, 3), the readings (N, 6) and ``|g|``, checked."""
    R = np.asarray(R_base_sensor, dtype=float)
    W = np.asarray(wrench_sensor, dtype=float)
    g = np.asarray(gravity_base, dtype=float)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or W.shape != (R.shape[0], 6) or g.shape != (3,):
        raise ToolLoadError(
            "fit_tool_load needs R_base_sensor (N, 3, 3), wrench_sensor (N, 6) and gravity (3,);"
            f" got {R.shape}, {W.shape}, {g.shape}"
        )
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(W)) and np.all(np.isfinite(g))):
        raise ToolLoadError("a pose, a reading or gravity is not finite: fix or drop that row")
    g_norm = float(np.linalg.norm(g))
    if not g_norm > 0:
        raise ToolLoadError("gravity is zero: a tool load cannot be weighed without it")
    u = np.einsum("nji,j->ni", R, g)
    if _distinct_directions(u / g_norm) < 3:
        raise ToolLoadError(
            f"{len(u)} poses give fewer than 3 distinct directions of gravity in the sensor"
            f" frame (at least {math.degrees(_SAME_DIRECTION_RAD):.0f}° apart): the centre of"
            " mass along gravity and the torque offsets cannot be told apart. Fix: add poses"
            " with the wrist tilted and turned (e.g. joint 6 by ±30° and joint 7 by 90°)"
        )
    return u, W, g_norm


def _design(u: NDArray[np.float64], g_norm: float) -> tuple[NDArray, NDArray]:
    """The design of ``x`` in comparable units (× |g|), and the units; refused if degenerate."""
    n = len(u)
    A = np.zeros((n, 6, 10))  # per pose: force rows (m, f_0), moment rows (m c, τ_0)
    A[:, :3, 0] = -u
    A[:, :3, 1:4] = A[:, 3:, 7:10] = np.eye(3)
    A[:, 3:, 4:7] = np.cross(u[:, None, :], np.eye(3)).transpose(0, 2, 1)  # [u]×
    A = A.reshape(6 * n, 10)
    scale = np.array([g_norm] + [1.0] * 3 + [g_norm] * 3 + [1.0] * 3)
    singular = np.linalg.svd(A * scale, compute_uv=False)
    if singular[-1] < _MIN_CONDITION * singular[0]:
        raise ToolLoadError(
            "the poses leave a parameter of the tool load undetermined (the design's condition"
            f" {singular[-1] / singular[0]:.1e} < {_MIN_CONDITION:g}). Fix: add poses that turn"
            " gravity through the sensor frame in more directions"
        )
    return A * scale, scale


def _rms(values: NDArray[np.float64], rows: int, parameters: int) -> float:
    dof = max(rows - parameters, 1)
    return float(math.sqrt(float(values @ values) / dof))


def _distinct_directions(directions: NDArray[np.float64]) -> int:
    kept: list[NDArray[np.float64]] = []
    for d in directions:
        if all(math.acos(min(1.0, float(d @ k))) > _SAME_DIRECTION_RAD for k in kept):
            kept.append(d)
    return len(kept)
