"""Analysis of a recorded valve turn (paper Sec. III-B, eqs. 12-15, Figs. 6-7).

Input is a :class:`~align_ctrl.runfile.RunRecord`: the samples of *one contact phase* (the file
should start after the grasp and end before the release). Output of :func:`analyze_run` is a
JSON-ready dict; keys are listed in docs/analysis.md. Everything is SI and radians except keys
ending in ``_deg``.

The kinematic misalignment, and what we found about eqs. (14)-(15)
------------------------------------------------------------------
Eq. (2) defines the misalignment by ``z_G ∝ (n1, n2, 1)``, so ``n = (z_x/z_z, z_y/z_z)`` for a
measured axis ``z_G``. That ratio is the same for ``z_G`` and ``−z_G``: it describes the axis
*line*, which is all the contact model depends on (the torque is a function of the gripper
plane, and the plane of ``z_G`` and ``−z_G`` is the same). The paper multiplies the ratio by
``sgn(z_z)`` (eqs. 14-15), i.e. computes ``(z_x, z_y)/|z_z|``. That agrees with the ratio when
``z_z > 0`` and returns ``−n`` when ``z_z < 0`` — exactly the case of a tool frame whose z axis
points into the valve (common for arm flanges) or a sensor mounted upside down. The flipped
arrow is still tangent to the loop at the origin, so Fig. 6 cannot reveal the flip, but it then
points the wrong way: the loop lies on the side of ``n`` rotated by −90° (docs/model.md), and a
controller that acts on ``−n`` doubles the misalignment. We therefore use the plain ratio
(:func:`n_tilde_from_z_gripper`); the printed form is kept as :func:`n_tilde_printed` for
comparison only.

Frequency ratio by order analysis
---------------------------------
The torque is periodic in the gripper angle: ``τ(α + π) = τ(α)`` and ``θ*(α + π) = θ*(α) + π``,
so τ is a function of θ with period π whatever the speed profile. :func:`frequency_ratio`
resamples τ_x, τ_y uniformly in θ, removes the mean and finds the dominant order (cycles per
turn): the peak of a zero-padded spectrum, refined by maximising the power of a least-squares
sinusoid (plus constant) fitted at a free frequency. This is the maximum-likelihood frequency
of a single tone in white noise and needs no integer number of turns. The same estimator on a
uniform time grid gives ``torque_frequency_hz``; their ratio to ``rotation_frequency_hz`` equals
the order only at constant speed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.estimator import EstimatorSettings, TangencyEstimator, WrenchSample
from align_ctrl.model import ValveContact
from align_ctrl.runfile import RunRecord

__all__ = [
    "CHECKPOINT_LABELS",
    "CHECKPOINT_OFFSETS_RAD",
    "MAX_TILT_RAD",
    "MIN_TURNS_FOR_FREQUENCY",
    "AnalysisError",
    "analyze_run",
    "checkpoints",
    "dominant_frequency",
    "draw_analysis",
    "frequency_ratio",
    "n_hat_kinematic",
    "n_tilde_from_z_gripper",
    "n_tilde_printed",
    "rotation_direction",
    "torque_estimate",
    "torque_frequency_hz",
    "turns",
]

# Paper Fig. 7: θ = θ0 + {0, π/4, π/2, 3π/4, π}; τ(θ0 + π) = τ(θ0) closes the first loop.
CHECKPOINT_OFFSETS_RAD = (0.0, 0.25 * math.pi, 0.5 * math.pi, 0.75 * math.pi, math.pi)
CHECKPOINT_LABELS = ("θ0", "θ0 + π/4", "θ0 + π/2", "θ0 + 3π/4", "θ0 + π")
# A gripper axis tilted more than this from z_V is a frame error, not a misalignment.
MAX_TILT_RAD = math.radians(60.0)
# Below 3/4 turn (1.5 torque periods) a dominant frequency is not meaningful.
MIN_TURNS_FOR_FREQUENCY = 0.75
_ZERO_PAD = 8  # spectrum length / samples for the coarse peak search
_GOLDEN_STEPS = 60


class AnalysisError(ValueError):
    """The record cannot be analysed as one valve turn; the message says why and where."""


# -- kinematic misalignment (eqs. 12-15) ---------------------------------------------------------


def _z_array(z_gripper_valve: ArrayLike) -> NDArray[np.float64]:
    z = np.asarray(z_gripper_valve, dtype=float)
    if z.shape[-1:] != (3,):
        raise AnalysisError(f"z_gripper_valve must have shape (..., 3); got {z.shape}")
    if not np.all(np.isfinite(z)):
        raise AnalysisError("z_gripper_valve has non-finite values; repair or drop those samples")
    return z


def n_tilde_from_z_gripper(z_gripper_valve: ArrayLike) -> NDArray[np.float64]:
    """Per-sample misalignment ñ = (z_x/z_z, z_y/z_z) from the gripper axis z_G in {V}.

    Eq. (2) inverted; the same for ``z_G`` and ``−z_G`` (one axis line), see the module
    docstring for why the paper's ``sgn(z_z)`` factor is left out. ``z_G`` need not be
    normalised. Shape ``z.shape[:-1] + (2,)``, dimensionless (tangent of the tilt).

    Raises:
        AnalysisError: a sample is tilted more than :data:`MAX_TILT_RAD` from z_V, which
            means z_G is not expressed in the valve frame.
    """
    z = _z_array(z_gripper_valve)
    norm = np.linalg.norm(z, axis=-1)
    cos_tilt = np.abs(z[..., 2]) / np.where(norm > 0.0, norm, 1.0)
    bad = ~(cos_tilt >= math.cos(MAX_TILT_RAD))
    if np.any(bad):
        k = int(np.flatnonzero(bad.ravel())[0])
        tilt = math.degrees(math.acos(min(1.0, float(cos_tilt.ravel()[k]))))
        raise AnalysisError(
            f"z_G at sample {k} is {tilt:.1f}° from the valve axis (limit"
            f" {math.degrees(MAX_TILT_RAD):.0f}°): z_G must be the gripper axis in {{V}}"
        )
    return z[..., :2] / z[..., 2:3]


def n_tilde_printed(z_gripper_valve: ArrayLike) -> NDArray[np.float64]:
    """Eqs. (14)-(15) as printed, ``sgn(z_z) (z_x, z_y)/z_z``; for comparison only.

    Equal to :func:`n_tilde_from_z_gripper` when ``z_z > 0``, its negative when ``z_z < 0``.
    """
    z = _z_array(z_gripper_valve)
    return np.sign(z[..., 2:3]) * z[..., :2] / z[..., 2:3]


def n_hat_kinematic(z_gripper_valve: ArrayLike, t: ArrayLike | None = None) -> NDArray[np.float64]:
    """n̂: the average of ñ over the contact phase, shape (2,).

    With sample times ``t`` (s) the average is over time (trapezoidal weights), which differs
    from the sample mean only for non-uniform sampling.
    """
    n_tilde = n_tilde_from_z_gripper(z_gripper_valve).reshape(-1, 2)
    if t is None:
        return n_tilde.mean(axis=0)
    t = np.asarray(t, dtype=float)
    if t.shape != (n_tilde.shape[0],):
        raise AnalysisError(f"t must have shape ({n_tilde.shape[0]},); got {t.shape}")
    if t.size < 2:
        return n_tilde.mean(axis=0)
    weights = np.zeros_like(t)
    dt = np.diff(t)
    weights[:-1] += 0.5 * dt
    weights[1:] += 0.5 * dt
    return weights @ n_tilde / weights.sum()


# -- rotation --------------------------------------------------------------------------------


def turns(theta: ArrayLike) -> float:
    """Signed number of gripper turns ``(θ_end − θ_start)/(2π)``; positive for increasing θ."""
    th = np.asarray(theta, dtype=float)
    return float((th[-1] - th[0]) / (2.0 * math.pi))


def rotation_direction(theta: ArrayLike, t: ArrayLike | None = None) -> int:
    """+1 or −1 if θ is strictly monotonic, else raise :class:`AnalysisError` naming the sample."""
    th = np.asarray(theta, dtype=float)
    if th.size < 2:
        raise AnalysisError("theta needs at least 2 samples")
    steps = np.diff(th)
    direction = 1 if th[-1] >= th[0] else -1
    bad = np.flatnonzero(direction * steps <= 0.0)
    if bad.size:
        k = int(bad[0]) + 1
        when = f", t = {float(np.asarray(t)[k]):.6g} s" if t is not None else ""
        raise AnalysisError(
            f"data row {k + 1} (sample {k}{when}), column 'theta': θ is not strictly"
            f" monotonic, it {'goes back' if direction * steps[k - 1] < 0 else 'stands still'}"
            f" (Δθ = {steps[k - 1]:.3g} rad) during a turn of the other sense; trim the file to"
            " one direction of rotation"
        )
    return direction


# -- spectra -----------------------------------------------------------------------------------


def _sinusoid_power(x: NDArray, y: NDArray, freq: float) -> float:
    """Power of ``y`` (N, C) explained by a constant plus a sinusoid of ``freq`` in ``x``."""
    phase = 2.0 * math.pi * freq * x
    basis = np.stack([np.cos(phase), np.sin(phase), np.ones_like(x)], axis=1)
    q, _ = np.linalg.qr(basis)
    return float(np.sum((q.T @ y) ** 2))


def dominant_frequency(x: ArrayLike, y: ArrayLike, min_frequency: float | None = None) -> float:
    """Dominant frequency of ``y`` sampled on the uniform grid ``x`` (cycles per unit of x).

    ``y`` is (N,) or (N, C); the channels' powers add (τ_x and τ_y together). Zero-padded
    periodogram for the peak, then a golden-section search of the least-squares sinusoid power
    within ±2 padded bins. ``min_frequency`` (default: one cycle over the record) keeps the
    search away from the mean and slow drift.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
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
    floor = 1.0 / span if min_frequency is None else float(min_frequency)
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
    """Dominant order of τ_x, τ_y in the θ domain: torque cycles per gripper turn.

    ``theta`` (rad, strictly monotonic) and ``tau_xy_valve`` (N, 2) in N·m; the mean is
    removed. Independent of the speed profile and of whether the turns are whole.
    """
    th = np.asarray(theta, dtype=float)
    tau = np.asarray(tau_xy_valve, dtype=float)
    direction = rotation_direction(th)
    progress = direction * (th - th[0])  # increasing, rad
    grid = np.linspace(0.0, progress[-1], th.size)
    resampled = np.stack([np.interp(grid, progress, tau[:, i]) for i in range(tau.shape[1])], 1)
    return dominant_frequency(grid / (2.0 * math.pi), resampled)


