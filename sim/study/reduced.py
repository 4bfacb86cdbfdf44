"""Reduced closed loop: many study points at once, in the valve frame, in numpy.

:func:`simulate_reduced` runs a batch of points on one base configuration tick by tick, each
operation over all points at once; no Pinocchio, OSQP or Ruckig. Everything is read from each
point's configuration except the arm's compliance (:mod:`sim.study.compliance`).

Model, per point, in the valve frame {V}, SI units. State: the commanded pose ``x_cmd =
(n_cmd, d_cmd)``: the misalignment slopes (n1, n2) of eq. (2) on a rigid arm and the lateral
offset (x, y) of the grasp centre, m.

* Compliance: ``x_true = M(θ) x_cmd``; the start is the deflected pose of the plant's first
  solve, ``x_cmd(0) = M_start x_geo``.
* Turn: θ(t) is a jerk-limited ramp up to ``turn_rate_rad_s`` (what Ruckig does). The valve
  is free, α = α*(θ), minus a Coulomb lag ``min(coulomb_Nm / K, α*)``, K = 2 k r_G r_V.
* Sensor: τ = 2 k u × v (docs/model.md §4) and ``f = −2 k p_true``, times the gain, + bias
  + noise, quantised; noise per point from ``default_rng(seed)`` in fixed chunks of ticks,
  so a point's run does not depend on its batch.
* Estimator, linearised: forgotten statistics ``Λ = Σ h hᵀ``, ``η = Σ h τ_xyᵀ`` of ``h =
  [1, cos2θ, sin2θ] ⊗ [1, Δn1, Δn2]`` (Δn: low-passed slope minus the slope at the last
  refit). Every ``solve_interval`` ticks: re-anchor Δn, estimate the noise from the free fit,
  and fit ``p = (m1, m2, K, b_x, b_y)`` with the estimator's priors by a batched 5 × 5 solve
  and trust-region Gauss–Newton steps, as :class:`align_ctrl.estimator.TangencyEstimator`.
  The first-order loop model (:func:`loop_model_torque`), n = m/K + Δn::

      τ_x = b_x + (K/2) (n2 − n2 cos2θ + n1 sin2θ),  τ_y = b_y − (K/2) (n1 + n1 cos2θ + n2 sin2θ)

  K starts at the controller's belief and is fitted once the RMS tilt passes the estimator's
  gate; ready latches on ``ready_min_turns`` and ``ready_direction_std_rad``.
* Controller: ``estimator``: once ready, ``dn_cmd/dt = −clip(tilt_gain · atan|n̂| · n̂/|n̂|,
  max_tilt_rate)``; ``admittance``: ``ω = admittance_gain · (τ_lp ⊥ z_G)``, clipped,
  ``dn_cmd/dt = (ω_y, −ω_x)``. Both: ``dd_cmd/dt = clip(force_gain · f_xy,
  max_lateral_speed_m_s)``.

Not modelled (so joint-limit, QP and supervisor counts are 0 and ``q`` is (N, 0)): joint
space, the QP, Ruckig on tilt and shift, the supervisor, sensor latency and mounting errors,
viscous friction, second-order terms in |n|. Agreement with the full stack: docs/study.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.config import AlignConfig, SpringsConfig
from align_ctrl.configure import loop_estimator_settings, valve_contact
from align_ctrl.metrics import ClosedLoopRecord, closed_loop_metrics
from align_ctrl.tilt import tilt_rate  # the QP controller's tilt law, batched
from sim.closed_loop import turn_ticks
from sim.study.compliance import M_START, check_reduced_config, compliance_matrix
from sim.study.params import GAINS, base_point, point_config

_NOISE_CHUNK = 1000  # ticks of noise drawn at once per point (fixed: batching-independent)
_RECORD_EVERY = 10  # ticks between recorded rows


def loop_stiffness_Nm(springs: SpringsConfig) -> float:
    """K of ``springs`` (:attr:`align_ctrl.model.ValveContact.K`), N·m."""
    return valve_contact(springs, offset=(0.0, 0.0, 0.0)).K


def _turn_end_ticks(base: AlignConfig, accel: NDArray, jerk: NDArray) -> NDArray[np.int64]:
    """Per point, the first tick at which :func:`turn_angle` reaches ``[runner] turns``."""
    target = abs(base.runner.turns) * 2.0 * math.pi
    rate, dt = abs(base.controller.turn_rate_rad_s), base.runner.dt
    nominal = turn_ticks(base)
    k = np.arange(nominal, 2 * nominal + 1)  # the ramp costs far less than a turn
    theta = turn_angle(k[:, None] * dt, rate, accel, jerk)  # (K, P)
    reached = theta >= target - 1e-12
    if not reached[-1].all():
        raise ValueError("the turn's ramp takes longer than a turn: check the Ruckig limits")
    return k[np.argmax(reached, axis=0)]


def turn_angle(
    t: NDArray[np.float64] | float, rate: float, accel: NDArray | float, jerk: NDArray | float
) -> NDArray[np.float64]:
    """θ(t), rad, of a jerk-limited ramp from rest to ``rate`` (rad/s); limits per point."""
    t, a, j = (np.asarray(x, dtype=float) for x in (t, accel, jerk))
    v = abs(rate)
    # Peak acceleration: a, or lower when the ramp never reaches it (v < a²/j).
    a_pk = np.minimum(a, np.sqrt(v * j))
    tj = a_pk / j  # jerk phase
    ta = v / a_pk - tj  # constant-acceleration phase (>= 0)
    t1, t2, t3 = tj, tj + ta, 2.0 * tj + ta
    # Position at the phase ends.
    v1 = 0.5 * j * tj**2
    p1 = j * tj**3 / 6.0
    p2 = p1 + v1 * ta + 0.5 * a_pk * ta**2
    v2 = v1 + a_pk * ta
    p3 = p2 + v2 * tj + 0.5 * a_pk * tj**2 - j * tj**3 / 6.0
    s, u = t - t2, t - t1
    theta = np.where(
        t < t1,
        j * t**3 / 6.0,
        np.where(
            t < t2,
            p1 + v1 * u + 0.5 * a_pk * u**2,
            np.where(t < t3, p2 + v2 * s + 0.5 * a_pk * s**2 - j * s**3 / 6.0, p3 + v * (t - t3)),
        ),
    )
    return math.copysign(1.0, rate) * theta


def _gripper_axes(n1: NDArray, n2: NDArray):
    """x_G, y_G (eq. 3) in {V} for slopes n, as tuples of component arrays."""
    b = np.sqrt(1.0 + n1 * n1 + n2 * n2)
    zx, zy, zz = n1 / b, n2 / b, 1.0 / b
    norm = np.hypot(zz, zy)
    y1, y2 = zz / norm, -zy / norm  # y_G = (0, y1, y2) ∝ z_G × x_V
    x0, x1, x2 = y1 * zz - y2 * zy, y2 * zx, -y1 * zx  # x_G = y_G × z_G
    return (x0, x1, x2), (y1, y2), (zx, zy, zz)


def _alpha_star(theta: NDArray, n1: NDArray, n2: NDArray) -> NDArray:
    """α*(θ): the frictionless valve angle for gripper angle θ (ValveContact.alpha_star)."""
    (x0, x1, _), (y1, _), _ = _gripper_axes(n1, n2)
    ct, st = np.cos(theta), np.sin(theta)
    ux, uy = ct * x0, ct * x1 + st * y1
    return theta + np.arctan2(uy * ct - ux * st, ux * ct + uy * st)


def _contact_torque(theta: NDArray, alpha: NDArray, n1: NDArray, n2: NDArray, K: float):
    """τ_V = 2 k u × v (N·m, {V}) for gripper angle θ, valve angle α, slopes n."""
    (x0, x1, x2), (y1, y2), _ = _gripper_axes(n1, n2)
    ct, st = np.cos(theta), np.sin(theta)
    u = (ct * x0, ct * x1 + st * y1, ct * x2 + st * y2)
    va, vb = np.cos(alpha), np.sin(alpha)
    return K * (-u[2] * vb), K * (u[2] * va), K * (u[0] * vb - u[1] * va)


def loop_model_torque(theta: NDArray, n1: NDArray, n2: NDArray, K: float):
    """(τ_x, τ_y) of the first-order loop model, no bias (the module docstring)."""
    c2, s2 = np.cos(2.0 * theta), np.sin(2.0 * theta)
    return 0.5 * K * (n2 - n2 * c2 + n1 * s2), -0.5 * K * (n1 + n1 * c2 + n2 * s2)


# Model coefficients c (9 basis × 2 axes) = A p, p = (m1, m2, K, b_x, b_y); basis order
# [1, c2, s2, Δn1, Δn1 c2, Δn1 s2, Δn2, Δn2 c2, Δn2 s2].
_A = np.zeros((9, 2, 5))
_A[0, 0, 3] = _A[0, 1, 4] = 1.0  # bias
_A[0, 0, 1], _A[0, 1, 0] = 0.5, -0.5  # constant: (m2/2, −m1/2)
_A[1, 0, 1], _A[1, 1, 0] = -0.5, -0.5  # cos2θ: (−m2/2, −m1/2)
_A[2, 0, 0], _A[2, 1, 1] = 0.5, -0.5  # sin2θ: (m1/2, −m2/2)
_A[5, 0, 2] = 0.5  # Δn1 sin2θ → τ_x
_A[3, 1, 2] = _A[4, 1, 2] = -0.5  # Δn1 (1 + cos2θ) → τ_y
_A[6, 0, 2], _A[7, 0, 2] = 0.5, -0.5  # Δn2 (1 − cos2θ) → τ_x
_A[8, 1, 2] = -0.5  # Δn2 sin2θ → τ_y


def _point_arrays(points: Sequence[dict], base: AlignConfig) -> dict[str, Any]:
    """What differs between the points, one entry per point, from each one's configuration."""
    defaults = base_point(base)
    configs = [point_config(p, base, defaults) for p in points]

    def column(values) -> NDArray[np.float64]:
        return np.array(list(values), dtype=float)

    return {
        **{name: column(GAINS[name].read(c) for c in configs) for name in GAINS},
        "misalignment": column(c.world.misalignment for c in configs),  # (P, 2) slopes
        "offset_m": column(c.world.offset[:2] for c in configs),  # (P, 2)
        "belief_K_Nm": column(loop_stiffness_Nm(c.contact) for c in configs),
        "bias": column(c.world.sensor.bias for c in configs),  # (P, 6)
        "coulomb_Nm": column(c.world.valve.coulomb_Nm for c in configs),
        "admittance": np.array([c.controller.mode == "admittance" for c in configs]),
        "seed": [c.world.seed for c in configs],
        "controller": [c.controller.mode for c in configs],
    }


