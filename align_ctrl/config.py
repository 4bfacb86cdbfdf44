"""Validated configuration: pydantic models over TOML files in ``config/``.

The defaults below are the paper's values; ``config/default.toml`` spells the same values out
for users to copy and edit (a test keeps the two equal). Units are SI, as everywhere inside
the package; a key that is not SI says so in its name (``*_deg``).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from align_ctrl.controller import ControllerSettings
from align_ctrl.estimator import EstimatorSettings
from align_ctrl.gen3 import TOOL_OFFSET_2F85
from align_ctrl.kinematics import N_JOINTS, N_ORIGINS, Gen3Kinematics, KinematicCalibration
from align_ctrl.model import ValveContact
from align_ctrl.supervisor import SupervisorSettings

__all__ = [
    "AlignConfig",
    "ConfigError",
    "ContactConfig",
    "EstimatorConfig",
    "KinematicCalibrationConfig",
    "RobotConfig",
    "load_config",
    "load_kinematic_calibration",
    "parse_config",
    "read_toml",
]


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the field and the fix."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ContactConfig(_Strict):
    """The two-spring contact model of paper Sec. II (values of Fig. 3)."""

    k: float = Field(1.0e4, gt=0, description="contact spring stiffness, N/m")
    r_gripper: float = Field(0.045, gt=0, description="finger contact radius r_G, m")
    r_valve: float = Field(0.043, gt=0, description="valve contact radius r_V, m")
    offset: tuple[float, float, float] = Field(
        (0.005, 0.005, 0.005), description="gripper centre p_G in the valve frame, m"
    )

    @field_validator("offset", mode="before")
    @classmethod
    def _three_components(cls, value: Any) -> Any:
        if isinstance(value, list | tuple) and len(value) != 3:
            raise ValueError(f"needs exactly 3 values [d1, d2, d3] in m, not {len(value)}")
        return value

    def to_model(self) -> ValveContact:
        """The :class:`ValveContact` these values describe."""
        return ValveContact(
            k=self.k, r_gripper=self.r_gripper, r_valve=self.r_valve, offset=self.offset
        )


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


class RobotConfig(_Strict):
    """The arm: tool frame and kinematic calibration."""

    tool_offset: tuple[float, float, float] = Field(
        TOOL_OFFSET_2F85,
        description="m, tool frame (centre between the fingers) in end_effector_link",
    )
    calibration: KinematicCalibrationConfig | None = Field(
        None, description="inline δq/δl; leave out for the nominal model"
    )
    calibration_file: str | None = Field(
        None, description="TOML file with a [robot.calibration] table, relative to this file"
    )

    @model_validator(mode="after")
    def _one_source(self) -> RobotConfig:
        if self.calibration is not None and self.calibration_file is not None:
            raise ValueError("give either calibration or calibration_file, not both")
        return self

    def kinematics(self, calibrated: bool = True) -> Gen3Kinematics:
        """The arm model: calibrated when a calibration is configured (and asked for)."""
        use = self.calibration.to_calibration() if calibrated and self.calibration else None
        return Gen3Kinematics(use, tool_offset=self.tool_offset)


_EST = EstimatorSettings()


class EstimatorConfig(_Strict):
    """The online misalignment estimator (:mod:`align_ctrl.estimator`)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=True)

    harmonics: int = Field(_EST.harmonics, ge=1, le=12, description="loop basis: harmonics of 2θ")
    torque_noise_Nm: float = Field(_EST.torque_noise_Nm, gt=0, description="prior noise std")
    torque_scale_rel_std: float = Field(
        _EST.torque_scale_rel_std, gt=0, description="relative std of k (0.5: ±50 %)"
    )
    bias_prior_std_Nm: float = Field(_EST.bias_prior_std_Nm, gt=0, description="untared bias")
    misalignment_prior_std: float = Field(_EST.misalignment_prior_std, gt=0, description="n")
    tilt_noise_rad: float = Field(_EST.tilt_noise_rad, gt=0, description="rad, z_G noise")
    k_learning_snr: float = Field(_EST.k_learning_snr, gt=0, description="tilt RMS / noise")
    k_learning_min_tilt_rad: float = Field(
        _EST.k_learning_min_tilt_rad, ge=0, description="rad, RMS tilt needed to learn k"
    )
    tilt_filter_s: float = Field(_EST.tilt_filter_s, gt=0, description="s, z_G low-pass")
    forgetting_time_s: float = Field(
        _EST.forgetting_time_s, gt=0, description="s, forgetting of old data (inf: never)"
    )
    solve_interval: int = Field(_EST.solve_interval, ge=1, description="samples between refits")
    gauss_newton_iterations: int = Field(_EST.gauss_newton_iterations, ge=1, le=20)
    spread_refit: bool = Field(_EST.spread_refit, description="refit in pieces, one per sample")
    refit_worker: bool = Field(
        _EST.refit_worker, description="solve refits in a worker process (same results)"
    )
    refit_publish_samples: int = Field(
        _EST.refit_publish_samples, ge=0, description="samples from a refit's start to its use"
    )
    ready_direction_std_deg: float = Field(
        math.degrees(_EST.ready_direction_std_rad), gt=0, description="deg, ready threshold"
    )
    ready_min_turns: float = Field(_EST.ready_min_turns, ge=0, description="turns of data")
    residual_window: int = Field(_EST.residual_window, ge=1, description="samples")
    residual_alarm_sigma: float = Field(_EST.residual_alarm_sigma, gt=0)
    residual_floor_Nm: float = Field(_EST.residual_floor_Nm, gt=0)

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