def torque_frequency_hz(t: ArrayLike, tau_xy_valve: ArrayLike) -> float:
    """Dominant frequency of τ_x, τ_y in time, Hz (uniform resampling of ``t``, mean removed)."""
    t = np.asarray(t, dtype=float)
    tau = np.asarray(tau_xy_valve, dtype=float)
    grid = np.linspace(t[0], t[-1], t.size)
    resampled = np.stack([np.interp(grid, t, tau[:, i]) for i in range(tau.shape[1])], 1)
    return dominant_frequency(grid, resampled)


# -- checkpoints (Fig. 7) ----------------------------------------------------------------------


def checkpoints(record: RunRecord) -> list[dict[str, Any]]:
    """Where θ reaches θ0 + {0, π/4, π/2, 3π/4, π} (in the direction of rotation).

    Each entry: ``label``, ``offset_rad``, ``theta_rad`` (target), ``index`` (first sample at
    or past the target), ``t_s`` and ``tau_xy_Nm`` (linearly interpolated at the target);
    ``None`` for targets the run never reaches.
    """
    direction = rotation_direction(record.theta, record.t)
    progress = direction * (record.theta - record.theta[0])
    marks = []
    for label, offset in zip(CHECKPOINT_LABELS, CHECKPOINT_OFFSETS_RAD, strict=True):
        entry: dict[str, Any] = {
            "label": label,
            "offset_rad": offset,
            "theta_rad": float(record.theta[0] + direction * offset),
            "index": None,
            "t_s": None,
            "tau_xy_Nm": None,
        }
        if offset <= progress[-1]:
            entry["index"] = int(np.searchsorted(progress, offset, side="left"))
            entry["t_s"] = float(np.interp(offset, progress, record.t))
            entry["tau_xy_Nm"] = [
                float(np.interp(offset, progress, record.tau_valve[:, i])) for i in (0, 1)
            ]
        marks.append(entry)
    return marks


