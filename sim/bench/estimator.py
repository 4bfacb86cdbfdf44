"""The online misalignment estimator against simpler methods and the Cramér–Rao bound
(``align-ctrl bench estimator``; scenario, methods and columns: docs/benchmarks.md).

One *trial* is one seed × one direction of n on the paper's contact model, with torque noise,
an untared bias and a random start angle. Each method sees the samples up to each fraction of
a turn: (a) :class:`~align_ctrl.estimator.TangencyEstimator` (k known, k at its default prior,
and the plant's k drawn from the prior, so the reported std can be checked for honesty), and
the references of :mod:`sim.bench.reference_methods`: (b) a θ-blind circle fit, (c) the mean
kinematic ñ(z_G), (d) the Cramér–Rao bound. Then a z_G-noise sweep and the cost per call.
SI and radians inside; ``*_deg`` and ``*_pct`` keys are the only exceptions.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.analysis import n_tilde_from_z_gripper
from align_ctrl.config import AlignConfig
from align_ctrl.configure import estimator_settings, valve_contact
from align_ctrl.estimator import (
    EstimatorSettings,
    MisalignmentEstimate,
    TangencyEstimator,
    WrenchSample,
)
from align_ctrl.model import ValveContact, wrap_angle
from sim.bench.reference_methods import (
    circle_fit_misalignment,
    crlb_direction_std,
    reported_z_gripper,
)
from sim.bench.report import machine_info, timing_stats
from sim.turning import simulate_turn


def _paper_contact() -> ValveContact:
    """The paper's contact model: the configuration's ``[contact]`` defaults (Fig. 3)."""
    return valve_contact(AlignConfig().contact)


@dataclass(frozen=True)
class BenchConfig:
    """What the benchmark runs (the defaults: the published table, docs/benchmarks.md); SI units
    except the ``*_deg`` fields."""

    seeds: int = 8  # each gives ``directions`` trials, evenly spread, offset at random
    directions: int = 8
    fractions: tuple[float, ...] = (0.05, 0.1, 0.25, 0.5, 1.0)  # of a turn, where all evaluate
    tilt_deg: float = 5.0  # true tilt between gripper and valve axes (|n| = tan of it)
    torque_noise_Nm: float = 2.5e-4  # white, per axis
    torque_bias_Nm: float = 0.05  # untared, horizontal, in a random direction
    rate_hz: float = 1000.0
    turn_period_s: float = 10.0
    k_known_rel_std: float = 0.01  # torque_scale_rel_std of the estimator when k is "known"
    calibration_error_deg: float = 0.3  # reported z_G turned about a random horizontal axis
    z_noise_deg: float = 0.05  # white noise on the reported z_G, per tangential axis
    z_noise_sweep_deg: tuple[float, ...] = (0.0, 1e-4, 1e-3, 0.05)  # the sensitivity sweep
    z_noise_sweep_trials: int = 8  # the first trials, used by the sweep
    timing_samples: int = 20_000  # update() calls timed
    refit_repeats: int = 200  # estimate() refits timed, one new sample before each
    circle_fit_repeats: int = 50  # batch circle fits of one turn timed
    base_seed: int = 20_261_212  # root of every random stream

    def __post_init__(self) -> None:
        for name in ("seeds", "directions", "timing_samples", "refit_repeats"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"BenchConfig.{name} must be >= 1")
        if int(self.circle_fit_repeats) < 1 or int(self.z_noise_sweep_trials) < 0:
            raise ValueError("BenchConfig: circle_fit_repeats >= 1, z_noise_sweep_trials >= 0")
        fr = tuple(float(f) for f in self.fractions)
        if not fr or any(not (0 < f <= 10) for f in fr) or list(fr) != sorted(set(fr)):
            raise ValueError("BenchConfig.fractions must be ascending, distinct, in (0, 10]")
        object.__setattr__(self, "fractions", fr)
        if not (0 < self.tilt_deg < 60 and self.torque_noise_Nm > 0 and self.rate_hz > 0):
            raise ValueError("BenchConfig: need 0 < tilt_deg < 60, torque_noise_Nm > 0, rate > 0")
        if self.samples_per_turn * fr[0] < 20:
            raise ValueError("BenchConfig: the first fraction must hold at least 20 samples")

    @property
    def samples_per_turn(self) -> int:
        return round(self.rate_hz * self.turn_period_s)

    @property
    def checkpoint_indices(self) -> list[int]:
        """Index of the last sample seen at each fraction (the sample count is index + 1)."""
        return [round(f * self.samples_per_turn) for f in self.fractions]


def quick_config(seeds: int | None = None) -> BenchConfig:
    """A smaller run: one seed, a shorter timing stream, a two-trial sweep."""
    config = BenchConfig(seeds=1, z_noise_sweep_trials=2, timing_samples=10_000)
    return config if seeds is None else replace(config, seeds=seeds)


@dataclass(frozen=True)
class Trial:
    """One scenario: true n (valve frame), start angle, bias, calibration axis, seeds."""

    index: int
    seed: int
    direction_rad: float
    n_valve: tuple[float, float]
    theta0_rad: float
    torque_bias_Nm: tuple[float, float, float]
    calibration_axis_base: tuple[float, float, float]
    k_scale: float  # true k / paper k in the prior-consistent run (drawn from the k prior)
    noise_seed: int


def make_trials(config: BenchConfig) -> list[Trial]:
    """All trials of ``config``, reproducible from ``config.base_seed``."""
    magnitude = math.tan(math.radians(config.tilt_deg))
    trials = []
    for seed in range(config.seeds):
        rng = np.random.default_rng([config.base_seed, seed])
        offset = float(rng.uniform())
        for j in range(config.directions):
            beta = float(wrap_angle(2.0 * math.pi * (j + offset) / config.directions))
            bias_dir, axis_dir = rng.uniform(0.0, 2.0 * math.pi, size=2)
            bias = config.torque_bias_Nm
            trials.append(
                Trial(
                    index=len(trials),
                    seed=seed,
                    direction_rad=beta,
                    n_valve=(magnitude * math.cos(beta), magnitude * math.sin(beta)),
                    theta0_rad=float(rng.uniform(0.0, 2.0 * math.pi)),
                    torque_bias_Nm=(bias * math.cos(bias_dir), bias * math.sin(bias_dir), 0.0),
                    calibration_axis_base=(math.cos(axis_dir), math.sin(axis_dir), 0.0),
                    k_scale=1.0 + config.k_known_rel_std * float(rng.standard_normal()),
                    noise_seed=int(rng.integers(2**31)),
                )
            )
    return trials


def _feed(
    stream: dict[str, list],
    z_rows: Sequence | None,
    settings: EstimatorSettings,
    indices: Sequence[int],
    model: ValveContact,
) -> list[MisalignmentEstimate]:
    """Feed samples 0..indices[-1]; ``estimate()`` at each of ``indices``. ``z_rows``: None,
    one constant row or one per sample; ``model``: the contact the estimator believes."""
    est = TangencyEstimator(settings=settings, model=model)
    update = est.update
    t, wrench, theta = stream["t"], stream["wrench"], stream["theta"]
    constant = z_rows is None or not isinstance(z_rows[0], list | tuple)
    out = []
    start = 0
    for stop in indices:
        for i in range(start, stop + 1):
            z = z_rows if constant else z_rows[i]
            update(WrenchSample(t[i], wrench[i], theta[i], z))
        out.append(est.estimate())
        start = stop + 1
    return out


def _errors(estimates: Sequence[MisalignmentEstimate], trial: Trial) -> dict[str, list[float]]:
    magnitude, beta = math.hypot(*trial.n_valve), trial.direction_rad
    return {
        "dir_err_rad": [float(wrap_angle(e.direction_rad - beta)) for e in estimates],
        "dir_std_rad": [e.direction_std_rad for e in estimates],
        "mag_err_rel": [e.magnitude / magnitude - 1.0 for e in estimates],
        "mag_std_rel": [e.magnitude_std / magnitude for e in estimates],
        "torque_scale_Nm": [e.torque_scale_Nm for e in estimates],
        "ready": [bool(e.ready) for e in estimates],
        "alarm": [bool(e.alarm) for e in estimates],
    }


def _vector_errors(n_hat: NDArray, trial: Trial) -> dict[str, list[float]]:
    magnitude, beta = math.hypot(*trial.n_valve), trial.direction_rad
    return {
        "dir_err_rad": [float(wrap_angle(math.atan2(v[1], v[0]) - beta)) for v in n_hat],
        "mag_err_rel": [float(np.hypot(*v)) / magnitude - 1.0 for v in n_hat],
    }


def _stream(config: BenchConfig, trial: Trial, model: ValveContact):
    return simulate_turn(
        trial.n_valve,
        turns=config.fractions[-1],
        speed_rad_s=2.0 * math.pi / config.turn_period_s,
        rate_hz=config.rate_hz,
        torque_noise_Nm=config.torque_noise_Nm,
        seed=trial.noise_seed,
        model=model,
        theta0=trial.theta0_rad,
        torque_bias_Nm=trial.torque_bias_Nm,
    )


def _as_lists(stream) -> dict[str, list]:
    return dict(
        t=stream.t.tolist(), wrench=stream.wrench_sensor.tolist(), theta=stream.theta.tolist()
    )


def _settings(config: BenchConfig) -> tuple[EstimatorSettings, EstimatorSettings]:
    """The estimator's settings with k known (``k_known_rel_std``) and the default ones."""
    default = estimator_settings(AlignConfig())
    return replace(default, torque_scale_rel_std=config.k_known_rel_std), default