def simulate_reduced(points: Sequence[dict[str, Any]], base: AlignConfig) -> list[dict[str, Any]]:
    """``points`` (overlays on ``base``) on the reduced loop for ``runner.turns``: per point
    the keys of :func:`align_ctrl.metrics.closed_loop_metrics` (``wall_s``: the batch's share),
    ``stop_reason`` None and ``path`` "reduced". Deterministic per point whatever its batch;
    ValueError for a base this path cannot simulate or an invalid point."""
    if not points:
        return []
    check_reduced_config(base)  # before building the points: the clearer error first
    start_wall = time.perf_counter()
    a = _point_arrays(points, base)
    records = reduced_records(points, base, arrays=a)
    share = (time.perf_counter() - start_wall) / len(points)
    return [
        {**closed_loop_metrics(record, mode, share), "stop_reason": None, "path": "reduced"}
        for mode, record in zip(a["controller"], records, strict=True)
    ]


def _measure(
    tau: NDArray, p_true: NDArray, w: NDArray, bias: NDArray, k_true: float, base: AlignConfig
) -> tuple[NDArray, NDArray]:
    """The sensor's (τ, f_xy) of true torque ``tau`` (P, 3) and offset ``p_true`` (P, 2), with
    standard-normal draws ``w`` (P, 5) and ``bias`` (P, 6), as the plant's sensor."""
    s = base.world.sensor
    gain = np.asarray(s.gain, dtype=float)
    tau_meas = gain[3:] * tau + bias[:, 3:] + s.torque_noise_Nm * w[:, :3]
    tau_meas = s.torque_resolution_Nm * np.rint(tau_meas / s.torque_resolution_Nm)
    f_meas = gain[:2] * (-2.0 * k_true * p_true) + bias[:, :2] + s.force_noise_N * w[:, 3:]
    f_meas = s.force_resolution_N * np.rint(f_meas / s.force_resolution_N)
    return tau_meas, f_meas