# -- the whole analysis --------------------------------------------------------------------------


def _floats(values: ArrayLike) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=float).ravel()]


def torque_estimate(
    record: RunRecord, model: ValveContact, settings: EstimatorSettings
) -> dict[str, Any]:
    """Run the online :class:`~align_ctrl.estimator.TangencyEstimator` over the record.

    ``model`` and ``settings`` are the controller's beliefs and the estimator's tuning
    (``config.contact.to_model()``, ``config.estimator.to_settings()``; no defaults here).
    The run file's z_G is in the valve frame, so the valve frame stands in for the base frame
    (``R_base_sensor = I``). ``turns_to_ready`` is the gripper rotation (turns) after which
    the estimate first reported ``ready``, checked at every refit.
    """
    estimator = TangencyEstimator(settings, model=model)
    wrench = np.hstack([record.force_valve, record.tau_valve])
    z = record.z_gripper_valve
    every = estimator.settings.solve_interval
    turns_to_ready = None
    for i in range(record.samples):
        estimator.update(
            WrenchSample(record.t[i], wrench[i], record.theta[i], None if z is None else z[i])
        )
        if turns_to_ready is None and (i + 1) % every == 0 and estimator.estimate().ready:
            turns_to_ready = abs(float(record.theta[i] - record.theta[0])) / (2.0 * math.pi)
    e = estimator.estimate()
    std = np.sqrt(np.diag(e.n_cov))
    return {
        "n_hat_torque": _floats(e.n_valve),
        "n_hat_torque_std": _floats(std),
        "n_hat_torque_cov": [_floats(row) for row in e.n_cov],
        "misalignment_torque_deg": {
            "magnitude": math.degrees(e.tilt_rad),
            "direction": math.degrees(e.direction_rad),
            "direction_std": math.degrees(e.direction_std_rad),
        },
        "torque_bias_Nm": _floats(e.bias_torque_xy_Nm),
        "torque_bias_std_Nm": _floats(e.bias_torque_xy_std_Nm),
        "torque_scale_Nm": e.torque_scale_Nm,
        "torque_scale_std_Nm": e.torque_scale_std_Nm,
        "k_observable": e.k_observable,
        "torque_noise_std_Nm": e.noise_std_Nm,
        "torque_estimate_ready": e.ready,
        "turns_to_ready": turns_to_ready,
        "residual_alarm": e.alarm,
        "residual_alarm_reason": e.alarm_reason or None,
    }


