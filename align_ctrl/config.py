"""Validated configuration: pydantic models over TOML — the one place every default lives.

Two kinds of section, kept apart on purpose:

* **What the controller believes** (``[contact]``, ``[robot]``, ``[hardware] sensor_rpy_deg``)
  and **how it is tuned** (``[estimator]``, ``[closed_loop]``, ``[controller]``,
  ``[smoothing]``, ``[supervisor]``, ``[runner]``, ``[hardware]``);
* **What the simulator simulates** (``[world]``): the valve, the grasp, the arm's compliance
  and true calibration, the sensor's placement and errors. The real robot ignores it.

Every default is written once, in a ``Field`` below; ``config/default.toml`` is generated from
these models (``align-ctrl config show --toml``, a test keeps the file equal to
the output). Each field's description starts with its unit (``-`` for none), then says what
it is. Units are SI; a key that is not SI says so in its name (``*_deg``).

Settings objects of the modules (``EstimatorSettings``, ``ControllerSettings``, …) carry no
defaults of their own: they are built from these models by ``to_settings()`` and friends.
"""

from __future__ import annotations

import math
import textwrap
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from align_ctrl import registry
from align_ctrl.controller import ControllerSettings
from align_ctrl.estimator import EstimatorSettings
from align_ctrl.gen3 import TOOL_OFFSET_2F85
from align_ctrl.kinematics import (
    N_JOINTS,
    N_ORIGINS,
    PAPER_TABLE2,
    Gen3Kinematics,
    KinematicCalibration,
)
from align_ctrl.model import ValveContact
from align_ctrl.supervisor import SupervisorSettings

__all__ = [
    "AlignConfig",
    "ConfigError",
    "ContactConfig",
    "EstimatorConfig",
    "KinematicCalibrationConfig",
    "RobotConfig",
    "WorldConfig",
    "config_sources",
    "flatten",
    "load_config",
    "load_kinematic_calibration",
    "parse_config",
    "parse_override",
    "read_toml",
    "to_toml",
]

MODES = ("estimator", "admittance", "open-loop")


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the field and the fix."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _three(value: Any, unit: str) -> Any:
    if isinstance(value, list | tuple) and len(value) != 3:
        raise ValueError(f"needs exactly 3 values [x, y, z] in {unit}, not {len(value)}")
    return value


def _six(value: Any) -> Any:
    if isinstance(value, list | tuple) and len(value) != 6:
        raise ValueError(f"needs exactly 6 values [fx, fy, fz, tx, ty, tz], not {len(value)}")
    return value


# -- the controller's beliefs ------------------------------------------------------------------


class SpringsConfig(_Strict):
    """The two contact springs of paper Sec. II (values of its Fig. 3)."""

    k: float = Field(1.0e4, gt=0, description="N/m, stiffness of each finger-pad spring")
    r_gripper: float = Field(0.045, gt=0, description="m, radius r_G of the finger contacts")
    r_valve: float = Field(0.043, gt=0, description="m, radius r_V of the valve at the contacts")

    def to_model(self, offset: tuple[float, float, float]) -> ValveContact:
        """The :class:`ValveContact` of these springs, gripper centre at ``offset`` (m)."""
        return ValveContact(k=self.k, r_gripper=self.r_gripper, r_valve=self.r_valve, offset=offset)


class ContactConfig(SpringsConfig):
    """What the controller believes of the contact (the estimator uses K = 2 k r_G r_V);
    ``offset`` is the grasp of the model figures and synthetic recorded turns."""

    offset: tuple[float, float, float] = Field(
        (0.005, 0.005, 0.005),
        description="m, gripper centre p_G in the valve frame (figure, synth-run)",
    )

    @field_validator("offset", mode="before")
    @classmethod
    def _three_components(cls, value: Any) -> Any:
        return _three(value, "m")

    def to_model(self, offset: tuple[float, float, float] | None = None) -> ValveContact:
        """The :class:`ValveContact` of these springs at ``offset`` (m; ``None``: this
        section's ``offset`` key)."""
        return super().to_model(self.offset if offset is None else offset)


class KinematicCalibrationConfig(_Strict):
    """δq and δl of paper eq. (17) / Table II (conventions in :mod:`align_ctrl.kinematics`)."""

    dq: list[float] = Field(
        default_factory=lambda: [0.0] * N_JOINTS,
        description="rad, added to the readings of joints 1..7",
    )
    dl: list[list[float]] = Field(
        default_factory=lambda: [[0.0, 0.0, 0.0] for _ in range(N_ORIGINS)],
        description="m, added to the origins of joints 1..7 and the end effector, parent frame",
    )

    @field_validator("dq")
    @classmethod
    def _seven(cls, value: list[float]) -> list[float]:
        if len(value) != N_JOINTS:
            raise ValueError(f"needs {N_JOINTS} values (joints 1..7), not {len(value)}")
        return value

    @field_validator("dl")
    @classmethod
    def _eight_by_three(cls, value: list[list[float]]) -> list[list[float]]:
        if len(value) != N_ORIGINS or any(len(row) != 3 for row in value):
            shape = [len(row) for row in value]
            raise ValueError(
                f"needs {N_ORIGINS} rows [x, y, z] (joints 1..7, end effector); got rows of"
                f" lengths {shape}"
            )
        return value

    def to_calibration(self) -> KinematicCalibration:
        return KinematicCalibration(dq=self.dq, dl=self.dl)

    @classmethod
    def of(cls, calibration: KinematicCalibration) -> KinematicCalibrationConfig:
        return cls(dq=calibration.dq.tolist(), dl=calibration.dl.tolist())