class _Estimator:
    """The linearised tangency estimator of every point; :attr:`n_hat_ref` is what it tells
    the controller, n̂ − n_true (m/K at the last refit, less the slope then)."""

    def __init__(self, a: dict[str, Any], base: AlignConfig) -> None:
        es = self.settings = loop_estimator_settings(base)
        dt = base.runner.dt
        P = len(a["seed"])
        K0 = self.K0 = a["belief_K_Nm"]  # the controller's belief, 2 k r_G r_V of [contact]
        zeros = np.zeros(P)
        self.prior_mean = np.stack([zeros, zeros, K0, zeros, zeros], axis=1)
        m_std, b_std = es.misalignment_prior_std * K0, np.full(P, es.bias_prior_std_Nm)
        self.prior_std = np.stack([m_std, m_std, es.torque_scale_rel_std * K0, b_std, b_std], 1)
        self.p = self.prior_mean.copy()
        self.lam, self.eta = np.zeros((P, 9, 9)), np.zeros((P, 9, 2))
        self.yy, self.weight, self.dn_square_sum = np.zeros(P), np.zeros(P), np.zeros(P)
        self.decay = np.exp(-dt / a["forgetting_time_s"])
        self.ready_min_turns = a["ready_min_turns"]
        self.n_filt = self.n_ref = self.n_origin = None
        self.theta_min, self.theta_max = np.full(P, np.inf), np.full(P, -np.inf)
        self.ready = np.zeros(P, dtype=bool)
        self.filter_step = min(dt / es.tilt_filter_s, 1.0)
        self.gate = max(es.k_learning_snr * es.tilt_noise_rad, es.k_learning_min_tilt_rad)
        self.n_hat_ref = np.zeros((P, 2))
        self.count = 0  # samples so far

    def update(self, theta: float, n_true: NDArray, y: NDArray) -> None:
        """One sample: angle ``theta``, true slopes ``n_true`` and measured torque ``y`` (P, 2)."""
        if self.n_filt is None:
            self.n_filt, self.n_ref, self.n_origin = n_true.copy(), n_true.copy(), n_true.copy()
        else:
            self.n_filt = self.n_filt + self.filter_step * (n_true - self.n_filt)
        dn = self.n_filt - self.n_ref
        c2, s2 = np.cos(2.0 * theta), np.sin(2.0 * theta)
        basis = np.stack([np.ones(len(y)), c2, s2], axis=1)
        h = np.concatenate([basis, basis * dn[:, :1], basis * dn[:, 1:]], axis=1)  # (P, 9)
        decay = self.decay
        self.lam *= decay[:, None, None]
        self.lam += h[:, :, None] * h[:, None, :]
        self.eta *= decay[:, None, None]
        self.eta += h[:, :, None] * y[:, None, :]
        self.yy = decay * self.yy + np.sum(y * y, axis=1)
        self.weight = decay * self.weight + 1.0  # the forgotten sample count
        self.dn_square_sum += np.sum((self.n_filt - self.n_origin) ** 2, axis=1)
        self.count += 1
        self.theta_min = np.minimum(self.theta_min, theta)
        self.theta_max = np.maximum(self.theta_max, theta)
        if self.count % self.settings.solve_interval == 0:
            self._refit(dn)

    def _refit(self, dn: NDArray) -> None:
        """Re-anchor Δn (Λ' = T Λ Tᵀ, η' = T η), refit, and latch ready."""
        T = np.broadcast_to(np.eye(9), (len(dn), 9, 9)).copy()
        for i in range(3):
            T[:, 3 + i, i] = -dn[:, 0]
            T[:, 6 + i, i] = -dn[:, 1]
        self.lam = T @ self.lam @ T.transpose(0, 2, 1)
        self.eta = T @ self.eta
        self.p[:, :2] += self.p[:, 2:3] * dn
        self.n_ref = self.n_filt.copy()
        cov_n = self._fit()
        n0 = self.p[:, :2] / self.p[:, 2:3]
        turns_seen = (self.theta_max - self.theta_min) / (2.0 * math.pi)
        norm = np.hypot(n0[:, 0], n0[:, 1])
        perp = np.stack([-n0[:, 1], n0[:, 0]], axis=1) / np.maximum(norm, 1e-300)[:, None]
        var = np.maximum(np.einsum("pi,pij,pj->p", perp, cov_n, perp), 0.0)
        ok = (turns_seen >= self.ready_min_turns) & (norm > 0)
        ok &= np.sqrt(var) / np.maximum(norm, 1e-300) < self.settings.ready_direction_std_rad
        self.ready |= ok
        self.n_hat_ref = n0 - self.n_ref

    def _fit(self) -> NDArray:
        """One batched refit of p; returns the 2 × 2 covariance of n0 = m/K per point."""
        p, lam, eta, es = self.p, self.lam, self.eta, self.settings
        P, nb = p.shape[0], 9
        # Noise from the free fit (model-free), as the full estimator.
        dof = 2.0 * self.weight - 2.0 * nb
        noise = np.full(P, es.torque_noise_Nm)
        enough = dof > 20
        if np.any(enough):
            ridge = 1e-12 * np.maximum(np.trace(lam, axis1=1, axis2=2), 1.0)
            free = np.linalg.solve(lam + ridge[:, None, None] * np.eye(nb), eta)
            ssr = np.maximum(self.yy - np.sum(free * eta, axis=(1, 2)), 0.0)
            fitted = np.maximum(np.sqrt(ssr / np.maximum(dof, 1.0)), 1e-9)
            noise = np.where(enough, fitted, noise)
        # Objective Σ_axes (cᵀΛc − 2 cᵀη)/σ² + |(p − μ)/s|² with c = A p.
        normal = np.einsum("bap,kbj,jaq->kpq", _A, lam, _A) / noise[:, None, None] ** 2
        rhs = np.einsum("bap,kba->kp", _A, eta) / noise[:, None] ** 2
        normal = normal + np.eye(5) / self.prior_std[:, :, None] ** 2 * np.eye(5)
        rhs = rhs + self.prior_mean / self.prior_std**2
        # Not learning K: K stays at its current value (its only information is its prior).
        fixed = ~(np.sqrt(self.dn_square_sum / self.count) > self.gate)
        if np.any(fixed):
            K_now = p[:, 2]
            coupling = normal[:, :, 2] * K_now[:, None]
            rhs = np.where(fixed[:, None], rhs - coupling, rhs)
            nf = normal.copy()
            nf[:, 2, :] = nf[:, :, 2] = 0.0
            nf[:, 2, 2] = 1.0
            normal = np.where(fixed[:, None, None], nf, normal)
            rhs[:, 2] = np.where(fixed, K_now, rhs[:, 2])
        target = np.linalg.solve(normal, rhs[:, :, None])[:, :, 0]
        for _ in range(int(es.gauss_newton_iterations)):
            step = target - p
            tilt_step = np.hypot(step[:, 0], step[:, 1]) / (0.02 * p[:, 2])
            shrink = np.maximum(np.maximum(tilt_step, np.abs(step[:, 2]) / (0.2 * p[:, 2])), 1.0)
            p = p + step / shrink[:, None]
            p[:, 2] = np.maximum(p[:, 2], 0.1 * self.K0)
        cov = np.linalg.inv(normal)
        K = p[:, 2]
        J = np.zeros((P, 2, 3))
        J[:, 0, 0] = J[:, 1, 1] = 1.0 / K
        J[:, :, 2] = -p[:, :2] / K[:, None] ** 2
        self.p = p
        return J @ cov[:, :3, :3] @ J.transpose(0, 2, 1)


