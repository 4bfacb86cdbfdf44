"""How the controller is tuned: the estimator (offline and in the loop), the QP controller,
the reference smoothing and the supervisor's stop thresholds."""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from align_ctrl.config_base import MODES, TURN_RATE_MAX_RAD_S, Strict


class EstimatorConfig(Strict):
    """The online misalignment estimator (:mod:`align_ctrl.estimator`, docs/estimator.md)."""

    harmonics: int = Field(4, ge=1, le=12)
    """-, harmonics of 2θ in the loop basis (enough to |n| = 0.42)"""
    torque_noise_Nm: float = Field(2.5e-4, gt=0)
    """N·m, prior torque noise std (Mini40 SI-20-1); data take over"""
    torque_scale_rel_std: float = Field(0.5, gt=0)
    """-, relative std of k (0.5: k known to ±50 %)"""
    bias_prior_std_Nm: float = Field(0.1, gt=0)
    """N·m, prior std of the untared torque bias"""
    misalignment_prior_std: float = Field(0.3, gt=0)
    """-, prior std of n1, n2"""
    tilt_noise_rad: float = Field(1e-4, gt=0)
    """rad, std of the reported gripper axis z_G (FK of the encoders)"""
    k_learning_snr: float = Field(10.0, gt=0)
    """-, learn k from tilt only once RMS tilt > this × tilt noise"""
    k_learning_min_tilt_rad: float = Field(0.0, ge=0)
    """rad, ... and > this RMS tilt (closed loop: above the wobble)"""
    k_learning_after_ready: bool = False
    """-, learn k from tilt only once the estimate is ready (before: the arm's compliance)"""
    turn_harmonic: Literal["auto", "on", "off"] = "auto"
    """-, fit the turn angle's first harmonic as a nuisance (a wrist sensor's tool-load error);
    auto: on with [sensing] source = wrist (loop and recording), off otherwise"""
    tilt_filter_s: float = Field(0.05, gt=0)
    """s, low-pass time constant on z_G before forming Δn"""
    # inf ("never") only here: elsewhere it would switch a check off or break the maths.
    forgetting_time_s: float = Field(math.inf, gt=0, allow_inf_nan=True)
    """s, forget old data with this time constant (inf: never)"""
    solve_interval: int = Field(50, ge=1, le=100_000)
    """-, samples between Gauss-Newton refits"""
    gauss_newton_iterations: int = Field(2, ge=1, le=20)
    """-, iterations per refit (warm-started)"""
    spread_refit: bool = True
    """-, refit in gauss_newton_iterations + 3 pieces, one per sample (1 kHz)"""
    refit_worker: bool = False
    """-, solve refits in a worker process instead (same results)"""
    refit_publish_samples: int = Field(0, ge=0)
    """-, samples from a refit's start to its use (0: when solved)"""
    ready_direction_std_deg: float = Field(0.5, gt=0)
    """deg, direction std below which the estimate is ready ..."""
    ready_min_turns: float = Field(0.25, ge=0)
    """turns, ... once the data span this much rotation"""
    residual_window: int = Field(10, ge=1, le=100_000)
    """-, samples in the residual monitor"""
    residual_alarm_sigma: float = Field(8.0, gt=0)
    """-, alarm at this many noise stds of window RMS residual ..."""
    residual_floor_Nm: float = Field(0.02, gt=0)
    """N·m, ... or this floor, whichever is larger ..."""
    residual_loop_fraction: float = Field(0.05, ge=0)
    """-, ... or this fraction of the loop's recent peak |τ_xy| (the model's error grows)"""

    @model_validator(mode="after")
    def _consistent(self) -> EstimatorConfig:
        if not self.refit_publish_samples < self.solve_interval:
            raise ValueError(
                f"refit_publish_samples = {self.refit_publish_samples} must be below"
                f" solve_interval = {self.solve_interval} (a refit is published before the"
                " next one starts)"
            )
        return self


# Forget while the controller tilts, learn k from its own tilts only, a short z_G low-pass (its
# lag times K is a residual), refits on the second core.
_CLOSED_LOOP_OVERRIDES = {
    "forgetting_time_s": 1.0,
    "residual_floor_Nm": 0.05,
    "k_learning_min_tilt_rad": 0.003,
    "k_learning_after_ready": True,
    "tilt_filter_s": 0.002,
    "ready_min_turns": 0.1,
    "refit_worker": True,
    "refit_publish_samples": 20,
}


