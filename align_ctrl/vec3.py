"""Float arithmetic on 3-vectors as tuples, for the controller's per-tick work (where each NumPy
call costs about ten times the arithmetic)."""

from __future__ import annotations

import math

Vec3 = tuple[float, float, float]

MIN_AXIS_NORM = 1e-12  # below this a cross product has no direction
TINY = 1e-300  # guards a division by a norm that may be 0 (the numerator is then 0 too)


def perp(a: Vec3, z: Vec3) -> Vec3:
    """``a − (a·z) z``: the part of ``a`` perpendicular to the unit vector ``z``."""
    a0, a1, a2 = a
    z0, z1, z2 = z
    k = a0 * z0 + a1 * z1 + a2 * z2
    return (a0 - k * z0, a1 - k * z1, a2 - k * z2)


def rotation_vector(z: Vec3, v: Vec3) -> Vec3:
    """Rotation vector taking unit ``z`` onto unit ``v``: angle ∠(z, v) along z × v (rad)."""
    z0, z1, z2 = z
    v0, v1, v2 = v
    a0, a1, a2 = z1 * v2 - z2 * v1, z2 * v0 - z0 * v2, z0 * v1 - z1 * v0  # z × v
    s = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if s < MIN_AXIS_NORM:
        return (0.0, 0.0, 0.0)
    k = math.atan2(s, z0 * v0 + z1 * v1 + z2 * v2) / s
    return (a0 * k, a1 * k, a2 * k)