class _Controller:
    """The tilt (estimator or admittance) and lateral laws of every point."""

    def __init__(self, a: dict[str, Any], base: AlignConfig) -> None:
        dt = base.runner.dt
        self.gain, self.max_rate = a["tilt_gain_per_s"], np.radians(a["max_tilt_rate_deg_s"])
        self.k_f, self.admittance = a["force_gain_m_per_Ns"], a["admittance"]
        self.adm_gain, self.adm_step = a["admittance_gain"], dt / a["admittance_filter_s"]
        self.max_lateral_speed = base.controller.max_lateral_speed_m_s
        self.torque_lp = np.zeros((len(self.k_f), 3))

    def rate(self, n_true: NDArray, est: _Estimator, tau_meas: NDArray, f_meas: NDArray) -> NDArray:
        """d x_cmd / dt, (P, 4): the commanded tilt and lateral rates."""
        n_hat = n_true + est.n_hat_ref
        mag = np.hypot(n_hat[:, 0], n_hat[:, 1])
        # The tilt to cancel, in slope space: angle atan|n̂| along n̂.
        tilt_error = (np.arctan(mag) / np.maximum(mag, 1e-300))[:, None] * n_hat
        dn_est = -(est.ready[:, None] * tilt_rate(tilt_error, self.gain, self.max_rate))
        # Torque admittance: ω = tilt law on τ_lp ⊥ z_G (gain admittance_gain), dn/dt = (ω_y, −ω_x).
        self.torque_lp += self.adm_step[:, None] * (tau_meas - self.torque_lp)
        n1, n2 = n_true[:, 0], n_true[:, 1]
        zb = np.sqrt(1.0 + n1 * n1 + n2 * n2)
        z = np.stack([n1 / zb, n2 / zb, 1.0 / zb], axis=1)  # z_G alone: x_G, y_G not needed
        torque_perp = self.torque_lp - np.sum(self.torque_lp * z, axis=1)[:, None] * z
        omega = tilt_rate(torque_perp, self.adm_gain, self.max_rate)
        dn_adm = np.stack([omega[:, 1], -omega[:, 0]], axis=1)
        dn_cmd = np.where(self.admittance[:, None], dn_adm, dn_est)
        v = self.k_f[:, None] * f_meas
        vmax, vm = self.max_lateral_speed, np.hypot(v[:, 0], v[:, 1])
        v *= np.where(vm > vmax, vmax / np.maximum(vm, 1e-300), 1.0)[:, None]
        return np.concatenate([dn_cmd, v], axis=1)