# The closed loop's estimator: [estimator] with these changes (what `align-ctrl sim` uses):
# follow the current misalignment (forgetting) while the controller tilts, learn k only from
# tilts above the wobble, and tolerate the first-order error of the Δn terms in the residual
# monitor while the arm tilts fast.
CLOSED_LOOP_ESTIMATOR_OVERRIDES: dict[str, Any] = {
    "forgetting_time_s": 2.5,
    "residual_floor_Nm": 0.3,
    "k_learning_min_tilt_rad": 0.02,
    "ready_min_turns": 0.1,
    "refit_worker": True,
    "refit_publish_samples": 20,
}


class ClosedLoopConfig(_Strict):
    """What changes in the estimator when it runs inside the loop (keys of [estimator])."""

    estimator: dict[str, Any] = Field(
        default_factory=lambda: dict(CLOSED_LOOP_ESTIMATOR_OVERRIDES),
        description="overrides of [estimator] keys in closed loop",
    )

    @field_validator("estimator")
    @classmethod
    def _known_keys(cls, value: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(value) - set(EstimatorConfig.model_fields))
        if unknown:
            raise ValueError(f"unknown [estimator] keys {unknown}")
        EstimatorConfig(**value)  # each value valid on its own
        return value


_CTRL = ControllerSettings()


class ControllerConfig(_Strict):
    """The QP admittance controller (:mod:`align_ctrl.controller`); closed-loop tuning."""

    turn_rate_rad_s: float = Field(
        _CTRL.turn_rate_rad_s, description="rad/s about z_G (sign = direction; 2π/10: 10 s/turn)"
    )
    tilt_gain_per_s: float = Field(3.0, gt=0, description="1/s, tilt admittance")
    max_tilt_rate_deg_s: float = Field(4.0, gt=0, description="deg/s, tilt rate bound")
    max_total_tilt_deg: float = Field(
        math.degrees(_CTRL.max_total_tilt_rad), gt=0, description="deg, from the start"
    )
    force_gain_m_per_Ns: float = Field(_CTRL.force_gain_m_per_Ns, ge=0, description="(m/s)/N")
    max_lateral_speed_m_s: float = Field(_CTRL.max_lateral_speed_m_s, gt=0, description="m/s")
    max_total_shift_m: float = Field(_CTRL.max_total_shift_m, gt=0, description="m")
    posture_gain_per_s: float = Field(_CTRL.posture_gain_per_s, ge=0, description="1/s")
    velocity_scale: float = Field(_CTRL.velocity_scale, gt=0, le=1, description="of v_max")
    backend: str = Field(_CTRL.backend, description='"osqp" or "qpsolvers:<name>"')

    @field_validator("turn_rate_rad_s")
    @classmethod
    def _nonzero(cls, value: float) -> float:
        if value == 0 or not math.isfinite(value):
            raise ValueError("must be finite and nonzero (rad/s)")
        return value

    def to_settings(self) -> ControllerSettings:
        return ControllerSettings(
            turn_rate_rad_s=self.turn_rate_rad_s,
            tilt_gain_per_s=self.tilt_gain_per_s,
            max_tilt_rate_rad_s=math.radians(self.max_tilt_rate_deg_s),
            max_total_tilt_rad=math.radians(self.max_total_tilt_deg),
            force_gain_m_per_Ns=self.force_gain_m_per_Ns,
            max_lateral_speed_m_s=self.max_lateral_speed_m_s,
            max_total_shift_m=self.max_total_shift_m,
            posture_gain_per_s=self.posture_gain_per_s,
            velocity_scale=self.velocity_scale,
            backend=self.backend,
        )


