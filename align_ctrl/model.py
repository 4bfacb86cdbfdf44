"""Quasi-static two-spring contact model of a two-finger grasp on a circular valve: paper Sec. II
(eqs. 1-11), vectorised over the valve contact parameter ``alpha`` (broadcast over ``n1``, ``n2``).

Everything is in the valve frame {V} of eq. (1) (origin p_V at the valve centre, z_V along its
axis; m, rad, N, N·m about p_V). ``(n1, n2)`` sets the gripper axis ``z_G ∝ (n1, n2, 1)`` (eq. 2);
``offset`` is p_G. The paper's signs are kept: ``f± = k (c_V± − c_G±)`` and
``τ_V = c_V+ × f+ + c_V− × f−`` are the reaction the valve exerts on the gripper.

θ* is computed as the direction of the valve contact projected onto the gripper plane, valid
over the full rotation; the paper's printed equation misplaces a term and picks the energy
maximum for ``|α| > π/2`` (docs/model.md §1), and is kept as :func:`theta_star_printed` only for
comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

_X_V = np.array([1.0, 0.0, 0.0])  # x_V of eq. (1), the reference for y_G in eq. (3)


def wrap_angle(angle: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles (rad) to [−π, π)."""
    a = np.asarray(angle, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _finite(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """``value`` as a float array, or a ValueError naming the bad argument."""
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.isfinite(arr.ravel()))
        raise ValueError(
            f"{name} must be finite; got {arr.ravel()[bad[0]]!r} at flat index {bad[0]}"
            f" ({bad.size} non-finite value(s)). Remove NaN/inf samples before calling."
        )
    return arr


def _number(value: object) -> float:
    """``float(value)``, NaN for what is not a number (the caller's check then names it)."""
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def _valve_direction(alpha: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit vector from p_V to c_V+(α), in {V}: cos α x_V + sin α y_V (eq. 6 divided by r_V)."""
    return np.stack([np.cos(alpha), np.sin(alpha), np.zeros_like(alpha)], axis=-1)


def gripper_frame(n1: ArrayLike, n2: ArrayLike) -> NDArray[np.float64]:
    """Rotation ``R_valve_gripper`` of eqs. (2)-(3): columns x_G, y_G, z_G in {V}
    (``y_G ∝ z_G × x_V``, never zero since z_G's z component is positive); ``(..., 3, 3)``."""
    n1a, n2a = np.broadcast_arrays(_finite("n1", n1), _finite("n2", n2))
    z = np.stack([n1a, n2a, np.ones_like(n1a)], axis=-1)
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.cross(z, _X_V)
    y /= np.linalg.norm(y, axis=-1, keepdims=True)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def theta_star_printed(alpha: ArrayLike, n1: ArrayLike, n2: ArrayLike) -> NDArray[np.float64]:
    """θ*(α) as printed in the paper (Sec. II-B), for comparison only: wrong when ``n1 n2 ≠ 0``
    or ``|α| > π/2``; use :meth:`ValveContact.theta_star`."""
    a = _finite("alpha", alpha)
    n1a = _finite("n1", n1)
    n2a = _finite("n2", n2)
    b = np.sqrt(n1a**2 + n2a**2 + 1.0)
    return np.arctan2(-n1a * n2a + b * np.tan(a), n2a**2 + 1.0)


@dataclass(frozen=True)
class ValveContact:
    """Two linear springs between the finger pads and a circular valve (paper Sec. II): spring
    stiffness ``k`` (N/m), radii ``r_gripper`` and ``r_valve`` (m), gripper centre ``offset``
    p_G in {V} (m). The defaults are the configuration's (``[contact]``)."""

    k: float
    r_gripper: float
    r_valve: float
    offset: tuple[float, float, float]

    def __post_init__(self) -> None:
        for name, unit in (("k", "N/m"), ("r_gripper", "m"), ("r_valve", "m")):
            value = getattr(self, name)
            as_float = _number(value)
            if not as_float > 0.0 or not math.isfinite(as_float):  # NaN fails too
                raise ValueError(
                    f"ValveContact.{name} must be a finite number > 0 ({unit}); got {value!r}"
                )
            object.__setattr__(self, name, as_float)
        try:
            offset = tuple(_number(c) for c in self.offset)
        except TypeError:  # not a sequence
            offset = ()
        if len(offset) != 3 or not all(math.isfinite(c) for c in offset):
            raise ValueError(
                f"ValveContact.offset must be three finite numbers (d1, d2, d3) in m;"
                f" got {self.offset!r}"
            )
        object.__setattr__(self, "offset", offset)

    @property
    def lateral_stiffness(self) -> float:
        """2k, N/m: the two springs against a shift of the gripper across its axis."""
        return 2.0 * self.k

    @property
    def K(self) -> float:
        """K = 2 k r_G r_V, N·m/rad: reaction torque per unit of misalignment (docs/model.md §4)."""
        return self.lateral_stiffness * self.r_gripper * self.r_valve

    def valve_contacts(self, alpha: ArrayLike) -> tuple[NDArray, NDArray]:
        """Valve contact points ``(c_V+, c_V−)`` in {V}, m (eqs. 6-7); ``alpha.shape+(3,)``."""
        c_plus = self.r_valve * _valve_direction(_finite("alpha", alpha))
        return c_plus, -c_plus

    def gripper_contacts(
        self, theta: ArrayLike, n1: ArrayLike, n2: ArrayLike
    ) -> tuple[NDArray, NDArray]:
        """Gripper contact points ``(c_G+, c_G−)`` in {V}, m (eqs. 4-5)."""
        th = _finite("theta", theta)
        R = gripper_frame(n1, n2)
        radial = np.cos(th)[..., None] * R[..., :, 0] + np.sin(th)[..., None] * R[..., :, 1]
        p_g = np.array(self.offset)
        return self.r_gripper * radial + p_g, -self.r_gripper * radial + p_g

    def energy(
        self, alpha: ArrayLike, theta: ArrayLike, n1: ArrayLike, n2: ArrayLike
    ) -> NDArray[np.float64]:
        """Strain energy E(α, θ) of the two springs, J."""
        cv_p, cv_m = self.valve_contacts(alpha)
        cg_p, cg_m = self.gripper_contacts(theta, n1, n2)
        stretch2 = np.sum((cg_p - cv_p) ** 2, axis=-1) + np.sum((cg_m - cv_m) ** 2, axis=-1)
        return 0.5 * self.k * stretch2

    def theta_star(self, alpha: ArrayLike, n1: ArrayLike, n2: ArrayLike) -> NDArray[np.float64]:
        """θ*(α) minimising E over θ (eq. 8), rad, in ``(α − π, α + π]``: continuous in α, and
        independent of k, the radii and p_G."""
        a = _finite("alpha", alpha)
        R = gripper_frame(n1, n2)
        v_hat = _valve_direction(a)
        # Components of the valve contact direction in the gripper plane: θ* points along them.
        cos_part = np.sum(R[..., :, 0] * v_hat, axis=-1)
        sin_part = np.sum(R[..., :, 1] * v_hat, axis=-1)
        # atan2 of the same pair rotated by −α: the branch offset θ* − α in (−π/2, π/2).
        ca, sa = np.cos(a), np.sin(a)
        return a + np.arctan2(sin_part * ca - cos_part * sa, cos_part * ca + sin_part * sa)

    def alpha_for_theta(
        self, theta: ArrayLike, n1: ArrayLike, n2: ArrayLike, max_iterations: int = 50
    ) -> NDArray[np.float64]:
        """α with θ*(α) = θ, rad: the inverse of :meth:`theta_star` by the fixed point
        α ← α + (θ − θ*(α)) (contraction O(|n|²))."""
        th = _finite("theta", theta)
        alpha = th.copy()
        for _ in range(max_iterations):
            step = th - self.theta_star(alpha, n1, n2)
            alpha = alpha + step
            if np.max(np.abs(step)) <= 1e-15 * max(1.0, float(np.max(np.abs(th)))):
                break
        return alpha

    def alpha_star(self, theta: ArrayLike, n1: ArrayLike, n2: ArrayLike) -> NDArray[np.float64]:
        """α*(θ) minimising E over α, rad (branch nearest θ): the valve turning freely on its
        bearing (τ_z = 0 about z_V); the same τ_x, τ_y as θ* to first order (docs/model.md)."""
        th = _finite("theta", theta)
        R = gripper_frame(n1, n2)
        radial = np.cos(th)[..., None] * R[..., :, 0] + np.sin(th)[..., None] * R[..., :, 1]
        ux, uy = radial[..., 0], radial[..., 1]
        ct, st = np.cos(th), np.sin(th)
        return th + np.arctan2(uy * ct - ux * st, ux * ct + uy * st)

    def wrench_at(
        self, alpha: ArrayLike, theta: ArrayLike, n1: ArrayLike, n2: ArrayLike
    ) -> tuple[NDArray, NDArray]:
        """``(force_valve, tau_valve)`` (N, N·m about p_V, in {V}) of any contact pair (α, θ),
        eqs. (9)-(11): for contacts fixed by something other than the equilibrium."""
        cv_p, cv_m = self.valve_contacts(alpha)
        cg_p, cg_m = self.gripper_contacts(theta, n1, n2)
        f_plus, f_minus = self.k * (cv_p - cg_p), self.k * (cv_m - cg_m)
        return f_plus + f_minus, np.cross(cv_p, f_plus) + np.cross(cv_m, f_minus)

    def wrench(self, alpha: ArrayLike, n1: ArrayLike, n2: ArrayLike) -> tuple[NDArray, NDArray]:
        """``(force_valve, tau_valve)`` at the equilibrium θ*(α), shape ``broadcast + (3,)``."""
        return self.wrench_at(alpha, self.theta_star(alpha, n1, n2), n1, n2)