def _run_ticks(a: dict[str, Any], base: AlignConfig, ticks: int) -> list:
    """The loop of every point to tick ``ticks``: ``(t, x_true, τ, α)`` every _RECORD_EVERY."""
    dt = base.runner.dt
    turn_rate, k_true = base.controller.turn_rate_rad_s, base.world.contact.k
    K_true = loop_stiffness_Nm(base.world.contact)
    accel, jerk = a["max_acceleration_rad_s2"], a["max_jerk_rad_s3"]
    x_cmd = np.concatenate([a["misalignment"], a["offset_m"]], axis=1) @ M_START.T
    coulomb_lag = a["coulomb_Nm"] / K_true  # rad
    rngs = [np.random.default_rng(seed) for seed in a["seed"]]
    estimator, controller = _Estimator(a, base), _Controller(a, base)
    recorded = []
    for k in range(ticks + 1):
        t = k * dt
        theta = turn_angle(t, turn_rate, accel, jerk)
        if k == 0:
            x_true = x_cmd.copy()  # the full stack's first record: the plant's first solve
        else:
            x_true = np.einsum("pij,pj->pi", compliance_matrix(theta), x_cmd)
        n1, n2 = x_true[:, 0], x_true[:, 1]
        alpha_free = _alpha_star(theta, n1, n2)
        alpha = alpha_free - np.minimum(coulomb_lag, np.maximum(alpha_free, 0.0))
        tau = np.stack(_contact_torque(theta, alpha, n1, n2, K_true), axis=1)  # (P, 3) true
        if k % _RECORD_EVERY == 0:
            recorded.append((t, x_true, tau, alpha))
        if k == ticks:
            break
        j = k % _NOISE_CHUNK
        if j == 0:
            noise = np.stack([rng.standard_normal((_NOISE_CHUNK, 5)) for rng in rngs])
        tau_meas, f_meas = _measure(tau, x_true[:, 2:], noise[:, j], a["bias"], k_true, base)
        estimator.update(theta, x_true[:, :2], tau_meas[:, :2])
        x_cmd = x_cmd + dt * controller.rate(x_true[:, :2], estimator, tau_meas, f_meas)
    return recorded