def _run_trial(config: BenchConfig, trial: Trial) -> dict[str, Any]:
    """Every method on one trial; lists over ``config.fractions``."""
    model = _paper_contact()
    K = model.K
    idx = config.checkpoint_indices
    stream = _stream(config, trial, model)
    lists = _as_lists(stream)
    rng = np.random.default_rng([config.base_seed, trial.noise_seed, 1])
    cal_rad = math.radians(config.calibration_error_deg)
    axis = trial.calibration_axis_base
    z_calibrated = reported_z_gripper(stream.z_gripper_base[0], axis, cal_rad, 0.0, rng).tolist()

    known, default = _settings(config)
    a_known = _errors(_feed(lists, z_calibrated, known, idx, model), trial)
    a_default = _errors(_feed(lists, z_calibrated, default, idx, model), trial)
    # Prior-consistent run: the plant's k drawn from the estimator's k prior.
    drawn = replace(model, k=model.k * trial.k_scale)
    lists_drawn = _as_lists(_stream(config, trial, drawn))
    a_drawn = _errors(_feed(lists_drawn, z_calibrated, known, idx, model), trial)

    tau_xy = stream.wrench_sensor[:, 3:5]
    b = _vector_errors(np.array([circle_fit_misalignment(tau_xy[: i + 1], K) for i in idx]), trial)

    z_noise_rad = math.radians(config.z_noise_deg)
    z_reported = reported_z_gripper(stream.z_gripper_base, axis, cal_rad, z_noise_rad, rng)
    n_tilde_sum = np.cumsum(n_tilde_from_z_gripper(z_reported), axis=0)
    c = _vector_errors(np.array([n_tilde_sum[i] / (i + 1) for i in idx]), trial)

    crlb = crlb_direction_std(model, stream.theta, trial.n_valve, config.torque_noise_Nm, idx)
    return {
        "trial": asdict(trial),
        "a_k_known": a_known,
        "a_k_default": a_default,
        "a_k_drawn": a_drawn,
        "b_circle": b,
        "c_kinematic": c,
        "crlb_dir_std_rad": crlb.tolist(),
    }


