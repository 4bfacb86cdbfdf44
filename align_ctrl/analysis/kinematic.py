"""The kinematic misalignment ñ from the gripper axis z_G (paper eqs. 12-15; why the plain
ratio and not the printed ``sgn(z_z)`` form: docs/analysis.md)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.analysis.errors import AnalysisError

# A gripper axis tilted more than this from z_V is a frame error, not a misalignment.
MAX_TILT_RAD = math.radians(60.0)


def _z_array(z_gripper_valve: ArrayLike) -> NDArray[np.float64]:
    z = np.asarray(z_gripper_valve, dtype=float)
    if z.shape[-1:] != (3,):
        raise AnalysisError(f"z_gripper_valve must have shape (..., 3); got {z.shape}")
    if not np.all(np.isfinite(z)):
        raise AnalysisError("z_gripper_valve has non-finite values; repair or drop those samples")
    return z


def n_tilde_from_z_gripper(z_gripper_valve: ArrayLike, start: int = 0) -> NDArray[np.float64]:
    """Per-sample ñ = (z_x/z_z, z_y/z_z) from z_G in {V} (eq. 2 inverted; any length, either
    sign); a sample tilted beyond :data:`MAX_TILT_RAD` is an error naming ``start`` + its index."""
    z = _z_array(z_gripper_valve)
    norm = np.linalg.norm(z, axis=-1)
    cos_tilt = np.abs(z[..., 2]) / np.where(norm > 0.0, norm, 1.0)
    bad = ~(cos_tilt >= math.cos(MAX_TILT_RAD))
    if np.any(bad):
        k = int(np.flatnonzero(bad.ravel())[0])
        tilt = math.degrees(math.acos(min(1.0, float(cos_tilt.ravel()[k]))))
        raise AnalysisError(
            f"z_G at sample {start + k} is {tilt:.1f}° from the valve axis (limit"
            f" {math.degrees(MAX_TILT_RAD):.0f}°): z_G must be the gripper axis in {{V}}"
        )
    return z[..., :2] / z[..., 2:3]


def n_tilde_printed(z_gripper_valve: ArrayLike) -> NDArray[np.float64]:
    """Eqs. (14)-(15) as printed, ``sgn(z_z) (z_x, z_y)/z_z`` (for comparison only)."""
    z = _z_array(z_gripper_valve)
    return np.sign(z[..., 2:3]) * z[..., :2] / z[..., 2:3]