def _table2() -> KinematicCalibrationConfig:
    return KinematicCalibrationConfig.of(PAPER_TABLE2)


class RobotConfig(_Strict):
    """The controller's model of the arm: tool frame and kinematic calibration."""

    tool_offset: tuple[float, float, float] = Field(
        TOOL_OFFSET_2F85,
        description="m, tool frame (centre between the fingers) in end_effector_link (2F-85)",
    )
    calibration: KinematicCalibrationConfig = Field(
        default_factory=_table2,
        description="-, δq/δl the controller believes (default: the paper's Table II; all"
        " zeros: the nominal model; your robot: `align-ctrl calibrate kinematics`)",
    )
    calibration_file: str | None = Field(
        None, description="-, TOML file with a [robot.calibration] table, relative to this file"
    )
    joint_stiffness_Nm_per_deg: float = Field(
        0.5,
        gt=0,
        description="N·m/deg, the stiffness of every joint the controller believes (Gen3"
        " low-compliance mode, paper III-A; 1e9: a rigid arm); scales the lateral force law",
    )

    @field_validator("tool_offset", mode="before")
    @classmethod
    def _three_components(cls, value: Any) -> Any:
        return _three(value, "m")

    @model_validator(mode="after")
    def _one_source(self) -> RobotConfig:
        if "calibration" in self.model_fields_set and self.calibration_file is not None:
            raise ValueError("give either calibration or calibration_file, not both")
        return self

    def kinematics(self) -> Gen3Kinematics:
        """The arm model the controller uses."""
        return Gen3Kinematics(self.calibration.to_calibration(), tool_offset=self.tool_offset)


# -- tuning -------------------------------------------------------------------------------------