class ClosedLoopConfig(Strict):
    """What changes in the estimator when it runs inside the loop (keys of [estimator])."""

    estimator: dict[str, Any] = Field(default_factory=lambda: dict(_CLOSED_LOOP_OVERRIDES))
    """-, overrides of [estimator] keys while the loop runs"""

    @field_validator("estimator")
    @classmethod
    def _known_keys(cls, value: dict[str, Any]) -> dict[str, Any]:
        if unknown := sorted(set(value) - set(EstimatorConfig.model_fields)):
            raise ValueError(f"unknown [estimator] keys {unknown}")
        EstimatorConfig(**value)  # each value valid on its own
        return value


class ControllerConfig(Strict):
    """The QP admittance controller (:mod:`align_ctrl.controller`, docs/controller.md)."""

    mode: Literal[MODES] = "estimator"  # type: ignore[valid-type]
    """-, estimator: tilt to the estimated axis; admittance (baseline): tilt rate ∝ filtered
    torque; adaptive (baseline, adaptive_*): Karayiannidis et al. 2016; open-loop: turn only"""
    turn_rate_rad_s: float = 2.0 * math.pi / 10.0
    """rad/s, about the gripper axis (sign = direction; 2π/10: 10 s per turn)"""
    tilt_gain_per_s: float = Field(12.0, gt=0, le=200.0)
    """1/s, tilt rate per rad of estimated misalignment"""
    tilt_integral_gain_per_s2: float = Field(0.0, ge=0, le=400.0)
    """1/s², integral action of the tilt law (0: proportional only; why: docs/controller.md)"""
    tilt_integral_zone_deg: float = Field(0.5, ge=0, le=5.0)
    """deg, the integral runs only while the tilt error is below this (no wind-up)"""
    max_tilt_rate_deg_s: float = Field(8.0, gt=0, le=100.0)
    """deg/s, bound on the tilt rate (Gen3 limit: 100)"""
    max_total_tilt_deg: float = Field(17.0, gt=0, le=30.0)
    """deg, largest tilt from the start (the envelope is 0-15°)"""
    force_gain_m_per_Ns: float = Field(2.0e-4, ge=0)
    """(m/s)/N, lateral force admittance"""
    force_filter_s: float = Field(0.02, ge=0, le=0.5)
    """s, low-pass on the force the lateral law acts on (against the sensor's force noise)"""
    max_lateral_speed_m_s: float = Field(0.015, gt=0, le=0.5)
    """m/s, bound on the commanded lateral correction speed (Gen3: 0.5; why: docs/controller.md)"""
    max_total_shift_m: float = Field(0.02, gt=0, le=0.05)
    """m, largest shift from the start"""
    posture_gain_per_s: float = Field(0.5, ge=0, le=5.0)
    """1/s, null-space pull to the start posture (holds the redundancy: docs/controller.md)"""
    posture_joints: tuple[bool, bool, bool, bool, bool, bool, bool] = (True,) * 6 + (False,)
    """-, joints the posture task pulls (joint 7 turns the valve: left free)"""
    position_limit_horizon_s: float = Field(0.1, gt=0)
    """s, horizon T of position bounds: dx/dt <= (x_max - x)/T"""
    velocity_scale: float = Field(0.6, gt=0, le=1)
    """-, fraction of the joint velocity limits the QP may use"""
    weight_turn: float = Field(1.0, gt=0)
    """1/(rad/s)², turn task weight"""
    weight_tilt: float = Field(1.0, gt=0)
    """1/(rad/s)², tilt task weight"""
    weight_translation: float = Field(10.0, gt=0)
    """1/(m/s)², translation task weight"""
    weight_posture: float = Field(0.1, ge=0)
    """1/(rad/s)², posture task weight"""
    damping: float = Field(1.0e-6, gt=0)
    """1/(rad/s)², Tikhonov weight on |dq|²"""
    backend: str = "osqp"
    """-, QP solver: "osqp" (persistent) or "qpsolvers:<solver>" """
    solver_eps: float = Field(1.0e-6, gt=0)
    """-, OSQP absolute/relative tolerance"""
    solver_max_iter: int = Field(1000, ge=1, le=100_000)
    """-, OSQP iteration cap (bounds the worst tick)"""
    osqp_polishing: bool = False
    """-, OSQP solution polishing"""
    admittance_gain: float = Field(0.02, ge=0, le=10.0)
    """rad/s per N·m, admittance baseline: tilt rate per filtered torque"""
    admittance_filter_s: float = Field(1.0, gt=0)
    """s, admittance baseline: torque low-pass time constant"""
    adaptive_torque_gain: float = Field(4.0, ge=0, le=10.0)
    """rad/s per N·m, adaptive baseline: α, tilt rate per measured torque ⊥ the axis estimate
    (default: the best of a grid over α and γ, docs/controller.md)"""
    adaptive_torque_integral_gain: float = Field(0.0, ge=0, le=100.0)
    """rad/s per N·m·s, adaptive baseline: β, rate per time integral of that torque (0: off)"""
    adaptive_axis_gain: float = Field(2.0, ge=0, le=1000.0)
    """s/rad², adaptive baseline: γ of dẑ/dt = γ ω_d P(ẑ) ω (default: the best with α)"""
    turn_torque_limit_Nm: float = Field(3.4, gt=0)
    """N·m, the turn stops while a sensor torque axis reads above this (Mini40 SI-80-4: 4) ..."""
    turn_torque_band_Nm: float = Field(0.8, gt=0)
    """N·m, ... and slows linearly over this band below it (meanwhile, before the estimate is
    ready, the estimator mode tilts by the torque admittance)"""

    @field_validator("turn_rate_rad_s")
    @classmethod
    def _nonzero(cls, value: float) -> float:
        if value == 0 or not math.isfinite(value):
            raise ValueError("must be finite and nonzero (rad/s)")
        if abs(value) > TURN_RATE_MAX_RAD_S:
            raise ValueError(
                f"|{value}| rad/s is beyond joint 7's hard limit of 70°/s"
                f" ({TURN_RATE_MAX_RAD_S:.4g} rad/s), which turns the valve. Fix: give rad/s,"
                " e.g. 0.628 for 10 s a turn"
            )
        return value

    @field_validator("backend")
    @classmethod
    def _installed_backend(cls, value: str) -> str:
        if value == "osqp":
            return value
        prefix, sep, solver = value.partition(":")
        if prefix != "qpsolvers" or not sep or not solver:
            raise ValueError('must be "osqp" or "qpsolvers:<solver name>"')
        import qpsolvers  # a dependency of the package, as osqp

        if solver not in qpsolvers.available_solvers:
            installed = ", ".join(f'"qpsolvers:{name}"' for name in qpsolvers.available_solvers)
            raise ValueError(
                f"the solver {solver!r} is not installed; installed: {installed or 'none'}"
                ' (or "osqp")'
            )
        return value

    @model_validator(mode="after")
    def _band_within_limit(self) -> ControllerConfig:
        if not self.turn_torque_band_Nm <= self.turn_torque_limit_Nm:
            raise ValueError(
                f"turn_torque_band_Nm = {self.turn_torque_band_Nm} must not exceed"
                f" turn_torque_limit_Nm = {self.turn_torque_limit_Nm} (the turn slows over the"
                " band below the limit). Fix: lower the band or raise the limit"
            )
        return self