def analyze_run(
    record: RunRecord, model: ValveContact, settings: EstimatorSettings
) -> dict[str, Any]:
    """Analyse one valve turn; a JSON-serialisable dict (keys in docs/analysis.md).

    ``model`` (``config.contact.to_model()``) supplies the torque scale for the predicted loop
    size and the estimator's model; ``settings`` (``config.estimator.to_settings()``) tune the
    torque estimate. Neither has a default here. Keys that cannot be computed are ``None``
    and a line in ``warnings`` says why. Raises :class:`AnalysisError` for fewer than 8
    samples, a ``t`` that does not increase or a θ that is not strictly monotonic.
    """
    t, theta, tau = record.t, record.theta, record.tau_valve
    if record.samples < 8:
        raise AnalysisError(f"a run needs at least 8 samples; this one has {record.samples}")
    back = np.flatnonzero(np.diff(t) <= 0.0)
    if back.size:
        k = int(back[0]) + 1
        raise AnalysisError(
            f"data row {k + 1} (sample {k}), column 't': t must be strictly increasing"
        )
    rotation_direction(theta, t)
    warnings: list[str] = []
    duration = float(t[-1] - t[0])
    n_turns = turns(theta)
    rotation_hz = abs(n_turns) / duration
    tau_xy = tau[:, :2]

    ratio = torque_hz = None
    if abs(n_turns) >= MIN_TURNS_FOR_FREQUENCY:
        ratio = frequency_ratio(theta, tau_xy)
        torque_hz = torque_frequency_hz(t, tau_xy)
    else:
        warnings.append(
            f"only {abs(n_turns):.3f} turns: frequency_ratio and torque_frequency_hz need at"
            f" least {MIN_TURNS_FOR_FREQUENCY:g}"
        )

    n_hat = n_std = misalignment = predicted_max = None
    if record.z_gripper_valve is not None:
        n_tilde = n_tilde_from_z_gripper(record.z_gripper_valve)
        n_vec = n_hat_kinematic(record.z_gripper_valve, t)
        n_hat, n_std = _floats(n_vec), _floats(n_tilde.std(axis=0))
        misalignment = {
            "magnitude": math.degrees(math.atan(math.hypot(*n_hat))),
            "direction": math.degrees(math.atan2(n_hat[1], n_hat[0])),
        }
        alpha = np.linspace(0.0, math.pi, 721)
        _, tau_model = model.wrench(alpha, n_hat[0], n_hat[1])
        predicted_max = float(np.max(np.hypot(tau_model[:, 0], tau_model[:, 1])))
    else:
        warnings.append("no z_G columns (zgx, zgy, zgz): no kinematic misalignment")

    tau_xy_norm = np.hypot(tau_xy[:, 0], tau_xy[:, 1])
    return {
        "samples": record.samples,
        "duration_s": duration,
        "theta_start_rad": float(theta[0]),
        "theta_end_rad": float(theta[-1]),
        "turns": n_turns,
        "rotation_frequency_hz": rotation_hz,
        "torque_frequency_hz": torque_hz,
        "frequency_ratio": ratio,
        "frequency_ratio_time": None if torque_hz is None else torque_hz / rotation_hz,
        "n_hat_kinematic": n_hat,
        "n_hat_kinematic_std": n_std,
        "misalignment_kinematic_deg": misalignment,
        "tau_xy_rms_Nm": float(np.sqrt(np.mean(tau_xy_norm**2))),
        "tau_xy_max_Nm": float(np.max(tau_xy_norm)),
        "tau_xy_max_predicted_Nm": predicted_max,
        "force_valve_mean_N": _floats(record.force_valve.mean(axis=0)),
        "tau_valve_mean_Nm": _floats(tau.mean(axis=0)),
        "checkpoints": checkpoints(record),
        **torque_estimate(record, model, settings),
        "warnings": warnings,
    }