class EstimatorConfig(_Strict):
    """The online misalignment estimator (:mod:`align_ctrl.estimator`, docs/estimator.md)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=True)

    harmonics: int = Field(
        4, ge=1, le=12, description="-, harmonics of 2θ in the loop basis (enough to |n| = 0.42)"
    )
    torque_noise_Nm: float = Field(
        2.5e-4, gt=0, description="N·m, prior torque noise std (Mini40 SI-20-1); data take over"
    )
    torque_scale_rel_std: float = Field(
        0.5, gt=0, description="-, relative std of k (0.5: k known to ±50 %)"
    )
    bias_prior_std_Nm: float = Field(
        0.1, gt=0, description="N·m, prior std of the untared torque bias"
    )
    misalignment_prior_std: float = Field(0.3, gt=0, description="-, prior std of n1, n2")
    tilt_noise_rad: float = Field(
        1e-4, gt=0, description="rad, std of the reported gripper axis z_G (FK of the encoders)"
    )
    k_learning_snr: float = Field(
        10.0, gt=0, description="-, learn k from tilt only once RMS tilt > this × tilt noise"
    )
    k_learning_min_tilt_rad: float = Field(
        0.0, ge=0, description="rad, ... and > this RMS tilt (closed loop: above the wobble)"
    )
    k_learning_after_ready: bool = Field(
        False,
        description="-, count tilt for learning k only once the estimate is ready (closed"
        " loop: nothing tilts the gripper before, so earlier tilt is the arm's compliance)",
    )
    tilt_filter_s: float = Field(
        0.05, gt=0, description="s, low-pass time constant on z_G before forming Δn"
    )
    forgetting_time_s: float = Field(
        math.inf, gt=0, description="s, forget old data with this time constant (inf: never)"
    )
    solve_interval: int = Field(50, ge=1, description="-, samples between Gauss-Newton refits")
    gauss_newton_iterations: int = Field(
        2, ge=1, le=20, description="-, iterations per refit (warm-started)"
    )
    spread_refit: bool = Field(
        True, description="-, refit in gauss_newton_iterations + 3 pieces, one per sample (1 kHz)"
    )
    refit_worker: bool = Field(
        False, description="-, solve refits in a worker process instead (same results)"
    )
    refit_publish_samples: int = Field(
        0, ge=0, description="-, samples from a refit's start to its use (0: when solved)"
    )
    ready_direction_std_deg: float = Field(
        0.5, gt=0, description="deg, direction std below which the estimate is ready ..."
    )
    ready_min_turns: float = Field(
        0.25, ge=0, description="turns, ... once the data span this much rotation"
    )
    residual_window: int = Field(10, ge=1, description="-, samples in the residual monitor")
    residual_alarm_sigma: float = Field(
        8.0, gt=0, description="-, alarm at this many noise stds of window RMS residual ..."
    )
    residual_floor_Nm: float = Field(
        0.02, gt=0, description="N·m, ... or this floor, whichever is larger ..."
    )
    residual_loop_fraction: float = Field(
        0.05,
        ge=0,
        description="-, ... or this fraction of the loop's recent peak |τ_xy| (model error"
        " grows with the loop: ~1.5 % of it at 15° in closed loop)",
    )

    @field_validator("*")
    @classmethod
    def _no_nan(cls, value: Any) -> Any:
        if isinstance(value, float) and math.isnan(value):
            raise ValueError("must be a number, not nan")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> EstimatorConfig:
        try:  # the settings check the keys together (e.g. refit_worker needs spread_refit)
            self.to_settings()
        except ValueError as error:
            raise ValueError(str(error).replace("EstimatorSettings.", "")) from None
        return self

    def to_settings(self) -> EstimatorSettings:
        values = self.model_dump()
        values["ready_direction_std_rad"] = math.radians(values.pop("ready_direction_std_deg"))
        return EstimatorSettings(**values)


def _closed_loop_overrides() -> dict[str, Any]:
    # Follow the current misalignment (forgetting) while the controller tilts; learn k only
    # from the controller's own tilts (after ready, above the wobble); form Δn from a z_G
    # low-pass short against the tilt rate (its lag times K is a residual: 0.27 N·m at
    # 8°/s with 50 ms); refit on the second core.
    return {
        "forgetting_time_s": 1.0,
        "residual_floor_Nm": 0.05,
        "k_learning_min_tilt_rad": 0.003,
        "k_learning_after_ready": True,
        "tilt_filter_s": 0.002,
        "ready_min_turns": 0.1,
        "refit_worker": True,
        "refit_publish_samples": 20,
    }


class ClosedLoopConfig(_Strict):
    """What changes in the estimator when it runs inside the loop (keys of [estimator])."""

    estimator: dict[str, Any] = Field(
        default_factory=_closed_loop_overrides,
        description="-, overrides of [estimator] keys while the loop runs",
    )

    @field_validator("estimator")
    @classmethod
    def _known_keys(cls, value: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(value) - set(EstimatorConfig.model_fields))
        if unknown:
            raise ValueError(f"unknown [estimator] keys {unknown}")
        EstimatorConfig(**value)  # each value valid on its own
        return value


class ControllerConfig(_Strict):
    """The QP admittance controller (:mod:`align_ctrl.controller`, docs/controller.md)."""

    mode: Literal["estimator", "admittance", "open-loop"] = Field(
        "estimator",
        description="-, estimator: tilt to the estimated axis; admittance: tilt rate ∝"
        " filtered torque (baseline); open-loop: turn only (the paper's experiment)",
    )
    turn_rate_rad_s: float = Field(
        2.0 * math.pi / 10.0,
        description="rad/s, about the gripper axis (sign = direction; 2π/10: 10 s per turn)",
    )
    tilt_gain_per_s: float = Field(
        12.0, gt=0, description="1/s, tilt rate per rad of estimated misalignment"
    )
    max_tilt_rate_deg_s: float = Field(8.0, gt=0, description="deg/s, bound on the tilt rate")
    max_total_tilt_deg: float = Field(
        17.0, gt=0, description="deg, largest tilt from the start (the envelope is 0-15°)"
    )
    force_gain_m_per_Ns: float = Field(
        2.0e-4, ge=0, description="(m/s)/N, lateral force admittance"
    )
    max_lateral_speed_m_s: float = Field(
        5.0e-3, gt=0, description="m/s, bound on the lateral correction speed"
    )
    max_total_shift_m: float = Field(0.02, gt=0, description="m, largest shift from the start")
    posture_gain_per_s: float = Field(
        0.5, ge=0, description="1/s, null-space pull to the start posture"
    )
    posture_joints: tuple[bool, bool, bool, bool, bool, bool, bool] = Field(
        (True, True, True, True, True, True, False),
        description="-, joints the posture task pulls (joint 7 turns the valve: left free)",
    )
    position_limit_horizon_s: float = Field(
        0.1, gt=0, description="s, horizon T of position bounds: dx/dt <= (x_max - x)/T"
    )
    velocity_scale: float = Field(
        0.6, gt=0, le=1, description="-, fraction of the joint velocity limits the QP may use"
    )
    weight_turn: float = Field(1.0, gt=0, description="1/(rad/s)², turn task weight")
    weight_tilt: float = Field(1.0, gt=0, description="1/(rad/s)², tilt task weight")
    weight_translation: float = Field(10.0, gt=0, description="1/(m/s)², translation task weight")
    weight_posture: float = Field(0.1, ge=0, description="1/(rad/s)², posture task weight")
    damping: float = Field(1.0e-6, gt=0, description="1/(rad/s)², Tikhonov weight on |dq|²")
    backend: str = Field(
        "osqp", description='-, QP solver: "osqp" (persistent) or "qpsolvers:<solver>"'
    )
    solver_eps: float = Field(1.0e-6, gt=0, description="-, OSQP absolute/relative tolerance")
    solver_max_iter: int = Field(1000, ge=1, description="-, OSQP iteration cap")
    osqp_polishing: bool = Field(False, description="-, OSQP solution polishing")
    admittance_gain: float = Field(
        0.02,
        ge=0,
        description="rad/s per N·m, admittance baseline: tilt rate per filtered torque",
    )
    admittance_filter_s: float = Field(
        1.0, gt=0, description="s, admittance baseline: torque low-pass time constant"
    )
    turn_torque_limit_Nm: float = Field(
        3.4,
        gt=0,
        description="N·m, the turn stops while a sensor torque axis reads above this (inside"
        " the sensor's range: 4 N·m for a Mini40 SI-80-4) ...",
    )
    turn_torque_band_Nm: float = Field(
        0.8,
        gt=0,
        description="N·m, ... and slows linearly over this band below it; before the estimate"
        " is ready the estimator mode then tilts by the torque admittance (coarse correction)",
    )

    @field_validator("turn_rate_rad_s")
    @classmethod
    def _nonzero(cls, value: float) -> float:
        if value == 0 or not math.isfinite(value):
            raise ValueError("must be finite and nonzero (rad/s)")
        return value

    def to_settings(
        self, *, joint_stiffness_Nm_per_deg: float, contact_k_N_per_m: float
    ) -> ControllerSettings:
        """The controller's settings, with the beliefs it needs from ``[robot]`` and
        ``[contact]`` (:meth:`AlignConfig.controller_settings` passes them)."""
        return ControllerSettings(
            turn_rate_rad_s=self.turn_rate_rad_s,
            tilt_gain_per_s=self.tilt_gain_per_s,
            max_tilt_rate_rad_s=math.radians(self.max_tilt_rate_deg_s),
            max_total_tilt_rad=math.radians(self.max_total_tilt_deg),
            force_gain_m_per_Ns=self.force_gain_m_per_Ns,
            arm_joint_compliance_rad_per_Nm=math.radians(1.0) / joint_stiffness_Nm_per_deg,
            contact_lateral_stiffness_N_per_m=2.0 * contact_k_N_per_m,
            max_lateral_speed_m_s=self.max_lateral_speed_m_s,
            max_total_shift_m=self.max_total_shift_m,
            posture_gain_per_s=self.posture_gain_per_s,
            posture_joints=tuple(self.posture_joints),
            position_limit_horizon_s=self.position_limit_horizon_s,
            velocity_scale=self.velocity_scale,
            weight_turn=self.weight_turn,
            weight_tilt=self.weight_tilt,
            weight_translation=self.weight_translation,
            weight_posture=self.weight_posture,
            damping=self.damping,
            backend=self.backend,
            solver_eps=self.solver_eps,
            solver_max_iter=self.solver_max_iter,
            osqp_polishing=self.osqp_polishing,
        )


class SmoothingConfig(_Strict):
    """Ruckig limits on the joint references (:mod:`align_ctrl.smoothing`)."""

    velocity_fraction: float = Field(0.5, gt=0, le=1, description="-, of the joint v_max")
    max_acceleration_rad_s2: float = Field(2.0, gt=0, description="rad/s², all joints")
    max_jerk_rad_s3: float = Field(20.0, gt=0, description="rad/s³, all joints")


class SupervisorConfig(_Strict):
    """Stop thresholds of the safety supervisor (:mod:`align_ctrl.supervisor`)."""

    sensor_timeout_s: float = Field(0.05, gt=0, description="s, without a valid F/T sample")
    invalid_samples_to_stop: int = Field(
        5, ge=1, description="-, F/T samples with an error status in a row"
    )
    stop_on_saturation: bool = Field(True, description="-, stop on the first saturated F/T sample")
    max_force_N: float = Field(
        250.0, gt=0, description="N, |f| at the sensor (5 mm offset: ~4.5 N on the Gen3)"
    )
    max_torque_Nm: float = Field(8.0, gt=0, description="N·m, |τ| at the sensor")
    max_total_tilt_deg: float = Field(
        20.0, gt=0, description="deg, from the start pose (the QP keeps [controller]'s)"
    )
    max_total_shift_m: float = Field(
        0.03, gt=0, description="m, from the start pose (the QP keeps [controller]'s)"
    )
    stop_on_estimator_alarm: bool = Field(
        True, description="-, stop when the estimator's residual alarm fires"
    )
    qp_failures_to_stop: int = Field(3, ge=1, description="-, QP failures in a row")
    joint_limit_margin_deg: float = Field(
        1.0, ge=0, description="deg, stop this close to a joint limit"
    )
    startup_grace_s: float = Field(0.1, ge=0, description="s, before the staleness check starts")

    def to_settings(self) -> SupervisorSettings:
        values = self.model_dump()
        values["max_total_tilt_rad"] = math.radians(values.pop("max_total_tilt_deg"))
        values["joint_limit_margin_rad"] = math.radians(values.pop("joint_limit_margin_deg"))
        return SupervisorSettings(**values)


class RunnerConfig(_Strict):
    """How the control loop keeps time (:mod:`align_ctrl.loop`)."""

    rate_hz: float = Field(1000.0, gt=0, le=4000, description="Hz, control rate")
    turns: float = Field(1.0, gt=0, le=20, description="turns, of the valve per run")
    spin_s: float = Field(
        8.0e-4, ge=0, description="s, busy-wait before each deadline (after sleeping)"
    )
    sched_fifo_priority: int | None = Field(
        80, ge=1, le=99, description="-, SCHED_FIFO priority if permitted (none: leave)"
    )
    cpu: int | None = Field(None, ge=0, description="-, CPU to pin the loop to (none: leave)")
    freeze_gc: bool = Field(True, description="-, gc.freeze() after set-up, no collection")
    timer_slack_ns: int = Field(1000, ge=1, description="ns, timer slack asked of prctl")
    max_stop_s: float = Field(5.0, gt=0, description="s, longest smooth stop")

    @model_validator(mode="after")
    def _spin_within_a_period(self) -> RunnerConfig:
        if not self.spin_s < 1.0 / self.rate_hz:
            raise ValueError(
                f"spin_s = {self.spin_s} s must be shorter than one period (1/rate_hz ="
                f" {1.0 / self.rate_hz:.6g} s): lower spin_s or rate_hz"
            )
        return self

    @property
    def dt(self) -> float:
        """The control period, s."""
        return 1.0 / self.rate_hz


class HardwareConfig(_Strict):
    """Which drivers the loop talks to, and their options (passed through).

    A driver is a name registered under the entry-point group ``align_ctrl.arms`` or
    ``align_ctrl.sensors`` (:mod:`align_ctrl.registry`; the descriptions below name the
    built-in ones). Its options are checked here, against the driver's ``Options`` model, so
    a misspelt or mistyped option is an error of the file, not of the device. Whether a
    driver is simulated (``simulated`` on its class) decides what needs what: a simulated
    sensor measures a simulated world, an emulated one is fed by it."""

    # Documentation only: the names accepted are those registered (registry.names).
    arm: str = Field("sim", description="-, arm driver: sim, kortex")
    sensor: str = Field("sim", description="-, F/T driver: sim, netft-udp, netft-can")
    arm_options: dict[str, Any] = Field(default_factory=dict, description="-, driver keywords")
    sensor_options: dict[str, Any] = Field(default_factory=dict, description="-, driver keywords")
    emulate_sensor: bool = Field(
        False, description="-, sim arm only: serve the world's F/T through a device emulator"
    )
    sensor_rpy_deg: tuple[float, float, float] | None = Field(
        None,
        description="deg, the controller's belief of the sensor frame in the base frame (roll,"
        " pitch, yaw; fixed axes x-y-z); required with a real sensor; none with the sim: the"
        " simulated set-up's nominal mounting (the valve frame)",
    )

    @field_validator("arm")
    @classmethod
    def _arm(cls, value: str) -> str:
        return registry.check("arm", value)  # a RegistryError (ValueError) lists the names

    @field_validator("sensor")
    @classmethod
    def _sensor(cls, value: str) -> str:
        return registry.check("sensor", value)

    @model_validator(mode="after")
    def _consistent(self) -> HardwareConfig:
        # One error with every problem: the options of both drivers and how they fit.
        problems = self._option_problems("arm") + self._option_problems("sensor")
        reason = self._inconsistency()
        if reason:
            problems.append(self._problem((), "value_error", reason, self.model_dump()))
        if problems:
            raise ValidationError.from_exception_data(type(self).__name__, problems)
        return self

    def _inconsistency(self) -> str | None:
        arm_simulated = registry.simulated("arm", self.arm)
        sensor_simulated = registry.simulated("sensor", self.sensor)
        if self.emulate_sensor and not arm_simulated:
            return "emulate_sensor needs arm = 'sim' (the emulator is fed by the world)"
        if self.emulate_sensor and sensor_simulated:
            return "emulate_sensor needs a protocol driver (netft-udp or netft-can)"
        if sensor_simulated and not arm_simulated:
            return (
                f"sensor = {self.sensor!r} needs arm = 'sim' (the simulated sensor measures the"
                " simulated valve). Fix: name the real sensor's driver."
            )
        real = not arm_simulated or not (sensor_simulated or self.emulate_sensor)
        if real and self.sensor_rpy_deg is None:
            return (
                "sensor_rpy_deg is required with real devices: measure the F/T sensor's"
                " mounting in the base frame (deg, roll pitch yaw)"
            )
        return None

    def _option_problems(self, kind: Literal["arm", "sensor"]) -> list[dict[str, Any]]:
        """``{kind}_options`` checked against the driver's ``Options`` model, as errors at
        ``hardware.{kind}_options.KEY``. Behind a device emulator the world gives the
        connection (host, ports, bus), so options it would give may be missing here."""
        name, options = getattr(self, kind), getattr(self, f"{kind}_options")
        driver = registry.load(kind, name)
        try:
            driver.Options.model_validate(options)
        except ValidationError as error:
            partial = kind == "sensor" and self.emulate_sensor
            items = [e for e in error.errors() if not (partial and e["type"] == "missing")]
            return [self._option_problem(kind, name, driver, item) for item in items]
        return []

    @staticmethod
    def _option_problem(kind: str, name: str, driver: Any, item: Any) -> dict[str, Any]:
        message = item["msg"]
        fields = driver.Options.model_fields
        if item["type"] == "missing" and item["loc"][0] in fields:
            what = fields[item["loc"][0]].description or "no default"
            message = f"required by the {kind} driver {name!r} ({what})"
        if item["type"] == "extra_forbidden":
            known = ", ".join(driver.Options.model_fields)
            message = f"not an option of the {kind} driver {name!r}; its options: {known}"
            if not known:
                where = " (the simulated world is configured in [world])"
                message = f"the {kind} driver {name!r} takes no options" + (
                    where if getattr(driver, "simulated", False) else ""
                )
        loc = (f"{kind}_options", *item["loc"])
        return HardwareConfig._problem(loc, item["type"], message, item["input"])

    @staticmethod
    def _problem(loc: tuple, kind: str, message: str, value: Any) -> dict[str, Any]:
        """One error for :meth:`ValidationError.from_exception_data` (the message as given)."""
        error = PydanticCustomError(kind, "{message}", {"message": message})
        return {"type": error, "loc": loc, "input": value}


# -- the simulated world ------------------------------------------------------------------------


class ValveBearingConfig(_Strict):
    """The valve's bearing in the simulated world."""

    coulomb_Nm: float = Field(
        0.0, ge=0, description="N·m, Coulomb friction (torque the bearing holds)"
    )
    viscous_Nms: float = Field(0.0, ge=0, description="N·m·s, viscous friction")


