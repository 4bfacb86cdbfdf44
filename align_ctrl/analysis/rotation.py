"""The torque's dominant frequency, in θ (the order) and in time (method: docs/analysis.md)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.analysis.errors import AnalysisError, where_sample

# Paper Fig. 7: θ = θ0 + {0, π/4, π/2, 3π/4, π}; τ(θ0 + π) = τ(θ0) closes the first loop.
CHECKPOINT_OFFSETS_RAD = (0.0, 0.25 * math.pi, 0.5 * math.pi, 0.75 * math.pi, math.pi)
CHECKPOINT_LABELS = ("θ0", "θ0 + π/4", "θ0 + π/2", "θ0 + 3π/4", "θ0 + π")
# Below 3/4 turn (1.5 torque periods) a dominant frequency is not meaningful.
MIN_TURNS_FOR_FREQUENCY = 0.75
_ZERO_PAD = 8  # spectrum length / samples for the coarse peak search
_GOLDEN_STEPS = 60


def _sinusoid_power(x: NDArray, y: NDArray, freq: float) -> float:
    """Power of ``y`` (N, C) explained by a constant plus a sinusoid of ``freq`` in ``x``."""
    phase = 2.0 * math.pi * freq * x
    basis = np.stack([np.cos(phase), np.sin(phase), np.ones_like(x)], axis=1)
    q, _ = np.linalg.qr(basis)
    return float(np.sum((q.T @ y) ** 2))


def dominant_frequency(x: ArrayLike, y: ArrayLike) -> float:
    """Dominant frequency of ``y`` (N,) or (N, C), channels' powers added, on the uniform grid
    ``x`` (cycles per unit of x), at least one cycle over the record (not the mean or drift)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if y.ndim == 1:
        y = y[:, None]
    if x.ndim != 1 or y.shape[0] != x.size or x.size < 8:
        raise AnalysisError(f"need x (N,) and y (N, C) with N >= 8; got {x.shape}, {y.shape}")
    step = (x[-1] - x[0]) / (x.size - 1)
    if not step > 0.0 or not np.allclose(np.diff(x), step, rtol=1e-6, atol=0.0):
        raise AnalysisError("x must be a uniform, increasing grid")
    span = x[-1] - x[0]
    y = y - y.mean(axis=0)
    length = 1 << math.ceil(math.log2(_ZERO_PAD * x.size))
    power = np.sum(np.abs(np.fft.rfft(y, n=length, axis=0)) ** 2, axis=1)
    freqs = np.fft.rfftfreq(length, d=step)
    floor = 1.0 / span
    allowed = freqs >= floor
    if not np.any(allowed):
        raise AnalysisError("the record is too short for any frequency above the floor")
    k = int(np.flatnonzero(allowed)[np.argmax(power[allowed])])
    bin_width = freqs[1]
    lo = max(freqs[k] - 2.0 * bin_width, 0.5 * floor)
    hi = min(freqs[k] + 2.0 * bin_width, freqs[-1])
    ratio = 0.5 * (math.sqrt(5.0) - 1.0)
    a, b = lo + (1 - ratio) * (hi - lo), lo + ratio * (hi - lo)
    pa, pb = _sinusoid_power(x, y, a), _sinusoid_power(x, y, b)
    for _ in range(_GOLDEN_STEPS):
        if pa >= pb:
            hi, b, pb = b, a, pa
            a = lo + (1 - ratio) * (hi - lo)
            pa = _sinusoid_power(x, y, a)
        else:
            lo, a, pa = a, b, pb
            b = lo + ratio * (hi - lo)
            pb = _sinusoid_power(x, y, b)
    return 0.5 * (lo + hi)


def frequency_ratio(theta: ArrayLike, tau_xy_valve: ArrayLike) -> float:
    """Dominant order of τ_x, τ_y (N, 2) in θ (rad, strictly monotonic): torque cycles per
    turn, whatever the speed profile and whether the turns are whole."""
    th = np.asarray(theta, dtype=float)
    if th.size < 2:
        raise AnalysisError("theta needs at least 2 samples")
    steps = np.diff(th)
    bad = np.flatnonzero((1.0 if th[-1] >= th[0] else -1.0) * steps <= 0.0)
    if bad.size:
        k = int(bad[0]) + 1
        raise AnalysisError(
            f"{where_sample(k)}, column 'theta': θ is not strictly monotonic"
            f" (Δθ = {steps[k - 1]:.3g} rad); trim it to one direction of turn"
        )
    return order_in_theta(np.abs(th - th[0]), np.asarray(tau_xy_valve, dtype=float))


def order_in_theta(progress: NDArray, tau: NDArray) -> float:
    """:func:`frequency_ratio` of a non-decreasing ``progress`` |θ − θ0| (rad)."""
    grid = np.linspace(0.0, progress[-1], progress.size)
    resampled = np.stack([np.interp(grid, progress, tau[:, i]) for i in range(tau.shape[1])], 1)
    return dominant_frequency(grid / (2.0 * math.pi), resampled)


def torque_frequency_hz(t: ArrayLike, tau_xy_valve: ArrayLike) -> float:
    """Dominant frequency of τ_x, τ_y in time, Hz (uniform resampling of ``t``, mean removed)."""
    t = np.asarray(t, dtype=float)
    tau = np.asarray(tau_xy_valve, dtype=float)
    grid = np.linspace(t[0], t[-1], t.size)
    resampled = np.stack([np.interp(grid, t, tau[:, i]) for i in range(tau.shape[1])], 1)
    return dominant_frequency(grid, resampled)
