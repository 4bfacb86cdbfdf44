"""From the sufficient statistics to the estimate: :class:`LoopFit`, the refit's math (the
exact loop-shape model and its Gauss–Newton fit), and :class:`FitState`, the published fit.

p = (m1, m2, K, b_x, b_y) and, with the turn harmonic, (c_x, c_y, s_x, s_y), the cos θ and sin θ
coefficients of τ_x, τ_y: ``m = K n0`` the loop's first-order amplitude, b the untared torque
bias, all N·m in the sensor/valve frame {V}.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Generator

import numpy as np
from numpy.typing import NDArray

from align_ctrl.estimator_settings import EstimatorSettings
from align_ctrl.estimator_statistics import SufficientStatistics
from align_ctrl.model import ValveContact
from align_ctrl.refit_worker import RefitProblem, RefitResult


class LoopFit:
    """The refit's math, from constants fixed at construction only (the worker forks a copy)."""

    def __init__(self, model: ValveContact, settings: EstimatorSettings) -> None:
        self.H = int(settings.harmonics)
        self.n_base = 2 * self.H + 1  # 1, cos 2hθ, sin 2hθ
        # Then the same basis × Δn1, × Δn2; with the turn harmonic, cos θ and sin θ last.
        self.turn_harmonic = bool(settings.turn_harmonic)
        self.n_basis = 3 * self.n_base + (2 if self.turn_harmonic else 0)
        self.n_parameters = 9 if self.turn_harmonic else 5
        self.K0 = model.K
        self._iterations = int(settings.gauss_newton_iterations)
        m_std = settings.misalignment_prior_std * self.K0
        b_std = settings.bias_prior_std_Nm
        k_std = settings.torque_scale_rel_std * self.K0
        # The prior of p (N·m): no misalignment or bias, K = 2 k r_G r_V; read-only.
        self.prior_mean = np.array([0.0, 0.0, self.K0] + [0.0] * (self.n_parameters - 3))
        self.prior_std = np.array((m_std, m_std, k_std) + (b_std,) * (self.n_parameters - 3))
        self.prior_mean.flags.writeable = self.prior_std.flags.writeable = False
        # Grid in θ over one period [0, π) for the model's Fourier coefficients (exact for
        # harmonics below M/2; M = 4H + 4 leaves a margin against aliasing).
        m = 4 * self.H + 4
        self._grid = np.arange(m) * (math.pi / m)
        basis = [np.ones(m)]
        for h in range(1, self.H + 1):
            basis += [np.cos(2 * h * self._grid), np.sin(2 * h * self._grid)]
        self._grid_to_coeffs = np.linalg.pinv(np.stack(basis, axis=1))
        self._grid_cos, self._grid_sin = np.cos(self._grid), np.sin(self._grid)

    @property
    def pieces(self) -> int:
        """The number of ``yield`` in :meth:`fit`."""
        return self._iterations + 3

    def shape_coeffs(self, n: NDArray[np.float64]) -> NDArray[np.float64]:
        """Fourier coefficients (k, 2H+1, 2) of τ_xy(θ) for K = 1 and each misalignment row of
        ``n`` (k × 2). Eqs. (2)-(11) written out for speed (tested against :class:`ValveContact`):
        θ*(α) the projection of the valve contact onto the gripper plane, α(θ) by fixed point,
        τ = û × ĉ."""
        n1, n2 = n[:, 0:1], n[:, 1:2]
        a = np.sqrt(1.0 + n2 * n2)
        b = np.sqrt(1.0 + n1 * n1 + n2 * n2)
        ab = a * b
        x0, x1, x2 = (1.0 + n2 * n2) / ab, -n1 * n2 / ab, -n1 / ab
        y1, y2 = 1.0 / a, -n2 / a
        theta = self._grid
        alpha = np.broadcast_to(theta, (n.shape[0], theta.size))
        for _ in range(5):  # θ = θ*(α); contraction factor O(|n|²)
            ca, sa = np.cos(alpha), np.sin(alpha)
            cp, sp = x0 * ca + x1 * sa, y1 * sa
            offset = np.arctan2(sp * ca - cp * sa, cp * ca + sp * sa)  # θ*(α) − α
            alpha = theta - offset
        u_z = self._grid_cos * x2 + self._grid_sin * y2
        tau = np.stack([-u_z * np.sin(alpha), u_z * np.cos(alpha)], axis=2)
        return self._grid_to_coeffs @ tau

    def model(
        self, p: NDArray, learning_k: bool, dk: float | None = None
    ) -> tuple[NDArray, NDArray, NDArray | None]:
        """Model coefficients (basis × 2) at ``p``, their Jacobian (basis × 2 × p) and, with
        ``dk``, the coefficients with the shape at K + dk. The shape is evaluated at
        ``n0 = m / K``; K votes only through the Δn rows (``learning_k``)."""
        m1, m2, K = p[0], p[1], p[2]
        coeffs = np.zeros((self.n_basis, 2))
        jac = np.zeros((self.n_basis, 2, p.size))
        steps = [1e-6 * max(abs(p[j]), 1e-3 * K) for j in (0, 1)]
        points = [(m1, m2), (m1 + steps[0], m2), (m1, m2 + steps[1])]
        scales = [K] * 3
        if dk is not None:
            points.append((m1, m2))
            scales.append(K + dk)
        scales = np.array(scales)[:, None]
        shapes = self.shape_coeffs(np.array(points) / scales)
        shape = shapes[0]
        base = self.n_base
        coeffs[:base] = K * shape
        for j in (0, 1):
            jac[:base, :, j] = K * (shapes[1 + j] - shape) / steps[j]
        coeffs[0] += p[3:5]
        jac[0, 0, 3] = jac[0, 1, 4] = 1.0
        if self.turn_harmonic:  # the nuisance harmonic: linear, its own rows
            coeffs[-2] = p[5:7]
            coeffs[-1] = p[7:9]
            jac[-2, 0, 5] = jac[-2, 1, 6] = jac[-1, 0, 7] = jac[-1, 1, 8] = 1.0
        # Δn rows: the loop's sensitivity K ∂S/∂n at n0 (the shape's Jacobian above); Δn · S''
        # is left out of the Jacobian, not of the model, so the fixed point stays exact.
        for j in (0, 1):
            rows = slice(base * (1 + j), base * (2 + j))
            coeffs[rows] = K * jac[:base, :, j]
            if learning_k:
                jac[rows, :, 2] = jac[:base, :, j]
        coeffs_k = None
        if dk is not None:
            coeffs_k = coeffs.copy()
            coeffs_k[:base] = (K + dk) * shapes[3]
            coeffs_k[0] += p[3:5]
        return coeffs, jac, coeffs_k

    def fit(self, problem: RefitProblem) -> Generator[None, None, RefitResult]:
        """The noise, Gauss–Newton from the warm start on the whitened data, the covariance: a
        generator with :attr:`pieces` ``yield``, reading only ``problem`` and the constants."""
        lam, eta, yy, weight = problem.gram, problem.moments, problem.sum_squares, problem.weight
        p, noise, learning_k = problem.start, problem.noise_Nm, problem.learning_k
        # Model-free noise estimate: residual of the free fit in the span of the basis.
        dof = 2 * weight - 2 * self.n_basis
        if dof > 20:
            ridge = 1e-12 * max(float(np.trace(lam)), 1.0) * np.eye(self.n_basis)
            free = np.linalg.solve(lam + ridge, eta)
            ssr = max(yy - float(np.sum(free * eta)), 0.0)
            noise = max(math.sqrt(ssr / dof), 1e-9)
        # Whitened: |L c − w|² = cᵀΛc − 2 cᵀη + const, Λ = Lᵀ L (eigen-factor: any rank).
        evals, evecs = np.linalg.eigh(lam)
        keep = evals > 1e-12 * max(float(evals.max()), 1e-300)
        root = np.sqrt(evals[keep])
        L = evecs[:, keep].T * root[:, None]
        w = (evecs[:, keep].T @ eta) / root[:, None]
        prior_mean, prior_std = self.prior_mean, self.prior_std
        yield  # from here on only L, w, p and the priors are read
        for _ in range(self._iterations):
            coeffs, jac, _ = self.model(p, learning_k)
            yield
            r_data = (L @ coeffs - w).ravel() / noise
            j_data = np.einsum("kb,bap->kap", L, jac).reshape(-1, p.size) / noise
            r = np.concatenate([r_data, (p - prior_mean) / prior_std])
            J = np.vstack([j_data, np.diag(1.0 / prior_std)])
            normal = J.T @ J
            step = np.linalg.solve(normal, -J.T @ r)
            # Trust region: at most 0.02 of misalignment and 20 % of K per iteration.
            shrink = max(
                float(np.hypot(step[0], step[1])) / (0.02 * p[2]),
                abs(step[2]) / (0.2 * p[2]),
                1.0,
            )
            p = p + step / shrink
            # K is a stiffness: keep it positive (a factor 10 below the prior at the least).
            p[2] = max(p[2], 0.1 * self.K0)
        covariance = np.linalg.inv(normal)
        yield
        # The shape's K is uncertain too: dp/dK_shape = −(JᵀJ)⁻¹ Jᵀ ∂r/∂K_shape, perfectly
        # correlated with K, so the covariance is (I + g e_Kᵀ) P (…)ᵀ.
        dk = 1e-6 * p[2]
        coeffs, jac, coeffs_k = self.model(p, learning_k, dk)
        yield
        dr = (L @ (coeffs_k - coeffs)).ravel() / (noise * dk)
        j_data = np.einsum("kb,bap->kap", L, jac).reshape(-1, p.size) / noise
        g = -covariance @ (j_data.T @ dr)
        T = np.eye(p.size)
        T[:, 2] += g
        return RefitResult(p, T @ covariance @ T.T, coeffs, noise)