class WorldSensorConfig(_Strict):
    """The simulated F/T sensor under the valve (defaults: ATI Mini40 SI-80-4, the Mini40
    calibration whose 4 N·m covers the paper's loop at 5°; its noise ~1.5 counts, as
    measured for an SI-40-2 at 1.2-2.2 × its resolution, docs/reference: ati_ft.md)."""

    mount_rpy_deg: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0),
        description="deg, the sensor frame in the valve frame (roll, pitch, yaw; fixed axes"
        " x-y-z); the controller believes the nominal mounting (0, 0, 0)",
    )
    force_noise_N: float = Field(0.03, ge=0, description="N, white noise std per axis")
    torque_noise_Nm: float = Field(7.5e-4, ge=0, description="N·m, white noise std per axis")
    bias: tuple[float, float, float, float, float, float] = Field(
        (0.0,) * 6, description="N and N·m, untared bias [fx, fy, fz, tx, ty, tz]"
    )
    gain: tuple[float, float, float, float, float, float] = Field(
        (1.0,) * 6, description="-, per-axis gain error [fx, fy, fz, tx, ty, tz]"
    )
    force_resolution_N: float = Field(1.0 / 50.0, gt=0, description="N, one count")
    torque_resolution_Nm: float = Field(1.0 / 2000.0, gt=0, description="N·m, one count")
    latency_s: float = Field(0.0, ge=0, description="s, from the contact to the sample")
    range: tuple[float, float, float, float, float, float] = Field(
        (80.0, 80.0, 240.0, 4.0, 4.0, 4.0),
        description="N and N·m, calibrated range per axis [fx, fy, fz, tx, ty, tz] (SI-20-1:"
        " 20, 20, 60, 1, 1, 1; SI-40-2: 40, 40, 120, 2, 2, 2); beyond it a sample saturates",
    )

    @field_validator("bias", "gain", "range", mode="before")
    @classmethod
    def _six_components(cls, value: Any) -> Any:
        return _six(value)

    @field_validator("range")
    @classmethod
    def _positive_range(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not all(math.isfinite(v) and v > 0 for v in value):
            raise ValueError("every axis's range must be a finite number > 0 (N, N·m)")
        return value


class WorldConfig(_Strict):
    """What the simulator simulates: the truth the controller must find, never reads."""

    engine: Literal["paper"] = Field(
        "paper",
        description="-, the physics: paper (quasi-static compliant Gen3 + two springs)",
    )
    misalignment_deg: float = Field(
        5.0, ge=0, le=15, description="deg, tilt between gripper and valve axes at the start"
    )
    misalignment_direction_deg: float = Field(
        0.0, description="deg, direction of that tilt in the valve frame"
    )
    offset: tuple[float, float, float] = Field(
        (0.005, 0.0, 0.0), description="m, gripper centre in the valve frame at the start"
    )
    q_start_deg: tuple[float, float, float, float, float, float, float] = Field(
        (0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0),
        description="deg, joint positions of the grasp (joints 1..7)",
    )
    joint_stiffness_Nm_per_deg: float = Field(
        0.5, gt=0, description="N·m/deg, every joint (Gen3 low-compliance mode, paper III-A)"
    )
    tool_offset: tuple[float, float, float] = Field(
        TOOL_OFFSET_2F85, description="m, true tool frame in end_effector_link"
    )
    calibration: KinematicCalibrationConfig = Field(
        default_factory=_table2, description="-, the arm's true δq/δl (the paper's Table II)"
    )
    contact: SpringsConfig = Field(
        default_factory=SpringsConfig, description="-, the true contact springs"
    )
    valve: ValveBearingConfig = Field(
        default_factory=ValveBearingConfig, description="-, the valve's bearing"
    )
    sensor: WorldSensorConfig = Field(
        default_factory=WorldSensorConfig, description="-, the F/T sensor under the valve"
    )
    newton_iterations: int = Field(
        1, ge=1, le=20, description="-, Gauss-Newton iterations per tick of the quasi-static solve"
    )
    seed: int = Field(0, ge=0, description="-, seed of the sensor noise")

    @field_validator("offset", "tool_offset", mode="before")
    @classmethod
    def _three_components(cls, value: Any) -> Any:
        return _three(value, "m")

    @property
    def misalignment(self) -> tuple[float, float]:
        """(n1, n2): the valve axis seen from the gripper at the start pose (slopes)."""
        n_abs = math.tan(math.radians(self.misalignment_deg))
        beta = math.radians(self.misalignment_direction_deg)
        return (n_abs * math.cos(beta), n_abs * math.sin(beta))


class AlignConfig(_Strict):
    """The whole configuration: the controller's beliefs and tuning, and the simulated world.

    Sections are built on first use (``default_factory``), not when this module is imported:
    checking ``[hardware]`` asks the registry about the named drivers.
    """

    contact: ContactConfig = Field(default_factory=ContactConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig)
    closed_loop: ClosedLoopConfig = Field(default_factory=ClosedLoopConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    smoothing: SmoothingConfig = Field(default_factory=SmoothingConfig)
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    runner: RunnerConfig = Field(default_factory=RunnerConfig)
    hardware: HardwareConfig = Field(default_factory=HardwareConfig)
    world: WorldConfig = Field(default_factory=WorldConfig)

    @model_validator(mode="after")
    def _loop_estimator_consistent(self) -> AlignConfig:
        try:
            self.loop_estimator_settings()
        except ValidationError as error:
            problems = "; ".join(item["msg"] for item in error.errors())
            message = f"[estimator] with the [closed_loop.estimator] overrides: {problems}"
            raise ValueError(message) from None
        return self

    def controller_settings(self) -> ControllerSettings:
        """[controller] with the beliefs it uses from [robot] (joint stiffness) and [contact]."""
        return self.controller.to_settings(
            joint_stiffness_Nm_per_deg=self.robot.joint_stiffness_Nm_per_deg,
            contact_k_N_per_m=self.contact.k,
        )

    def loop_estimator_settings(self) -> EstimatorSettings:
        """[estimator] with the [closed_loop.estimator] overrides, as the loop uses it."""
        values = {**self.estimator.model_dump(), **self.closed_loop.estimator}
        return EstimatorConfig(**values).to_settings()

    def overlay(self, overrides: Mapping[str, Any]) -> AlignConfig:
        """This configuration with dotted keys replaced (``{"controller.tilt_gain_per_s": 2}``),
        validated as a whole (a :class:`ConfigError` names a bad key)."""
        data = self.model_dump()
        for key, value in overrides.items():
            _set_dotted(data, key, value)
        return parse_config(data, source="overrides")


# -- reading, overriding, telling where a value came from ---------------------------------------


def _describe(error: ValidationError, source: str) -> str:
    lines = [f"invalid configuration in {source}:"]
    for item in error.errors():
        loc = ".".join(str(part) for part in item["loc"]) or "(top level)"
        got = item.get("input")
        if item["type"] == "extra_forbidden":
            hint = " Fix: remove it or check its spelling against config/default.toml."
        else:
            hint = " Fix: see the commented value in config/default.toml."
        lines.append(f"  {loc}: {item['msg']} (got {got!r}).{hint}")
    return "\n".join(lines)


def parse_config(data: dict[str, Any], source: str = "<dict>") -> AlignConfig:
    """Validate a mapping (as read from TOML) into an :class:`AlignConfig`."""
    try:
        return AlignConfig.model_validate(data)
    except ValidationError as error:
        raise ConfigError(_describe(error, source)) from None


def read_toml(
    path: Path, kind: str = "configuration file", template: str = "config/default.toml"
) -> dict[str, Any]:
    """The table of a TOML file; a :class:`ConfigError` that says what to fix if it is
    missing, unreadable or not TOML (``kind`` and ``template`` name the file in the messages).
    """
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"{kind} {path} does not exist. Fix: pass an existing TOML file "
            f"({template} is a template)."
        ) from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"cannot read {kind} {path}: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path} is not valid TOML: {error}") from None
    return data