class SmoothingConfig(_Strict):
    """Ruckig limits on the joint references (:mod:`align_ctrl.smoothing`)."""

    velocity_fraction: float = Field(0.5, gt=0, le=1, description="of the joint v_max")
    max_acceleration_rad_s2: float = Field(2.0, gt=0, description="rad/s², all joints")
    max_jerk_rad_s3: float = Field(20.0, gt=0, description="rad/s³, all joints")


_SUP = SupervisorSettings()


class SupervisorConfig(_Strict):
    """Stop thresholds of the safety supervisor (:mod:`align_ctrl.supervisor`)."""

    sensor_timeout_s: float = Field(_SUP.sensor_timeout_s, gt=0, description="s")
    invalid_samples_to_stop: int = Field(_SUP.invalid_samples_to_stop, ge=1)
    stop_on_saturation: bool = True
    max_force_N: float = Field(_SUP.max_force_N, gt=0, description="N, |f| at the sensor")
    max_torque_Nm: float = Field(_SUP.max_torque_Nm, gt=0, description="N·m, |τ| at the sensor")
    max_total_tilt_deg: float = Field(12.0, gt=0, description="deg from the start pose")
    max_total_shift_m: float = Field(_SUP.max_total_shift_m, gt=0, description="m")
    stop_on_estimator_alarm: bool = True
    qp_failures_to_stop: int = Field(_SUP.qp_failures_to_stop, ge=1)
    joint_limit_margin_deg: float = Field(1.0, ge=0, description="deg from a joint limit")
    startup_grace_s: float = Field(_SUP.startup_grace_s, ge=0, description="s")

    def to_settings(self) -> SupervisorSettings:
        values = self.model_dump()
        values["max_total_tilt_rad"] = math.radians(values.pop("max_total_tilt_deg"))
        values["joint_limit_margin_rad"] = math.radians(values.pop("joint_limit_margin_deg"))
        return SupervisorSettings(**values)


class RunnerConfig(_Strict):
    """How `align-ctrl run` keeps time (hw/runner.py)."""

    rate_hz: float = Field(1000.0, gt=0, le=4000, description="Hz, control rate")
    turns: float = Field(1.0, gt=0, description="turns of the valve per run")
    spin_s: float = Field(8.0e-4, ge=0, description="s, busy-wait before each deadline")
    sched_fifo_priority: int | None = Field(80, ge=1, le=99, description="None: leave")
    cpu: int | None = Field(None, ge=0, description="CPU to pin the loop to")
    freeze_gc: bool = True
    max_stop_s: float = Field(5.0, gt=0, description="s, longest smooth stop")

    @model_validator(mode="after")
    def _spin_within_a_period(self) -> RunnerConfig:
        if not self.spin_s < 1.0 / self.rate_hz:
            raise ValueError(
                f"spin_s = {self.spin_s} s must be shorter than one period (1/rate_hz ="
                f" {1.0 / self.rate_hz:.6g} s): lower spin_s or rate_hz"
            )
        return self


SENSOR_DRIVERS = ("sim", "netft-udp", "netft-can")
ARM_DRIVERS = ("sim", "kortex")


