"""The least squares of the F/T calibration (docs/ft_calibration.md, "Fit, standard errors,
identifiability").

``none`` / ``known`` rows give a linear fit per axis, ``raw_j − (gain_j ref_j + bias_j)``;
``magnitude`` rows, ``‖diag(gain)⁻¹ (raw − bias)‖ − f_ref_norm``, couple the force axes into
one fit. Gauss–Newton with backtracking from each start, weighted by each residual group's
noise from a first unweighted fit; standard errors ``s² (JᵀWJ)⁻¹``. Steps stay in the
directions of the scaled parameters (bias / median load, gain) that the data *determine* (a unit
step changes the residuals per row by more than ``noise_factor`` noise levels); a parameter the
others could bias by its standard error is ``not_identifiable``, with a NaN standard error.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from align_ctrl.ft_samples import AXES, FORCE_AXES, FTCalibrationError, FTSamples

NOISE_FACTOR = 3.0  # identifiability threshold, in residual rms per row (see module docstring)
MAX_FIT_SECONDS = 60.0  # every fit ends by then (docs/ft_calibration.md, "What is refused")
_PRIOR_DEVIATION = 0.1  # plausible |deviation| from nominal, scaled units (10 % load, gain 0.1)
_MIN_GROUP_ROWS = 5  # smaller residual groups use the pooled noise level
_MAX_ITERATIONS = 100

Array = NDArray[np.float64]
Ints = NDArray[np.int64]
Model = Callable[[Array], tuple[Array, Array]]


@dataclass
class Problem:
    """Residuals ``r(p)`` (N or N·m) with Jacobian: ``groups`` labels each residual's noise
    group, ``scale`` gives comparable units, ``starts`` are tried in order of preference."""

    label: str
    half: str  # "force" or "torque": the residual rms it counts in
    names: tuple[str, ...]
    model: Model
    groups: Ints
    scale: Array
    starts: list[Array]
    apart: frozenset[int] = frozenset()  # groups that never share a pooled noise level


@dataclass
class Solution:
    p: Array
    std: Array
    residual: Array
    not_identifiable: tuple[str, ...]


def _cost(r: Array, w: Array) -> float:
    value = float(np.sum(w * r * r))
    return value if math.isfinite(value) else math.inf


def _determined(problem: Problem, J: Array, threshold: float) -> Array:
    """Orthonormal basis (scaled parameters, columns) of the directions the data determine:
    eigenvectors of the group-averaged information above ``threshold`` (N², (N·m)²)."""
    Js = J * problem.scale
    info = np.zeros((Js.shape[1], Js.shape[1]))
    for group in np.unique(problem.groups):
        mask = problem.groups == group
        info += Js[mask].T @ Js[mask] / mask.sum()
    eigenvalues, vectors = np.linalg.eigh(info)
    top = float(eigenvalues.max(initial=0.0))
    if not top > 0.0:
        return np.zeros((Js.shape[1], 0))
    return vectors[:, eigenvalues > max(threshold, 1e-14 * top)]


def _gauss_newton(
    problem: Problem, p: Array, w: Array, threshold: float | None, deadline: float
) -> tuple[Array, bool]:
    """Minimise ``Σ w r²`` by Gauss–Newton with backtracking; (p, converged). With a
    ``threshold`` steps stay in :func:`_determined`'s span. Bounded by :data:`_MAX_ITERATIONS`
    and ``deadline``; residuals that overflow are an error, never handed to LAPACK."""
    sw = np.sqrt(w)
    r, J = problem.model(p)
    cost = _cost(r, w)
    if not (math.isfinite(cost) and np.all(np.isfinite(J))):
        raise FTCalibrationError(
            f"{problem.label}: the residuals overflow at the start of the fit. Fix: check the"
            " units (N, N·m) and the readings"
        )
    for _ in range(_MAX_ITERATIONS):
        if time.monotonic() > deadline:
            raise FTCalibrationError(
                f"{problem.label}: the fit did not finish in {MAX_FIT_SECONDS:g} s. Fix: average"
                " or decimate the recording"
            )
        A = J * problem.scale * sw[:, None]
        if threshold is None:
            step = np.linalg.lstsq(A, -sw * r, rcond=1e-12)[0]
        else:
            basis = _determined(problem, J, threshold)
            if basis.shape[1] == 0:
                return p, True
            step = basis @ np.linalg.lstsq(A @ basis, -sw * r, rcond=1e-12)[0]
        t = 1.0
        while True:
            trial = p + t * step * problem.scale
            r_trial, J_trial = problem.model(trial)
            trial_cost = _cost(r_trial, w)
            if trial_cost <= cost:
                break
            t *= 0.5
            if t < 1e-12:
                return p, True  # no descent left along the Gauss–Newton direction
        decrease = cost - trial_cost
        p, r, J, cost = trial, r_trial, J_trial, trial_cost
        small_step = float(np.max(np.abs(t * step), initial=0.0)) < 1e-12
        if small_step or decrease <= 1e-13 * cost or cost == 0.0:
            return p, True
    return p, False


def _noise(r: Array, groups: Ints, n_par: int, apart: frozenset[int]) -> tuple[Array, float]:
    """Weights ``1/σ²`` per residual group and the largest ``σ`` (``σ_g² = RSS_g / n_g · N /
    (N − p)``); groups within a factor 3 of each other, or of fewer than 5 rows, share a
    pooled value; those in ``apart`` keep their own."""
    dof = r.size - n_par
    correction = r.size / dof if dof > 0 else 1.0
    pooled = float(np.mean(r * r)) * correction
    w = np.ones_like(r)
    if not pooled > 0.0:
        return w, 0.0
    masks = [groups == group for group in np.unique(groups)]
    clusters = [[m for m in masks if m.sum() < _MIN_GROUP_ROWS]]  # pooled value
    shared: list[NDArray[np.bool_]] = []  # current run of similar groups
    floor = 0.0
    large = [m for m in masks if m.sum() >= _MIN_GROUP_ROWS]
    for m in sorted(large, key=lambda m: float(np.mean(r[m] ** 2))):
        variance = float(np.mean(r[m] ** 2))
        if int(groups[m][0]) in apart:
            clusters.append([m])
        elif shared and variance <= 3.0 * floor:
            shared.append(m)
        else:
            shared, floor = [m], variance
            clusters.append(shared)
    largest = 0.0
    for k, cluster in enumerate(clusters):
        if not cluster:
            continue
        mask = np.logical_or.reduce(cluster)
        variance = pooled if k == 0 else float(np.mean(r[mask] ** 2)) * correction
        variance = max(variance, 1e-12 * pooled)
        w[mask] = 1.0 / variance
        largest = max(largest, math.sqrt(variance))
    return w, largest


def _solve(problem: Problem, noise_factor: float, deadline: float) -> Solution:
    """Unconstrained fits give the noise levels; weighted fits in the determined subspace from
    every start follow (module docstring); parameters the undetermined directions could bias by
    a standard error (deviations up to ``_PRIOR_DEVIATION``) get a NaN standard error."""
    n_par = len(problem.names)
    ones = np.ones(problem.groups.size)
    loose = [
        _gauss_newton(problem, start.copy(), ones, None, deadline)[0] for start in problem.starts
    ]
    best = min(loose, key=lambda p: _cost(problem.model(p)[0], ones))
    w, noise = _noise(problem.model(best)[0], problem.groups, n_par, problem.apart)
    threshold = (noise_factor * noise) ** 2
    fits = [
        _gauss_newton(problem, start.copy(), w, threshold, deadline) for start in problem.starts
    ]
    costs = [_cost(problem.model(p)[0], w) for p, _ in fits]
    # weighted costs are χ² when the noise is known; noise-free data leave no tolerance
    worst = min(costs) * (1.0 + 1e-9) + (noise_factor**2 if noise > 0.0 else 0.0)
    p, converged = next(fit for fit, cost in zip(fits, costs, strict=True) if cost <= worst)
    if not converged:
        raise FTCalibrationError(
            f"{problem.label}: the fit did not converge in {_MAX_ITERATIONS} iterations. "
            "Fix: check the units (N, N·m) and that f_ref_norm is the magnitude of the load"
        )
    r, J = problem.model(p)
    basis = _determined(problem, J, threshold)
    rank = basis.shape[1]
    dof = r.size - rank
    if rank and dof < 1:
        raise FTCalibrationError(
            f"too few rows for {problem.label}: {r.size} residual(s) for {rank} determined "
            f"parameter(s); a standard error needs at least {rank + 1}. Fix: add no-load "
            "(load = none) or known-load rows"
        )
    std = np.zeros(n_par)
    if rank:
        A = (J * problem.scale * np.sqrt(w)[:, None]) @ basis
        cov = basis @ np.linalg.pinv(A.T @ A) @ basis.T * (_cost(r, w) / dof)
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None)) * problem.scale
    undetermined = np.sqrt(np.clip(1.0 - np.sum(basis**2, axis=1), 0.0, None))
    held = (undetermined > 1e-7) & (undetermined * _PRIOR_DEVIATION * problem.scale >= std)
    std[held] = np.nan
    held_names = tuple(name for name, h in zip(problem.names, held, strict=True) if h)
    return Solution(p, std, r, held_names)


def load_scale(values: Array) -> float:
    """Median load magnitude (N or N·m) over loaded rows; 1 when there is none."""
    values = values[np.isfinite(values) & (values > 0.0)]
    return float(np.median(values)) if values.size else 1.0


def linear_axis(axis: str, raw: Array, ref: Array, kind: Ints, load_scale: float) -> Problem:
    """``raw = gain · ref + bias`` on one axis (``ref = 0`` on no-load rows)."""

    def model(p: Array) -> tuple[Array, Array]:
        r = raw - (p[1] * ref + p[0])
        return r, np.column_stack([-np.ones_like(ref), -ref])

    return Problem(
        label=f"axis {axis}",
        half="force" if axis in FORCE_AXES else "torque",
        names=(f"bias_{axis}", f"gain_{axis}"),
        model=model,
        groups=kind,
        scale=np.array([load_scale, 1.0]),
        starts=[np.array([0.0, 1.0])],
    )


def force_joint(
    raw_lin: Array, ref_lin: Array, kind_lin: Ints, raw_mag: Array, f_norm: Array, load_scale: float
) -> Problem:
    """The force axes together, p = (bias_f…, gain_f…): linear rows plus magnitude rows
    ``‖y‖ − |f|``, ``y = (raw − bias)/gain`` (∂/∂bias_j = −y_j/(gain_j ‖y‖), ∂/∂gain_j = y_j ×
    that)."""
    n_lin, n_mag = raw_lin.shape[0], raw_mag.shape[0]

    def model(p: Array) -> tuple[Array, Array]:
        bias, gain = p[:3], p[3:]
        J = np.zeros((3 * n_lin + n_mag, 6))
        r_lin = raw_lin - (gain * ref_lin + bias)
        for j in range(3):
            rows = slice(j * n_lin, (j + 1) * n_lin)
            J[rows, j] = -1.0
            J[rows, 3 + j] = -ref_lin[:, j]
        y = (raw_mag - bias) / gain
        norm = np.linalg.norm(y, axis=1)
        safe = np.maximum(norm, 1e-300)[:, None]
        J[3 * n_lin :, :3] = -y / (gain * safe)
        J[3 * n_lin :, 3:] = -(y**2) / (gain * safe)
        return np.concatenate([r_lin.T.ravel(), norm - f_norm]), J

    groups = np.concatenate([kind_lin + 2 * j for j in range(3)] + [np.full(n_mag, 6)])
    starts = [np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])]  # nominal
    none_rows = raw_lin[kind_lin == 0]
    if none_rows.shape[0]:  # the static range already gives the biases: start there
        starts.insert(0, np.concatenate([none_rows.mean(axis=0), np.ones(3)]))
    ellipsoid = _ellipsoid_start(raw_mag, f_norm)
    if ellipsoid is not None:
        starts.append(ellipsoid)
    return Problem(
        label="force axes (fx, fy, fz)",
        half="force",
        names=tuple(f"bias_{a}" for a in FORCE_AXES) + tuple(f"gain_{a}" for a in FORCE_AXES),
        model=model,
        groups=groups,
        scale=np.array([load_scale] * 3 + [1.0] * 3),
        starts=starts,
        apart=frozenset({6}),  # magnitude residuals: noise along the load, not per axis
    )


def _ellipsoid_start(raw: Array, f_norm: Array) -> Array | None:
    """Start from the linear fit ``Σ a_j x_j² + c_j x_j + d = |f|²`` (``a_j = 1/gain_j²``,
    ``c_j = −2 bias_j/gain_j²``); None when it gives no ellipsoid."""
    if raw.shape[0] < 7:
        return None
    with np.errstate(over="ignore"):
        design = np.column_stack([raw**2, raw, np.ones(raw.shape[0])])
        target = f_norm**2
    if not (np.all(np.isfinite(design)) and np.all(np.isfinite(target))):
        return None  # never hand LAPACK an overflow (it may not return)
    coef = np.linalg.lstsq(design, target, rcond=1e-12)[0]
    a, c = coef[:3], coef[3:6]
    if not np.all(np.isfinite(coef)) or np.any(a <= 0.0):
        return None
    gain = 1.0 / np.sqrt(a)
    if np.any(gain < 1e-3) or np.any(gain > 1e3):
        return None
    return np.concatenate([-c / (2.0 * a), gain])


def axis_problems(samples: FTSamples) -> tuple[list[Problem], list[str]]:
    """The fits ``samples`` pose (the force axes jointly when there are ``magnitude`` rows,
    else one per axis), and the parameters no row constrains."""
    none, known, magnitude = (samples.rows(kind) for kind in ("none", "known", "magnitude"))
    linear = none | known
    raw, ref = samples.wrench_raw, np.where(known[:, None], samples.wrench_ref, 0.0)
    kind = known[linear].astype(np.int64)  # group 0: no-load rows, 1: known-load rows
    f_norm = samples.f_ref_norm[magnitude]
    force_scale = load_scale(np.concatenate([np.linalg.norm(ref[known, :3], axis=1), f_norm]))
    torque_scale = load_scale(np.linalg.norm(ref[known, 3:], axis=1))
    problems, held = [], []
    if magnitude.any():
        lin = (raw[linear, :3], ref[linear, :3], kind)
        problems.append(force_joint(*lin, raw[magnitude, :3], f_norm, force_scale))
    for j, axis in enumerate(AXES):
        force = axis in FORCE_AXES
        if force and magnitude.any():
            continue
        if not linear.any():
            held += [f"bias_{axis}", f"gain_{axis}"]
            continue
        scale = force_scale if force else torque_scale
        problems.append(linear_axis(axis, raw[linear, j], ref[linear, j], kind, scale))
    return problems, held


def solve_all(problems: list[Problem], noise_factor: float) -> list[Solution]:
    """Each problem's solution (:func:`_solve`), all of them within :data:`MAX_FIT_SECONDS`."""
    deadline = time.monotonic() + MAX_FIT_SECONDS
    solutions = []
    for problem in problems:
        try:
            solutions.append(_solve(problem, noise_factor, deadline))
        except np.linalg.LinAlgError as error:
            raise FTCalibrationError(
                f"{problem.label}: the least-squares solve failed ({error}). Fix: check the"
                " units (N, N·m) and the readings"
            ) from None
    return solutions