def load_kinematic_calibration(path: str | Path) -> KinematicCalibration:
    """Read the ``[robot.calibration]`` table of a TOML file (as ``calibrate`` writes it)."""
    path = Path(path)
    data = read_toml(
        path,
        kind="calibration file (robot.calibration_file)",
        template="config/calibration_table2.toml",
    )
    table = data.get("robot", {}).get("calibration")
    if table is None:
        raise ConfigError(
            f"{path} has no [robot.calibration] table. Fix: write it with"
            " `align-ctrl calibrate kinematics` or copy config/calibration_table2.toml."
        )
    known = set(KinematicCalibrationConfig.model_fields)
    core = {key: value for key, value in table.items() if key in known}
    try:
        return KinematicCalibrationConfig.model_validate(core).to_calibration()
    except ValidationError as error:
        raise ConfigError(_describe(error, f"{path} [robot.calibration]")) from None


def parse_override(text: str) -> tuple[str, Any]:
    """``"section.key=value"`` → (dotted key, value); the value is read as TOML (numbers,
    booleans, arrays, quoted strings), a bare word as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: write KEY=VALUE, e.g. controller.tilt_gain_per_s=2.5")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def _set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {key}: {part} is a value, not a section")
        node = child
    node[parts[-1]] = value


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def flatten(data: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every leaf of a nested mapping."""
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            yield from flatten(value, f"{name}.")
        else:
            yield name, value