def reduced_records(
    points: Sequence[dict[str, Any]], base: AlignConfig, *, arrays: dict[str, Any] | None = None
) -> list[ClosedLoopRecord]:
    """The per-point :class:`ClosedLoopRecord` of the reduced loop (truth every
    ``_RECORD_EVERY`` ticks; ``arrays``: the point arrays, when the caller has them)."""
    if not points:
        return []
    check_reduced_config(base)
    a = _point_arrays(points, base) if arrays is None else arrays
    # A point's record ends once its gripper has turned [runner] turns; the loop runs to the last.
    end_ticks = _turn_end_ticks(base, a["max_acceleration_rad_s2"], a["max_jerk_rad_s3"])
    recorded = _run_ticks(a, base, int(end_ticks.max()))
    rec_t, rec_x, rec_tau, rec_alpha = (np.array(column) for column in zip(*recorded, strict=True))
    lateral = 2.0 * base.world.contact.k * np.hypot(rec_x[..., 2], rec_x[..., 3])
    records = []
    for i, end in enumerate(end_ticks // _RECORD_EVERY + 1):
        n_i = rec_x[:end, i, :2]
        records.append(
            ClosedLoopRecord(
                t=rec_t[:end],
                n_true=n_i,
                tilt_true_rad=np.arctan(np.hypot(n_i[:, 0], n_i[:, 1])),
                lateral_force_N=lateral[:end, i],
                tau_valve=rec_tau[:end, i],
                theta_valve=rec_alpha[:end, i],
                q=np.zeros((end, 0)),
                q_lower=np.zeros(0),
                q_upper=np.zeros(0),
                qp_ok=np.ones(end, dtype=bool),
            )
        )
    return records