def _z_noise_sweep(config: BenchConfig, trials: Sequence[Trial]) -> list[dict[str, Any]]:
    """(a) fed the reported z_G *with* white noise, at the last fraction, per noise level."""
    model = _paper_contact()
    idx = config.checkpoint_indices[-1:]
    cal_rad = math.radians(config.calibration_error_deg)
    rows = []
    for level_deg in config.z_noise_sweep_deg:
        z_noise_rad = math.radians(level_deg)
        for name, settings in zip(("k_known", "k_default"), _settings(config), strict=True):
            errs, raised = [], []
            for trial in trials:
                stream = _stream(config, trial, model)
                rng = np.random.default_rng([config.base_seed, trial.noise_seed, 2])
                axis, z_true = trial.calibration_axis_base, stream.z_gripper_base
                z = reported_z_gripper(z_true, axis, cal_rad, z_noise_rad, rng).tolist()
                try:
                    errs.append(_errors(_feed(_as_lists(stream), z, settings, idx, model), trial))
                except Exception as error:  # update() promises not to raise; record it if it does
                    raised.append(f"{type(error).__name__}: {error}")
            last = [{key: values[0] for key, values in e.items()} for e in errs]
            row = {"z_noise_deg": level_deg, "settings": name, "trials": len(trials)}
            row["dir_err_median_deg"] = _median([math.degrees(abs(e["dir_err_rad"])) for e in last])
            row["mag_err_median_pct"] = _median([100.0 * abs(e["mag_err_rel"]) for e in last])
            row["torque_scale_ratio_median"] = _median(
                [e["torque_scale_Nm"] / model.K for e in last]
            )
            row["alarm_fraction"] = sum(e["alarm"] for e in last) / len(trials)
            row["raised_fraction"] = len(raised) / len(trials)
            rows.append({**row, "raised": sorted(set(raised))})
    return rows


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def _timing_stream(config: BenchConfig, model: ValveContact):
    """A stream long enough for the timed calls and one turn, and its samples."""
    magnitude = math.tan(math.radians(config.tilt_deg))
    total = max(config.timing_samples + config.refit_repeats, config.samples_per_turn + 1)
    stream = simulate_turn(
        (magnitude * math.cos(0.3), magnitude * math.sin(0.3)),
        turns=total / config.samples_per_turn,
        speed_rad_s=2.0 * math.pi / config.turn_period_s,
        rate_hz=config.rate_hz,
        torque_noise_Nm=config.torque_noise_Nm,
        seed=config.base_seed,
        model=model,
        theta0=1.0,
        torque_bias_Nm=(config.torque_bias_Nm, 0.0, 0.0),
    )
    columns = (stream.t, stream.wrench_sensor, stream.theta, stream.z_gripper_base)
    rows = zip(*(c.tolist() for c in columns), strict=True)
    return stream, [WrenchSample(*row) for row in rows]