class FitState:
    """The published fit the estimator reads between refits, and the ready latch (the estimate
    stays usable as n → 0, where a relative direction std must grow; reset() unlatches it)."""

    def __init__(self, loop_fit: LoopFit, settings: EstimatorSettings) -> None:
        self.loop_fit = loop_fit
        self.settings = settings
        # K is learnt only from tilt well above the z_G noise and the arm's own wobble.
        self.k_gate_rad = max(
            settings.k_learning_snr * settings.tilt_noise_rad, settings.k_learning_min_tilt_rad
        )
        self.reset()

    def reset(self) -> None:
        fit, b = self.loop_fit, self.loop_fit.n_basis
        self.p = fit.prior_mean.copy()  # writable: reanchor moves m in place
        self.P = np.diag(fit.prior_std**2)
        self._set_coeffs(np.zeros((b, 2)))
        self.noise = self.settings.torque_noise_Nm
        self.k_std = fit.prior_std[2]
        self.learning_k = False
        self.ready = False
        self.solves = 0  # refits published (or skipped for too few samples)

    def predict(self, h: list[float]) -> tuple[float, float]:
        """The fitted model's (τ_x, τ_y) at regressors ``h``, N·m."""
        c = self.coeffs_list
        return sum(map(operator.mul, h, c[0])), sum(map(operator.mul, h, c[1]))

    def problem(self, statistics: SufficientStatistics, tilt_rms: float) -> RefitProblem:
        """The refit's problem as of now, warm-started here; decides the k-learning gate."""
        self.learning_k = tilt_rms > self.k_gate_rad
        return RefitProblem(
            gram=statistics.gram,
            moments=statistics.moments,
            sum_squares=statistics.sum_squares,
            weight=statistics.weight,
            start=self.p,
            noise_Nm=self.noise,
            learning_k=self.learning_k,
        )

    def reanchor(self, d1: float, d2: float) -> None:
        """The reference moved by Δn = d: m += K d, and the coefficients follow (c' = M⁻ᵀ c) so
        the residual monitor stays consistent."""
        self.p[:2] += self.p[2] * np.array([d1, d2])
        i = b = self.loop_fit.n_base
        c = self.coeffs.copy()
        c[0:b] += d1 * c[i : i + b] + d2 * c[i + b : i + 2 * b]
        self._set_coeffs(c)

    def publish(self, result: RefitResult, turns: float) -> bool:
        """Take a refit's result; whether the estimate has just become ready."""
        self.p = result.parameters.copy()  # writable: reanchor moves m in place
        self.P = result.covariance
        self._set_coeffs(result.coefficients)
        self.noise = result.noise_Nm
        self.k_std = math.sqrt(max(float(self.P[2, 2]), 0.0))
        self.solves += 1
        became_ready = not self.ready and self.is_ready(turns)
        self.ready = self.ready or became_ready
        return became_ready

    def _set_coeffs(self, coeffs: NDArray[np.float64]) -> None:
        self.coeffs = coeffs  # and as lists, for the per-sample float arithmetic
        self.coeffs_list = [coeffs[:, 0].tolist(), coeffs[:, 1].tolist()]

    def n_and_cov(self) -> tuple[NDArray, NDArray]:
        """The misalignment n0 = m / K at the reference and its 2 × 2 covariance."""
        m1, m2, K = self.p[:3]
        n0 = np.array([m1 / K, m2 / K])
        J = np.array([[1 / K, 0.0, -m1 / K**2], [0.0, 1 / K, -m2 / K**2]])
        return n0, J @ self.P[:3, :3] @ J.T

    def is_ready(self, turns: float) -> bool:
        """The data span ``ready_min_turns`` and the direction's std is below its limit."""
        if turns < self.settings.ready_min_turns:
            return False
        n0, cov = self.n_and_cov()
        direction_std, _ = direction_and_magnitude_std(n0, cov)
        return bool(np.hypot(*n0) > 0) and direction_std < self.settings.ready_direction_std_rad


def direction_and_magnitude_std(n: NDArray, cov: NDArray) -> tuple[float, float]:
    """The std of the misalignment ``n``'s direction (rad; π at n = 0) and of its magnitude,
    from its 2 × 2 covariance ``cov``."""
    norm = float(np.hypot(*n))
    if norm == 0.0:
        return math.pi, math.sqrt(max(float(np.trace(cov)), 0.0))
    u = n / norm
    across, along = (math.sqrt(max(float(v @ cov @ v), 0.0)) for v in (np.array([-u[1], u[0]]), u))
    return across / norm, along