# -- figure (paper Figs. 6-7) -------------------------------------------------------------------


def draw_analysis(
    record: RunRecord,
    result: dict[str, Any],
    path: str | Path,
    model: ValveContact,
) -> None:
    """Two panels: the τ_x–τ_y loops with n̂ at the origin (Fig. 6), τ and θ vs t (Fig. 7).

    The n̂ arrow is scaled by 2 k r_G r_V of ``model`` (N·m per unit of n), so that it is as
    long as the first-order loop diameter (``config.contact.to_model()``; no default here).
    Checkpoints come from ``result``.
    """
    scale = 2.0 * model.k * model.r_gripper * model.r_valve
    tau = record.tau_valve
    from align_ctrl.figures import new_figure

    fig = new_figure(12.0, 4.8)
    ax_loop, ax_time = fig.subplots(1, 2)

    ax_loop.plot(tau[:, 0], tau[:, 1], color="C0", lw=0.8, label="measured τ_xy")
    marks = [c for c in result["checkpoints"] if c["tau_xy_Nm"] is not None]
    size = max(float(np.max(np.hypot(tau[:, 0], tau[:, 1]))), 1e-12)
    labelled: list[tuple[NDArray, list[str]]] = []  # coinciding checkpoints share one label
    for c in marks:
        point = np.array(c["tau_xy_Nm"])
        ax_loop.plot(*point, "ko", ms=4)
        for seen, names in labelled:
            if np.hypot(*(point - seen)) < 0.03 * size:
                names.append(c["label"])
                break
        else:
            labelled.append((point, [c["label"]]))
    for point, names in labelled:
        ax_loop.annotate(
            ", ".join(names), xy=tuple(point), xytext=(4, 4), textcoords="offset points"
        )
    n_hat = result.get("n_hat_kinematic")
    if n_hat is not None:
        tip = (scale * n_hat[0], scale * n_hat[1])
        ax_loop.annotate(
            "", xy=tip, xytext=(0.0, 0.0), arrowprops={"arrowstyle": "-|>", "color": "C3", "lw": 2}
        )
        ax_loop.plot([0.0, tip[0]], [0.0, tip[1]], alpha=0.0)  # annotations set no limits
        ax_loop.plot([], [], color="C3", lw=2, label="n̂ × 2k r_G r_V (kinematic)")
    n_torque = result.get("n_hat_torque")
    if n_torque is not None:
        tip = (scale * n_torque[0], scale * n_torque[1])
        ax_loop.annotate(
            "",
            xy=tip,
            xytext=(0.0, 0.0),
            arrowprops={"arrowstyle": "-|>", "color": "C2", "lw": 1.2},
        )
        ax_loop.plot([0.0, tip[0]], [0.0, tip[1]], alpha=0.0)
        ax_loop.plot([], [], color="C2", lw=1.2, label="n̂ × 2k r_G r_V (torque estimator)")
    ax_loop.axhline(0.0, color="0.8", lw=0.6, zorder=0)
    ax_loop.axvline(0.0, color="0.8", lw=0.6, zorder=0)
    ax_loop.set_aspect("equal", adjustable="datalim")
    ax_loop.set_xlabel("τ_x (N·m)")
    ax_loop.set_ylabel("τ_y (N·m)")
    title = "τ_x–τ_y (Fig. 6)"
    if n_hat is not None:
        title += f": n̂ = ({n_hat[0]:+.4f}, {n_hat[1]:+.4f})"
    ax_loop.set_title(title)
    ax_loop.legend(fontsize=8, loc="best")

    ax_time.plot(record.t, tau[:, 0], color="C0", lw=0.8, label="τ_x")
    ax_time.plot(record.t, tau[:, 1], color="C1", lw=0.8, label="τ_y")
    ax_time.set_xlabel("t (s)")
    ax_time.set_ylabel("torque (N·m)")
    ax_theta = ax_time.twinx()
    ax_theta.plot(record.t, record.theta - record.theta[0], color="0.4", lw=1.0, ls="--")
    ax_theta.set_ylabel("θ − θ0 (rad), dashed")
    for c in marks:
        ax_time.axvline(c["t_s"], color="k", lw=0.6, ls=":")
        ax_time.annotate(
            c["label"].replace("θ0 + ", "") if c["offset_rad"] else "0",
            xy=(c["t_s"], 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(2, -2),
            textcoords="offset points",
            va="top",
            fontsize=7,
        )
    ratio = result.get("frequency_ratio")
    ax_time.set_title(
        "τ vs t with the checkpoints (Fig. 7)"
        + (f": {ratio:.3f} torque cycles per turn" if ratio is not None else "")
    )
    ax_time.legend(fontsize=8, loc="lower right", framealpha=0.9)
    ax_time.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