def _time_costs(config: BenchConfig) -> dict[str, Any]:
    """Wall time of ``update()`` (every call), of one ``estimate()`` refit, of a circle fit."""
    model = _paper_contact()
    stream, samples = _timing_stream(config, model)
    settings = estimator_settings(AlignConfig())
    warm = TangencyEstimator(settings=settings, model=model)
    for sample in samples[: min(1000, len(samples))]:
        warm.update(sample)
    warm.estimate()

    est = TangencyEstimator(settings=settings, model=model)
    update, clock = est.update, time.perf_counter_ns
    durations = np.zeros(config.timing_samples, dtype=np.int64)
    gc.collect()
    for i in range(config.timing_samples):
        sample = samples[i]
        start = clock()
        update(sample)
        durations[i] = clock() - start
    refit_tick = (np.arange(config.timing_samples) + 1) % settings.solve_interval == 0

    refits = np.zeros(config.refit_repeats, dtype=np.int64)
    estimate = est.estimate
    for r in range(config.refit_repeats):
        update(samples[config.timing_samples + r])
        start = clock()
        estimate()
        refits[r] = clock() - start

    tau_turn = stream.wrench_sensor[: config.samples_per_turn + 1, 3:5]
    K = model.K
    fits = np.zeros(config.circle_fit_repeats, dtype=np.int64)
    for r in range(config.circle_fit_repeats):
        start = clock()
        circle_fit_misalignment(tau_turn, K)
        fits[r] = clock() - start
    return {
        "update_all": timing_stats(durations / 1e3),
        "update_without_refit": timing_stats(durations[~refit_tick] / 1e3),
        "update_with_refit": timing_stats(durations[refit_tick] / 1e3),
        "solve_interval": settings.solve_interval,
        "estimate_refit": timing_stats(refits / 1e3),
        "circle_fit_batch": {**timing_stats(fits / 1e3), "points": len(tau_turn)},
        "gc_enabled": gc.isenabled(),
        "input": "WrenchSample of Python floats with z_gripper_base, default settings",
    }


def _median_abs_deg(values_rad: NDArray) -> float:
    return math.degrees(float(np.median(np.abs(values_rad))))


def _median_abs_pct(values: NDArray) -> float:
    return 100.0 * float(np.median(np.abs(values)))