class SmoothingConfig(Strict):
    """Ruckig limits on the joint references (:mod:`align_ctrl.smoothing`)."""

    velocity_fraction: float = Field(0.5, gt=0, le=1)
    """-, of the joint v_max"""
    max_acceleration_rad_s2: float = Field(2.0, gt=0, le=50.0)
    """rad/s², all joints (a limit, not a switch)"""
    max_jerk_rad_s3: float = Field(20.0, gt=0, le=5000.0)
    """rad/s³, all joints"""


class SupervisorConfig(Strict):
    """Stop thresholds of the safety supervisor (:mod:`align_ctrl.supervisor`)."""

    # Upper bounds: a limit beyond them switches its check off (docs/configuration.md).
    sensor_timeout_s: float = Field(0.05, gt=0, le=0.2)
    """s, without a valid F/T sample"""
    invalid_samples_to_stop: int = Field(5, ge=1, le=200)
    """-, F/T samples with an error status in a row"""
    stop_on_saturation: bool = True
    """-, stop on the first saturated F/T sample (off: simulated arm only)"""
    max_force_N: float = Field(250.0, gt=0, le=1000.0)
    """N, |f| at the sensor (far above a grasp's forces; Axia80 Fz: 900 N)"""
    max_torque_Nm: float = Field(8.0, gt=0, le=40.0)
    """N·m, |τ| at the sensor (Axia80: 20 per axis)"""
    max_total_tilt_deg: float = Field(20.0, gt=0, le=30.0)
    """deg, from the start pose (the QP keeps [controller]'s)"""
    max_total_shift_m: float = Field(0.03, gt=0, le=0.05)
    """m, from the start pose (the QP keeps [controller]'s)"""
    stop_on_estimator_alarm: bool = True
    """-, stop when the estimator's residual alarm fires"""
    qp_failures_to_stop: int = Field(3, ge=1, le=100)
    """-, QP failures in a row"""
    joint_limit_margin_deg: float = Field(1.0, ge=0, le=30.0)
    """deg, stop this close to a joint limit"""
    startup_grace_s: float = Field(0.1, ge=0, le=1.0)
    """s, before the staleness check starts"""
