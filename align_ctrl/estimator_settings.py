"""The estimator's settings (a module of their own: every part of the estimator reads them)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EstimatorSettings:
    """Tuning of the estimator, SI units: meaning, default, bound: ``[estimator]`` of the schema."""

    harmonics: int
    torque_noise_Nm: float
    torque_scale_rel_std: float
    bias_prior_std_Nm: float
    misalignment_prior_std: float
    tilt_noise_rad: float
    k_learning_snr: float
    k_learning_min_tilt_rad: float
    tilt_filter_s: float
    forgetting_time_s: float
    solve_interval: int
    gauss_newton_iterations: int
    spread_refit: bool
    refit_worker: bool
    refit_publish_samples: int
    ready_direction_std_rad: float
    ready_min_turns: float
    residual_window: int
    residual_alarm_sigma: float
    residual_floor_Nm: float
    residual_loop_fraction: float
    k_learning_after_ready: bool
    turn_harmonic: bool