def _rms(values: NDArray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def _summary_row(config: BenchConfig, per_trial: Sequence[dict[str, Any]], k: int) -> dict:
    """The medians and RMS over the trials at the ``k``-th fraction of a turn."""

    def col(method: str, key: str) -> NDArray:
        return np.array([t[method][key][k] for t in per_trial], dtype=float)

    crlb = np.array([t["crlb_dir_std_rad"][k] for t in per_trial])
    a_err, a_std = col("a_k_known", "dir_err_rad"), col("a_k_known", "dir_std_rad")
    d_err, d_std = col("a_k_drawn", "dir_err_rad"), col("a_k_drawn", "dir_std_rad")
    d_mag_z = col("a_k_drawn", "mag_err_rel") / col("a_k_drawn", "mag_std_rel")
    alarms = sum(col(m, "alarm").sum() for m in ("a_k_known", "a_k_default", "a_k_drawn"))
    return {
        "fraction_of_turn": config.fractions[k],
        "samples": config.checkpoint_indices[k] + 1,
        "a_dir_err_median_deg": _median_abs_deg(a_err),
        "a_dir_err_rms_deg": math.degrees(_rms(a_err)),
        "b_dir_err_median_deg": _median_abs_deg(col("b_circle", "dir_err_rad")),
        "c_dir_err_median_deg": _median_abs_deg(col("c_kinematic", "dir_err_rad")),
        "crlb_dir_std_rms_deg": math.degrees(_rms(crlb)),
        "a_rms_over_crlb": _rms(a_err) / _rms(crlb),
        "a_dir_std_reported_median_deg": _median_abs_deg(a_std),
        "a_z_rms": _rms(a_err / a_std),
        "a_mag_err_median_pct": _median_abs_pct(col("a_k_known", "mag_err_rel")),
        "a_mag_std_reported_median_pct": _median_abs_pct(col("a_k_known", "mag_std_rel")),
        "a_default_dir_err_median_deg": _median_abs_deg(col("a_k_default", "dir_err_rad")),
        "a_default_dir_std_reported_median_deg": _median_abs_deg(col("a_k_default", "dir_std_rad")),
        "a_default_mag_err_median_pct": _median_abs_pct(col("a_k_default", "mag_err_rel")),
        "a_default_mag_std_reported_median_pct": _median_abs_pct(col("a_k_default", "mag_std_rel")),
        "a_drawn_dir_err_rms_deg": math.degrees(_rms(d_err)),
        "a_drawn_dir_std_reported_median_deg": _median_abs_deg(d_std),
        "a_drawn_z_rms": _rms(d_err / d_std),
        "a_drawn_z_within_2": float(np.mean(np.abs(d_err / d_std) <= 2.0)),
        "a_drawn_mag_z_rms": _rms(d_mag_z),
        "b_mag_err_median_pct": _median_abs_pct(col("b_circle", "mag_err_rel")),
        "c_mag_err_median_pct": _median_abs_pct(col("c_kinematic", "mag_err_rel")),
        "a_ready_fraction": float(np.mean(col("a_k_known", "ready"))),
        "a_alarms": int(alarms),
    }


def run_benchmark(
    config: BenchConfig, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run every method on every trial, the z_G-noise sweep and the timing; a JSON-ready dict."""
    say = progress if progress is not None else (lambda _message: None)
    started = time.perf_counter()
    trials = make_trials(config)
    per_trial = []
    for trial in trials:
        per_trial.append(_run_trial(config, trial))
        if (trial.index + 1) % config.directions == 0:
            say(f"  trials {trial.index + 1}/{len(trials)} ({time.perf_counter() - started:.1f} s)")
    say("  z_G-noise sweep")
    sweep = _z_noise_sweep(config, trials[: config.z_noise_sweep_trials])
    say("  timing")
    timing = _time_costs(config)
    return {
        "benchmark": "estimator",
        "config": asdict(config),
        "torque_scale_Nm": _paper_contact().K,
        "machine": machine_info(),
        "trials": len(trials),
        "summary": [_summary_row(config, per_trial, k) for k in range(len(config.fractions))],
        "z_noise_sweep": sweep,
        "timing": timing,
        "per_trial": per_trial,
        "wall_time_s": time.perf_counter() - started,
    }