def _file_data(path: Path) -> dict[str, Any]:
    data = read_toml(path)
    robot = data.get("robot")
    calib_file = robot.get("calibration_file") if isinstance(robot, dict) else None
    if isinstance(calib_file, str):
        # A calibration file is read here, so a loaded configuration carries it inline.
        if "calibration" in robot:
            raise ConfigError(
                f"invalid configuration in {path}:\n  robot: give either calibration or"
                " calibration_file, not both. Fix: remove one of them."
            )
        calib_path = Path(calib_file)
        if not calib_path.is_absolute():
            calib_path = path.parent / calib_path
        calibration = load_kinematic_calibration(calib_path)
        robot = {k: v for k, v in robot.items() if k != "calibration_file"}
        robot["calibration"] = {"dq": calibration.dq.tolist(), "dl": calibration.dl.tolist()}
        data = {**data, "robot": robot}
    return data


def load_config(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> AlignConfig:
    """The configuration of a TOML file (``None``: the embedded defaults) with ``overrides``
    (dotted keys → values, from the command line) on top; validated as a whole.

    A ``robot.calibration_file`` is resolved relative to the configuration file, read and
    validated here, so a loaded configuration always carries its calibration inline.
    """
    data: dict[str, Any] = {} if path is None else _file_data(Path(path))
    source = "the embedded defaults" if path is None else str(path)
    if overrides:
        flags: dict[str, Any] = {}
        for key, value in overrides.items():
            _set_dotted(flags, key, value)
        data = _merge(data, flags)
        source += " with the command-line overrides"
    return parse_config(data, source=source)


def config_sources(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> list[tuple[str, Any, str]]:
    """(dotted key, effective value, where it came from: ``default``, ``file`` or ``flag``)
    for every key of the effective configuration, in schema order."""
    config = load_config(path, overrides)
    file_keys = set() if path is None else {key for key, _ in flatten(_file_data(Path(path)))}
    flag_keys = set(overrides or {})

    def origin(key: str) -> str:
        def covered(keys: set[str]) -> bool:
            return any(key == k or key.startswith(k + ".") or k.startswith(key + ".") for k in keys)

        if covered(flag_keys):
            return "flag"
        if covered(file_keys):
            return "file"
        return "default"

    return [(key, value, origin(key)) for key, value in _leaves(config)]


def _leaves(model: BaseModel, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every key of the schema (tables of free keys as one leaf each
    key, calibration tables as one leaf per array)."""
    for name in type(model).model_fields:
        value = getattr(model, name)
        key = f"{prefix}{name}"
        if isinstance(value, BaseModel):
            yield from _leaves(value, f"{key}.")
        elif isinstance(value, dict):
            if value:
                for sub, item in value.items():
                    yield f"{key}.{sub}", item
            else:
                yield key, value
        else:
            yield key, value


# -- writing the configuration as a commented TOML file -----------------------------------------

_HEADER = """\
# align-ctrl configuration: the embedded defaults, spelled out (generated from the schema in
# align_ctrl/config.py by `align-ctrl config show --toml`; a test keeps them equal).
# Copy this file, edit what you need and pass it with --config FILE; `align-ctrl config show
# --config FILE` tells where each value comes from. Each comment starts with the key's unit
# (- for none). Units are SI (m, N, N·m, rad, s) unless a key ends in _deg.
"""


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        items = [_toml_value(item) for item in value]
        if value and isinstance(value[0], list | tuple):  # a table of rows: one row a line
            return "[\n" + "".join(f"    {item},\n" for item in items) + "]"
        return "[" + ", ".join(items) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def _toml_line(key: str, value: Any, comment: str) -> str:
    if value is None:
        return f"# {key} = ...".ljust(32) + f"  # {comment} (not set)"
    text = f"{key} = {_toml_value(value)}"
    first, *rest = text.split("\n")
    if rest:  # a multi-line array: the comment goes after its opening bracket
        return "\n".join([first.ljust(32) + f"  # {comment}", *rest])
    return text.ljust(32) + f"  # {comment}"


def _toml_section(model: BaseModel, name: str, lines: list[str]) -> None:
    doc = " ".join((type(model).__doc__ or "").strip().split("\n\n")[0].split())
    lines += ["", f"[{name}]"] + [f"# {line}" for line in textwrap.wrap(doc, 92)]
    later: list[tuple[str, Any, str]] = []
    for key, info in type(model).model_fields.items():
        value = getattr(model, key)
        comment = info.description or ""
        if isinstance(value, BaseModel | dict):
            later.append((key, value, comment))
        else:
            lines.append(_toml_line(key, value, comment))
    for key, value, comment in later:
        if isinstance(value, BaseModel):
            _toml_section(value, f"{name}.{key}", lines)
        else:
            lines += ["", f"[{name}.{key}]", f"# {comment}"]
            keys_of = _TABLE_KEYS.get(f"{name}.{key}")
            for sub, item in value.items():
                doc = keys_of.model_fields[sub].description if keys_of else "-, driver option"
                lines.append(_toml_line(sub, item, doc))


# Tables of free keys whose keys are those of a model (their comments come from it).
_TABLE_KEYS: dict[str, type[BaseModel]] = {"closed_loop.estimator": EstimatorConfig}


def to_toml(config: AlignConfig) -> str:
    """``config`` as a commented TOML file that :func:`load_config` reads back equal."""
    lines = [_HEADER.rstrip("\n")]
    for name in type(config).model_fields:
        _toml_section(getattr(config, name), name, lines)
    return "\n".join(lines) + "\n"