class HardwareConfig(_Strict):
    """Which drivers `align-ctrl run` talks to, and their options (passed through)."""

    arm: str = Field("sim", description=f"arm driver: {', '.join(ARM_DRIVERS)}")
    sensor: str = Field("sim", description=f"F/T driver: {', '.join(SENSOR_DRIVERS)}")
    arm_options: dict[str, Any] = Field(default_factory=dict, description="driver keywords")
    sensor_options: dict[str, Any] = Field(default_factory=dict, description="driver keywords")
    emulate_sensor: bool = Field(
        False, description="sim arm only: serve the plant's F/T through a device emulator"
    )
    sensor_rpy_deg: tuple[float, float, float] | None = Field(
        None,
        description="deg, sensor frame in the base frame (roll, pitch, yaw; fixed axes x-y-z);"
        " required with a real sensor; None with the sim: the simulated valve's mounting",
    )

    @field_validator("arm")
    @classmethod
    def _arm(cls, value: str) -> str:
        if value not in ARM_DRIVERS:
            raise ValueError(f"unknown arm driver {value!r}; one of {', '.join(ARM_DRIVERS)}")
        return value

    @field_validator("sensor")
    @classmethod
    def _sensor(cls, value: str) -> str:
        if value not in SENSOR_DRIVERS:
            raise ValueError(f"unknown sensor driver {value!r}; one of {', '.join(SENSOR_DRIVERS)}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> HardwareConfig:
        if self.emulate_sensor and self.arm != "sim":
            raise ValueError("emulate_sensor needs arm = 'sim' (the emulator is fed by the plant)")
        if self.emulate_sensor and self.sensor == "sim":
            raise ValueError("emulate_sensor needs a protocol driver (netft-udp or netft-can)")
        real = self.arm != "sim" or (self.sensor != "sim" and not self.emulate_sensor)
        if real and self.sensor_rpy_deg is None:
            raise ValueError(
                "sensor_rpy_deg is required with real devices: measure the F/T sensor's"
                " mounting in the base frame (deg, roll pitch yaw)"
            )
        return self


class AlignConfig(_Strict):
    """Top-level configuration. Sections are added as capabilities land."""

    contact: ContactConfig = ContactConfig()
    robot: RobotConfig = RobotConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    closed_loop: ClosedLoopConfig = ClosedLoopConfig()
    controller: ControllerConfig = ControllerConfig()
    smoothing: SmoothingConfig = SmoothingConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    runner: RunnerConfig = RunnerConfig()
    hardware: HardwareConfig = HardwareConfig()

    @model_validator(mode="after")
    def _loop_estimator_consistent(self) -> AlignConfig:
        try:
            self.loop_estimator_settings()
        except ValidationError as error:
            problems = "; ".join(item["msg"] for item in error.errors())
            message = f"[estimator] with the [closed_loop.estimator] overrides: {problems}"
            raise ValueError(message) from None
        return self

    def loop_estimator_settings(self) -> EstimatorSettings:
        """[estimator] with the [closed_loop.estimator] overrides, as the loop uses it."""
        values = {**self.estimator.model_dump(), **self.closed_loop.estimator}
        return EstimatorConfig(**values).to_settings()


def _describe(error: ValidationError, source: str) -> str:
    lines = [f"invalid configuration in {source}:"]
    for item in error.errors():
        loc = ".".join(str(part) for part in item["loc"]) or "(top level)"
        got = item.get("input")
        hint = ""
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
    except OSError as error:
        raise ConfigError(f"cannot read {kind} {path}: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path} is not valid TOML: {error}") from None
    return data


def load_kinematic_calibration(path: str | Path) -> KinematicCalibration:
    """Read the ``[robot.calibration]`` table of a TOML file (as ``calibrate`` writes it)."""
    path = Path(path)
    data = read_toml(path)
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


def load_config(path: str | Path | None = None) -> AlignConfig:
    """Load and validate a TOML configuration file; ``None`` gives the embedded defaults.

    A ``robot.calibration_file`` is resolved relative to the configuration file, read and
    validated here, so a loaded configuration always carries its calibration inline.
    """
    if path is None:
        return AlignConfig()
    path = Path(path)
    config = parse_config(read_toml(path), source=str(path))
    calib_file = config.robot.calibration_file
    if calib_file is None:
        return config
    calib_path = Path(calib_file)
    if not calib_path.is_absolute():
        calib_path = path.parent / calib_path
    calibration = load_kinematic_calibration(calib_path)
    robot = config.robot.model_copy(
        update={
            "calibration_file": None,
            "calibration": KinematicCalibrationConfig(
                dq=calibration.dq.tolist(), dl=calibration.dl.tolist()
            ),
        }
    )
    return config.model_copy(update={"robot": robot})
