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

from align_ctrl.estimator import EstimatorSettings
from align_ctrl.gen3 import TOOL_OFFSET_2F85
from align_ctrl.kinematics import N_JOINTS, N_ORIGINS, Gen3Kinematics, KinematicCalibration
from align_ctrl.model import ValveContact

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

    def to_settings(self) -> EstimatorSettings:
        values = self.model_dump()
        values["ready_direction_std_rad"] = math.radians(values.pop("ready_direction_std_deg"))
        return EstimatorSettings(**values)


class AlignConfig(_Strict):
    """Top-level configuration. Sections are added as capabilities land."""

    contact: ContactConfig = ContactConfig()
    robot: RobotConfig = RobotConfig()
    estimator: EstimatorConfig = EstimatorConfig()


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


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"configuration file {path} does not exist. Fix: pass an existing TOML file "
            "(config/default.toml is a template)."
        ) from None
    except OSError as error:
        raise ConfigError(f"cannot read configuration file {path}: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path} is not valid TOML: {error}") from None
    return data


def load_kinematic_calibration(path: str | Path) -> KinematicCalibration:
    """Read the ``[robot.calibration]`` table of a TOML file (as ``calibrate`` writes it)."""
    path = Path(path)
    data = _read_toml(path)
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
    config = parse_config(_read_toml(path), source=str(path))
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
