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
defaults of their own: :mod:`align_ctrl.configure` builds them from these models.
"""

from __future__ import annotations

import math
import os
import re
import stat
import tomllib
import types
import typing
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

import annotated_types
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

# A leaf of the package: besides pydantic and the standard library it imports the shared
# constants, the Gen3's published numbers and the driver registry (entry points), no runtime
# module (align_ctrl.configure turns these models into the runtime modules' objects).
from align_ctrl import registry
from align_ctrl.constants import (
    N_JOINTS,
    N_ORIGINS,
    PAPER_TABLE2_DL,
    PAPER_TABLE2_DQ,
    SENSOR_REPORTS,
    calibration_bound_problem,
)
from align_ctrl.gen3 import TOOL_OFFSET_2F85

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
    "parse_config",
    "parse_override",
    "read_kinematic_calibration",
    "read_toml",
]

MODES = ("estimator", "admittance", "adaptive", "open-loop")
SENSING_SOURCES = ("valve", "wrist", "joints")  # [sensing] source (align_ctrl/sensing.py)

# Physical bounds that are not one key's (docs/configuration.md, "Physical bounds").
RADIUS_RATIO_MAX = 1.5  # r_G and r_V of a grasp are within this factor of each other
TURN_RATE_MAX_RAD_S = math.radians(70.0)  # |turn rate|: joint 7's hard limit (Gen3, 70°/s)
OFFSET_MAX_M = 0.02  # |component| of a grasp offset p_G: inside the smallest valve's rim
MAX_FILE_BYTES = 1 << 20  # a configuration file is at most 1 MiB (default.toml: ~20 kB)
MAX_NESTING = 8  # tables and arrays nested at most this deep (the schema needs 5)


_Reports = Literal[SENSOR_REPORTS]  # type: ignore[valid-type]


def _reports_field(whose: str) -> Any:
    """The key of how ``whose`` signs its samples (:data:`align_ctrl.sensing.SENSOR_REPORTS`):
    ATI's documented convention by default."""
    return Field(
        SENSOR_REPORTS[0],
        description=f"-, how {whose} signs its samples: applied_to_tool_side (ATI's documented"
        " convention, the Net F/T's: the load applied to the tool side) or exerted_by_tool_side"
        " (its negative)",
    )


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the field and the fix."""


def _type_problem(annotation: Any, value: Any) -> str | None:
    """Why ``value`` is not of the key's type, read strictly (``None``: it is): a boolean or
    a string is not a number (pydantic's lax mode made ``k = true`` 1.0 N/m), a fraction is
    not a count; an int is a float. Vectors are checked item by item."""
    if annotation is bool:
        return None if isinstance(value, bool) else f"must be true or false, not {value!r}"
    if annotation in (float, int):
        if isinstance(value, bool):
            return f"must be a number, not the boolean {str(value).lower()}"
        if isinstance(value, str | bytes):
            return f"must be a number, not the string {value!r}: write it without quotes"
        if annotation is int and isinstance(value, float):
            return f"must be a whole number (an integer such as 4), not {value!r}"
        return None
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        options = [arg for arg in args if arg is not type(None)]
        return _type_problem(options[0], value) if len(options) == 1 else None
    if origin in (tuple, list) and isinstance(value, list | tuple):
        repeated = origin is list or (len(args) == 2 and args[1] is Ellipsis)
        for index, item in enumerate(value):
            if not repeated and index >= len(args):
                break
            problem = _type_problem(args[0] if repeated else args[index], item)
            if problem:
                return f"item {index + 1}: {problem}"
    return None


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    # Inclusive bounds on every component of a vector key (Field's ge/le bound scalars only):
    # {field name: (low, high)}, in the key's unit; read by physical_bounds too.
    _component_bounds: typing.ClassVar[dict[str, tuple[float, float]]] = {}

    @field_validator("*", mode="before")
    @classmethod
    def _strict_types(cls, value: Any, info: ValidationInfo) -> Any:
        problem = _type_problem(cls.model_fields[info.field_name].annotation, value)
        if problem:
            raise ValueError(problem)
        return value

    @field_validator("*")
    @classmethod
    def _components_within_bounds(cls, value: Any, info: ValidationInfo) -> Any:
        bounds = cls._component_bounds.get(info.field_name)
        if bounds is not None and isinstance(value, tuple | list):
            low, high = bounds
            outside = [v for v in value if not low <= v <= high]
            if outside:
                raise ValueError(
                    f"every component must be within [{low:g}, {high:g}] (the key's unit);"
                    f" {outside[0]!r} is not"
                )
        return value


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

    k: float = Field(
        1.0e4, ge=1.0e2, le=1.0e7, description="N/m, stiffness of each finger-pad spring"
    )
    r_gripper: float = Field(
        0.045, ge=0.005, le=0.2, description="m, radius r_G of the finger contacts"
    )
    r_valve: float = Field(
        0.043, ge=0.005, le=0.2, description="m, radius r_V of the valve at the contacts"
    )

    @model_validator(mode="after")
    def _a_grasp(self) -> SpringsConfig:
        # The springs have zero rest length: at the grasp each is stretched radially by
        # |r_G - r_V| (the pads' compression, 2 mm in the paper). Radii apart by more than a
        # factor RADIUS_RATIO_MAX are no grasp of that valve (fingers closing on air or
        # unable to close around the rim), and the model's torques mean nothing.
        ratio = max(self.r_gripper, self.r_valve) / min(self.r_gripper, self.r_valve)
        if ratio > RADIUS_RATIO_MAX:
            raise ValueError(
                f"r_gripper = {self.r_gripper} m and r_valve = {self.r_valve} m are a factor"
                f" {ratio:.3g} apart; a grasp has them within a factor {RADIUS_RATIO_MAX} of"
                " each other (the paper: 45 and 43 mm). Fix: measure both radii, in metres"
            )
        return self


class ContactConfig(SpringsConfig):
    """What the controller believes of the contact (the estimator uses K = 2 k r_G r_V);
    ``offset`` is the grasp of the model figures and synthetic recorded turns."""

    offset: tuple[float, float, float] = Field(
        (0.005, 0.005, 0.005),
        description="m, gripper centre p_G in the valve frame (figure, synth-run)",
    )
    _component_bounds = {"offset": (-OFFSET_MAX_M, OFFSET_MAX_M)}

    @field_validator("offset", mode="before")
    @classmethod
    def _three_components(cls, value: Any) -> Any:
        return _three(value, "m")

    @model_validator(mode="after")
    def _offset_on_the_valve(self) -> ContactConfig:
        _check_offset_on_the_valve("offset", self.offset, self)
        return self


def _cpu_list(cpus: list[int]) -> str:
    """``[0, 1, 2, 5]`` → ``"CPUs 0-2, 5"``."""
    runs: list[list[int]] = []
    for cpu in cpus:
        if runs and cpu == runs[-1][-1] + 1:
            runs[-1].append(cpu)
        else:
            runs.append([cpu])
    parts = [str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs]
    return ("CPU " if len(cpus) == 1 else "CPUs ") + ", ".join(parts)


def _check_offset_on_the_valve(key: str, offset: Any, springs: SpringsConfig) -> None:
    """A grasp whose gripper centre is off the axis by more than the smaller radius has a
    finger off the valve's rim: not a grasp the model describes."""
    lateral = math.hypot(offset[0], offset[1])
    radius = min(springs.r_gripper, springs.r_valve)
    if lateral >= radius:
        raise ValueError(
            f"{key} is {1e3 * lateral:.3g} mm off the valve axis, not less than the radius"
            f" {1e3 * radius:.3g} mm (min of r_gripper, r_valve): a finger is off the rim."
            " Fix: give the offset in metres"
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

    @model_validator(mode="after")
    def _plausible(self) -> KinematicCalibrationConfig:
        # |δq| <= 5°, |δl| <= 20 mm: align_ctrl.constants.MAX_ABS_* (docs/kinematics.md)
        problem = calibration_bound_problem(self.dq, self.dl)
        if problem is not None:
            raise PydanticCustomError("implausible_calibration", "{problem}", {"problem": problem})
        return self


def _table2() -> KinematicCalibrationConfig:
    return KinematicCalibrationConfig(
        dq=list(PAPER_TABLE2_DQ), dl=[list(row) for row in PAPER_TABLE2_DL]
    )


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
        le=1e9,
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
    turn_harmonic: Literal["auto", "on", "off"] = Field(
        "auto",
        description="-, fit the first harmonic of the turn angle as a nuisance (what turns with"
        " the gripper: a tool-load error seen by a wrist sensor); auto: on with [sensing]"
        " source = wrist (in the loop, and offline for a wrist recording), off otherwise (the"
        " valve sensor does not turn; with the joints' noise the 4 extra parameters keep the"
        " estimate from ever being ready)",
    )
    tilt_filter_s: float = Field(
        0.05, gt=0, description="s, low-pass time constant on z_G before forming Δn"
    )
    forgetting_time_s: float = Field(
        math.inf, gt=0, description="s, forget old data with this time constant (inf: never)"
    )
    solve_interval: int = Field(
        50, ge=1, le=100_000, description="-, samples between Gauss-Newton refits"
    )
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
    residual_window: int = Field(
        10, ge=1, le=100_000, description="-, samples in the residual monitor"
    )
    residual_alarm_sigma: float = Field(
        8.0, gt=0, description="-, alarm at this many noise stds of window RMS residual ..."
    )
    residual_floor_Nm: float = Field(
        0.02, gt=0, description="N·m, ... or this floor, whichever is larger ..."
    )
    residual_loop_fraction: float = Field(
        0.05,
        ge=0,
        description="-, ... or this fraction of the loop's recent peak |τ_xy| (the model's"
        " error grows with the loop)",
    )

    @field_validator("*")
    @classmethod
    def _no_nan(cls, value: Any, info: ValidationInfo) -> Any:
        if isinstance(value, float) and math.isnan(value):
            raise ValueError("must be a number, not nan")
        # inf means "never" for the forgetting time only; elsewhere it switches a check off
        # (residual_alarm_sigma = inf: an alarm that never fires) or breaks the maths.
        infinite = isinstance(value, float) and math.isinf(value)
        if infinite and info.field_name != "forgetting_time_s":
            raise ValueError("must be a finite number (inf is allowed for forgetting_time_s only)")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> EstimatorConfig:
        if not self.refit_publish_samples < self.solve_interval:
            raise ValueError(
                f"refit_publish_samples = {self.refit_publish_samples} must be below"
                f" solve_interval = {self.solve_interval} (a refit is published before the"
                " next one starts)"
            )
        return self


def _closed_loop_overrides() -> dict[str, Any]:
    # Follow the current misalignment (forgetting) while the controller tilts; learn k only
    # from the controller's own tilts (after ready, above the wobble); form Δn from a z_G
    # low-pass short against the tilt rate (its lag times K is a residual); refit on the
    # second core.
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

    mode: Literal["estimator", "admittance", "adaptive", "open-loop"] = Field(
        "estimator",
        description="-, estimator: tilt to the estimated axis; admittance: tilt rate ∝"
        " filtered torque (baseline); adaptive: the adaptive axis estimate of Karayiannidis et"
        " al. 2016 (baseline, adaptive_*); open-loop: turn only (the paper's experiment)",
    )
    turn_rate_rad_s: float = Field(
        2.0 * math.pi / 10.0,
        description="rad/s, about the gripper axis (sign = direction; 2π/10: 10 s per turn)",
    )
    tilt_gain_per_s: float = Field(
        12.0, gt=0, le=200.0, description="1/s, tilt rate per rad of estimated misalignment"
    )
    tilt_integral_gain_per_s2: float = Field(
        0.0,
        ge=0,
        le=400.0,
        description="1/s², integral action of the tilt law (0: proportional only); it removes"
        " the steady tilt a compliant arm's lateral motion leaves, but overshoots when that"
        " motion ends and, with the estimate's lag, destabilises the loop: off by default"
        " (docs/controller.md)",
    )
    tilt_integral_zone_deg: float = Field(
        0.5,
        ge=0,
        le=5.0,
        description="deg, the integral runs only while the tilt error is below this (no"
        " wind-up in the first correction)",
    )
    max_tilt_rate_deg_s: float = Field(
        8.0, gt=0, le=100.0, description="deg/s, bound on the tilt rate (Gen3 limit: 100)"
    )
    max_total_tilt_deg: float = Field(
        17.0,
        gt=0,
        le=30.0,
        description="deg, largest tilt from the start (the envelope is 0-15°; at most 30)",
    )
    force_gain_m_per_Ns: float = Field(
        2.0e-4, ge=0, description="(m/s)/N, lateral force admittance"
    )
    force_filter_s: float = Field(
        0.02,
        ge=0,
        le=0.5,
        description="s, low-pass on the force the lateral law acts on (the compliant arm's"
        " compensation raises the law's gain, so unfiltered the sensor's force noise would"
        " tilt the gripper)",
    )
    max_lateral_speed_m_s: float = Field(
        0.015,
        gt=0,
        le=0.5,
        description="m/s, bound on the commanded lateral correction speed (Gen3: 0.5); the"
        " compliant arm absorbs most of it in its joints, so a lower bound lets the correction"
        " outlast the turn and a higher one tilts the gripper with its motion: the default"
        " lies between (docs/controller.md)",
    )
    max_total_shift_m: float = Field(
        0.02, gt=0, le=0.05, description="m, largest shift from the start (at most 0.05)"
    )
    posture_gain_per_s: float = Field(
        0.5,
        ge=0,
        le=5.0,
        description="1/s, null-space pull to the start posture (it holds the redundancy"
        " against kinematic model errors; too weak, the arm's self-motion drifts into the"
        " tilt: docs/controller.md)",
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
    solver_max_iter: int = Field(
        1000, ge=1, le=100_000, description="-, OSQP iteration cap (bounds the worst tick)"
    )
    osqp_polishing: bool = Field(False, description="-, OSQP solution polishing")
    admittance_gain: float = Field(
        0.02,
        ge=0,
        le=10.0,
        description="rad/s per N·m, admittance baseline: tilt rate per filtered torque",
    )
    admittance_filter_s: float = Field(
        1.0, gt=0, description="s, admittance baseline: torque low-pass time constant"
    )
    adaptive_torque_gain: float = Field(
        4.0,
        ge=0,
        le=10.0,
        description="rad/s per N·m, adaptive baseline (Karayiannidis et al. 2016): α, the"
        " compliance's tilt rate per measured torque ⊥ the axis estimate (default: the best"
        " of a grid over α and γ on the bench's sensing, docs/controller.md)",
    )
    adaptive_torque_integral_gain: float = Field(
        0.0,
        ge=0,
        le=100.0,
        description="rad/s per N·m·s, adaptive baseline: β, the compliance's rate per time"
        " integral of that torque (0: off, the integral ended the turn farther from the"
        " axis; docs/controller.md)",
    )
    adaptive_axis_gain: float = Field(
        2.0,
        ge=0,
        le=1000.0,
        description="s/rad², adaptive baseline: γ of the adaptive law dẑ/dt = γ ω_d P(ẑ) ω"
        " (the estimate nears a constrained rotation axis at the rate γ ω_d²; default: the"
        " best with α, see adaptive_torque_gain)",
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
        try:
            import qpsolvers
        except ImportError:
            raise ValueError(
                'qpsolvers is not installed. Fix: python3 -m pip install qpsolvers, or use "osqp"'
            ) from None
        if solver not in qpsolvers.available_solvers:
            installed = ", ".join(f'"qpsolvers:{name}"' for name in qpsolvers.available_solvers)
            raise ValueError(
                f"the solver {solver!r} is not installed; installed: {installed or 'none'}"
                ' (or "osqp")'
            )
        return value


class SensingConfig(_Strict):
    """Where the controller measures the reaction wrench (docs/sensing.md), and what it
    believes of the tool between that sensor and the contact. ``valve``: the F/T under the
    valve (the paper's set-up); ``wrist``: an F/T between bracelet and gripper, the tool's
    weight removed and the wrench taken to the grasp; ``joints``: the seven joint torques,
    the arm's and the tool's gravity removed and the wrench at the grasp fitted to the rest."""

    source: Literal[SENSING_SOURCES] = Field(  # type: ignore[valid-type]
        "valve",
        description="-, valve: the F/T under the valve; wrist: the F/T between bracelet and"
        " gripper (the tool's weight removed: tool_mass_kg, tool_com_m); joints: the Gen3's"
        " joint torques (gravity of the published inertials and the tool load removed)",
    )
    tool_mass_kg: float = Field(
        0.925,
        gt=0,
        le=20,
        description="kg, the tool's mass (the wrist sensor's load; part of the joints' gravity):"
        " the gripper (Robotiq 2F-85 datasheet: 925 g)",
    )
    tool_com_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.055),
        description="m, its centre of mass in end_effector_link (assumed on the axis, about"
        " half the 2F-85's 0.12 m: no published figure found)",
    )
    gravity_m_s2: tuple[float, float, float] = Field(
        (0.0, 0.0, -9.81), description="m/s², gravity in the robot's base frame (upright base)"
    )
    wrist_sensor_rpy_deg: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0),
        description="deg, the wrist sensor frame in end_effector_link (roll, pitch, yaw; fixed"
        " axes x-y-z)",
    )
    wrist_sensor_reports: _Reports = _reports_field("the wrist F/T")
    wrist_sensor_tool_side: Literal["gripper", "bracelet"] = Field(
        "gripper",
        description="-, which way the wrist F/T's tool side faces: gripper (the normal"
        " mounting: mounting side on the bracelet) or bracelet (upside down)",
    )
    joint_torque_offsets_Nm: tuple[float, float, float, float, float, float, float] = Field(
        (0.0,) * 7,
        description="N·m, the joint torque sensors' offsets the controller removes (joints"
        " 1..7; measured by `align-ctrl commission`; zeros: none known)",
    )
    _component_bounds = {
        "tool_com_m": (-0.5, 0.5),
        "gravity_m_s2": (-20.0, 20.0),
        "joint_torque_offsets_Nm": (-5.0, 5.0),
    }

    @field_validator("tool_com_m", "gravity_m_s2", mode="before")
    @classmethod
    def _three_components(cls, value: Any) -> Any:
        return _three(value, "m or m/s²")


class CommissioningConfig(_Strict):
    """The probe before the turn (``align-ctrl commission``, :mod:`align_ctrl.commissioning`,
    docs/commissioning.md) and how far ``run`` lets a configuration be from its record."""

    file: str | None = Field(
        None,
        description="-, the commissioning record `run` checks the configuration against"
        " (written by `align-ctrl commission --out`); required with a real arm; none: no"
        " check (simulation)",
    )
    shift_m: float = Field(
        0.002,
        gt=0,
        le=0.005,
        description="m, each probe shift of the reference along the sensing frame's x, y, z"
        " (the compliant arm yields to the springs, so the tool moves far less than this"
        " and the force changes clearly but little; at most 5 mm)",
    )
    tilt_deg: float = Field(
        0.5,
        gt=0,
        le=2.0,
        description="deg, each probe tilt about its x and y (a torque well above the noise;"
        " at most 2: the SI-80-4's 4 N·m holds the 5° loop plus 1°)",
    )
    move_s: float = Field(0.3, ge=0.05, le=5.0, description="s, each move between probe poses")
    settle_s: float = Field(
        0.3, ge=0, le=5.0, description="s, still before averaging (the arm rings out)"
    )
    hold_s: float = Field(0.5, ge=0.01, le=10.0, description="s, averaging at each probe pose")
    preflight_settle_s: float = Field(
        0.2,
        ge=0.05,
        le=5.0,
        description="s, still before averaging at each pose of run's pre-flight probe (the"
        " reduced grasp probe before every turn; its moves take move_s)",
    )
    preflight_hold_s: float = Field(
        0.2, ge=0.05, le=10.0, description="s, averaging at each pose of the pre-flight probe"
    )
    free_tilt_deg: float = Field(
        4.0,
        gt=0,
        le=45.0,
        description="deg, the free probe's ±steps of joint 6 (with joint 7's, the tool's weight"
        " through three directions of the sensor; the tool's swing on joint 6's lever stays"
        " within [supervisor] max_total_shift_m; at most 45)",
    )
    free_turn_deg: float = Field(
        90.0, gt=0, le=180.0, description="deg, the free probe's ±steps of joint 7 (at most 180)"
    )
    free_move_s: float = Field(
        2.0,
        ge=0.5,
        le=20.0,
        description="s, each move between free poses (90° of joint 7 in 2 s: 1.5 rad/s peak)",
    )
    frame_tolerance_deg: float = Field(
        2.0,
        gt=0,
        le=10.0,
        description="deg, how far the believed sensor frame may be from the one found (at"
        " most 10: the estimator's direction error grows with it)",
    )
    stiffness_tolerance: float = Field(
        0.1,
        gt=0,
        le=0.4,
        description="-, how far the believed K may be from the one found, a fraction (at most"
        " 0.4: the envelope the estimator was shown to hold, docs/benchmarks.md)",
    )
    tool_mass_tolerance: float = Field(
        0.05,
        gt=0,
        le=0.2,
        description="-, how far [sensing] tool_mass_kg may be from the mass found, a fraction"
        " (5 %: the wrist's acceptance case; at most 0.2)",
    )
    tool_com_tolerance_m: float = Field(
        0.005,
        gt=0,
        le=0.02,
        description="m, how far [sensing] tool_com_m may be from the centre of mass found (at"
        " most 0.02)",
    )
    joint_offset_tolerance_Nm: float = Field(
        0.1,
        gt=0,
        le=0.5,
        description="N·m, how far each of [sensing] joint_torque_offsets_Nm may be from the"
        " offsets found (at most 0.5: the offsets' own size)",
    )


class SmoothingConfig(_Strict):
    """Ruckig limits on the joint references (:mod:`align_ctrl.smoothing`)."""

    velocity_fraction: float = Field(0.5, gt=0, le=1, description="-, of the joint v_max")
    max_acceleration_rad_s2: float = Field(
        2.0, gt=0, le=50.0, description="rad/s², all joints (a limit, not a switch: at most 50)"
    )
    max_jerk_rad_s3: float = Field(
        20.0, gt=0, le=5000.0, description="rad/s³, all joints (at most 5000)"
    )


class SupervisorConfig(_Strict):
    """Stop thresholds of the safety supervisor (:mod:`align_ctrl.supervisor`)."""

    # Upper bounds: a limit beyond them switches its check off (docs/configuration.md,
    # "Physical bounds").
    sensor_timeout_s: float = Field(
        0.05, gt=0, le=0.2, description="s, without a valid F/T sample (at most 0.2)"
    )
    invalid_samples_to_stop: int = Field(
        5, ge=1, le=200, description="-, F/T samples with an error status in a row"
    )
    stop_on_saturation: bool = Field(
        True, description="-, stop on the first saturated F/T sample (off: simulated arm only)"
    )
    max_force_N: float = Field(
        250.0,
        gt=0,
        le=1000.0,
        description="N, |f| at the sensor (far above a grasp's forces on the compliant Gen3;"
        " at most 1000: Axia80 Fz 900 N)",
    )
    max_torque_Nm: float = Field(
        8.0, gt=0, le=40.0, description="N·m, |τ| at the sensor (at most 40: Axia80, 20 per axis)"
    )
    max_total_tilt_deg: float = Field(
        20.0,
        gt=0,
        le=30.0,
        description="deg, from the start pose (the QP keeps [controller]'s; at most 30)",
    )
    max_total_shift_m: float = Field(
        0.03,
        gt=0,
        le=0.05,
        description="m, from the start pose (the QP keeps [controller]'s; at most 0.05)",
    )
    stop_on_estimator_alarm: bool = Field(
        True, description="-, stop when the estimator's residual alarm fires"
    )
    qp_failures_to_stop: int = Field(3, ge=1, le=100, description="-, QP failures in a row")
    joint_limit_margin_deg: float = Field(
        1.0, ge=0, le=30.0, description="deg, stop this close to a joint limit"
    )
    startup_grace_s: float = Field(
        0.1, ge=0, le=1.0, description="s, before the staleness check starts (at most 1)"
    )


class RunnerConfig(_Strict):
    """How the control loop keeps time (:mod:`align_ctrl.loop`)."""

    rate_hz: float = Field(
        1000.0, ge=100, le=4000, description="Hz, control rate (100 Hz-4 kHz; Gen3: 1 kHz)"
    )
    turns: float = Field(1.0, gt=0, le=20, description="turns, of the valve per run")
    spin_s: float = Field(
        8.0e-4, ge=0, description="s, busy-wait before each deadline (after sleeping)"
    )
    sched_fifo_priority: int | None = Field(
        80, ge=1, le=99, description="-, SCHED_FIFO priority if permitted (none: leave)"
    )
    cpu: int | None = Field(
        None, ge=0, description="-, CPU to pin the loop to, one this process may use (none: leave)"
    )
    freeze_gc: bool = Field(True, description="-, gc.freeze() after set-up, no collection")
    timer_slack_ns: int = Field(
        1000, ge=1, le=1_000_000, description="ns, timer slack asked of prctl"
    )
    max_stop_s: float = Field(5.0, gt=0, le=60.0, description="s, longest smooth stop")
    max_turn_time_factor: float = Field(
        2.0,
        ge=1.0,
        le=10.0,
        description="-, longest a turn may take, × its nominal time (turns / turn rate); the"
        " torque governor slows a turn near the sensor's range, and a turn not done by then"
        " is a 'time limit' stop",
    )
    # Deadlines (real time only; docs/hardware.md, "Deadlines and the watchdog"). A deadline is
    # missed when no tick starts within one period of it: the arm gets no new command then.
    # The Gen3 facts: ../shared/reference/kinova_gen3.md sections 3 and 5.
    max_consecutive_misses: int = Field(
        3,
        ge=1,
        le=10,
        description="-, deadlines missed in a row that stop the turn smoothly (fewer warn): the"
        " Gen3 wants a command every 1 ms in low-level servoing and Kinova's cyclic example"
        " gives a Refresh 3 ms, so 2 in a row (a command 3 ms old) are tolerated (at most 10)",
    )
    max_miss_fraction: float = Field(
        0.2,
        gt=0,
        le=0.5,
        description="-, more than this share of the deadlines of the last miss_window_s missed"
        " stops the turn smoothly: Kinova's maintainer finds a command rate of 800 Hz"
        " noticeable and 500 Hz audible, so 0.2 (800 commands/s) is tolerated and 0.5 is the"
        " most that may be set",
    )
    miss_window_s: float = Field(
        0.5,
        ge=0.01,
        le=1.0,
        description="s, the window of max_miss_fraction: 500 deadlines at 1 kHz, long enough to"
        " measure a command rate (the first cold ticks of a start are not one), short enough to"
        " stop a low one within half a second (at most 1 s: a longer one hides a burst)",
    )
    watchdog_s: float = Field(
        0.02,
        ge=0.005,
        le=0.2,
        description="s, no tick completed for this long: a watchdog thread takes the arm out of"
        " servoing (deactivate) from outside the loop and the run stops saying so; past the"
        " deadline rule a running loop applies, and past 5 Refresh calls over Kinova's 3 ms"
        " timeout (the kortex driver's own fault) (at most 0.2)",
    )

    @field_validator("cpu")
    @classmethod
    def _cpu_of_this_machine(cls, value: int | None) -> int | None:
        if value is None or not hasattr(os, "sched_getaffinity"):
            return value
        allowed = sorted(os.sched_getaffinity(0))
        if value not in allowed:
            raise ValueError(
                f"CPU {value} is not one this process may run on ({_cpu_list(allowed)});"
                " pinning to it would silently not apply. Fix: one of those, or leave it out"
            )
        return value

    @model_validator(mode="after")
    def _spin_within_a_period(self) -> RunnerConfig:
        if not self.spin_s < 1.0 / self.rate_hz:
            raise ValueError(
                f"spin_s = {self.spin_s} s must be shorter than one period (1/rate_hz ="
                f" {1.0 / self.rate_hz:.6g} s): lower spin_s or rate_hz"
            )
        return self

    @model_validator(mode="after")
    def _watchdog_after_the_deadline_rule(self) -> RunnerConfig:
        # A watchdog that fires before max_consecutive_misses could stop a slow loop smoothly
        # would replace the smooth stop by an abrupt one.
        periods = self.max_consecutive_misses + 1
        if not self.watchdog_s > periods / self.rate_hz:
            raise ValueError(
                f"watchdog_s = {self.watchdog_s} s must be longer than max_consecutive_misses + 1"
                f" = {periods} periods ({periods / self.rate_hz:.6g} s at rate_hz ="
                f" {self.rate_hz:g}), or the watchdog would cut off a loop the deadline rule stops"
                " smoothly: raise watchdog_s, or lower max_consecutive_misses"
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
    sensor_reports: _Reports = _reports_field("the F/T under the valve")
    sensor_tool_side: Literal["valve", "ground"] = Field(
        "valve",
        description="-, which way the valve F/T's tool side (ATI: the tool adapter plate)"
        " faces: valve (the normal mounting: mounting side on the fixture) or ground (upside"
        " down; its frame in sensor_rpy_deg is then the upturned one)",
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
        model = registry.options_model(kind, name)  # none: a RegistryError names the driver
        items: list[Any] = []
        if model.model_config.get("extra") != "forbid":  # unknown options are errors anyway
            fields = model.model_fields.values()
            known = set(model.model_fields) | {f.alias for f in fields if f.alias}
            items += [
                {"type": "extra_forbidden", "loc": (key,), "msg": "", "input": value}
                for key, value in options.items()
                if key not in known
            ]
        try:
            model.model_validate(options)
        except ValidationError as error:
            partial = kind == "sensor" and self.emulate_sensor
            items += [e for e in error.errors() if not (partial and e["type"] == "missing")]
        except Exception as error:  # a driver's own check that raised, say, a TypeError
            reason = f"{type(error).__name__}: {error}"
            message = f"the {kind} driver {name!r} could not check its options ({reason})"
            return [self._problem((f"{kind}_options",), "value_error", message, options)]
        return [self._option_problem(kind, name, driver, item) for item in items]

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


class _TransducerConfig(_Strict):
    """A simulated six-axis F/T transducer: noise, bias, gain, counts, latency and range."""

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
    latency_s: float = Field(
        0.0, ge=0, le=0.1, description="s, from the contact to the sample (at most 0.1)"
    )
    reports: _Reports = _reports_field("the simulated sensor")
    flipped: bool = Field(
        False,
        description="-, mounted upside down (tool side away from the load): its frame is"
        " turned half a turn about x and the load reaches its tool side with the opposite"
        " sign; a controller that believes the normal mounting sees a mirror (commissioning"
        " must catch it)",
    )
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

    _component_bounds = {"gain": (0.5, 2.0)}  # a calibrated sensor is off by a few %

    @model_validator(mode="after")
    def _bias_within_range(self) -> _TransducerConfig:
        pairs = enumerate(zip(self.bias, self.range, strict=True))
        beyond = [i for i, (bias, range_) in pairs if abs(bias) > range_]
        if beyond:
            axis = ("fx", "fy", "fz", "tx", "ty", "tz")[beyond[0]]
            raise ValueError(
                f"bias {axis} = {self.bias[beyond[0]]} is beyond that axis's range"
                f" {self.range[beyond[0]]} (N, N·m): the axis would read saturated. Fix: a bias"
                " within the range"
            )
        return self


class WorldSensorConfig(_TransducerConfig):
    """The simulated F/T sensor under the valve (defaults: ATI Mini40 SI-80-4, the Mini40
    calibration whose 4 N·m covers the paper's loop at 5°; its noise ~1.5 counts,
    docs/reference: ati_ft.md)."""

    mount_rpy_deg: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0),
        description="deg, the sensor frame in the valve frame (roll, pitch, yaw; fixed axes"
        " x-y-z); the controller believes the nominal mounting (0, 0, 0)",
    )


class WorldWristSensorConfig(_TransducerConfig):
    """The simulated F/T sensor between the Gen3's bracelet and the gripper (MuJoCo world):
    it reads the force and moment the bracelet exerts on the gripper, about the flange
    (end_effector_link's origin), untared: the contact and the gripper's weight. Defaults:
    the same Mini40 SI-80-4 as under the valve (an assumption: moved to the wrist, its 4 N·m
    holds the loop at 5° plus the gripper's ~0.5 N·m; docs/sensing.md)."""

    mount_rpy_deg: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0),
        description="deg, the sensor frame in end_effector_link (roll, pitch, yaw; fixed axes"
        " x-y-z); the controller believes [sensing] wrist_sensor_rpy_deg",
    )


class WorldJointTorqueConfig(_Strict):
    """The Gen3's joint torque sensors in the simulated world (MuJoCo world): each joint reports
    gain × (its actuator torque) + offset + drift × t + white noise, delayed by the latency.
    Kinova publishes no noise or drift figure: the defaults are assumptions (offsets that
    drift over minutes, as users report of the external-wrench estimates; docs/reference:
    kinova_gen3.md §4-5)."""

    noise_Nm: float = Field(0.05, ge=0, le=5, description="N·m, white noise std per joint")
    offset_Nm: tuple[float, float, float, float, float, float, float] = Field(
        (0.3, -0.5, 0.4, -0.2, 0.5, -0.3, 0.2),
        description="N·m, offset of each joint's reading at t = 0 (assumed, within ±0.5)",
    )
    drift_Nm_per_s: tuple[float, float, float, float, float, float, float] = Field(
        (0.002, -0.0015, 0.001, -0.002, 0.0015, -0.001, 0.002),
        description="N·m/s, linear drift of each offset (assumed: ~0.5 N·m in 5 minutes)",
    )
    gain: tuple[float, float, float, float, float, float, float] = Field(
        (1.0,) * 7, description="-, per-joint gain error of the readings"
    )
    latency_s: float = Field(
        0.0, ge=0, le=0.1, description="s, from the joint to the reading (at most 0.1)"
    )
    _component_bounds = {
        "offset_Nm": (-10.0, 10.0),
        "drift_Nm_per_s": (-0.1, 0.1),
        "gain": (0.5, 2.0),
    }


class MujocoWorldConfig(_Strict):
    """The MuJoCo world (``[world] engine = "mujoco"``): what it adds to the shared ``[world]``
    (arm, calibration, joint stiffness, contact springs, valve bearing, sensor)."""

    timestep_s: float = Field(
        1.0e-3,
        gt=0,
        le=1.0e-3,
        description="s, MuJoCo's step; a whole number of steps make one control period"
        " (runner.dt); the stiff contact's fastest mode (the valve on its springs, r_V √(2k/I))"
        " needs ≤ 1 ms",
    )
    contact_model: Literal["springs", "pads"] = Field(
        "springs",
        description="-, springs: the paper's two zero-length springs (tendons); pads: each"
        " finger a pad of pad_points × pad_points springs over its width and depth, the same"
        " total stiffness (a contact the estimator does not assume)",
    )
    pad_width_m: float = Field(
        0.02, gt=0, le=0.05, description="m, pad extent across the finger (tool y axis)"
    )
    pad_depth_m: float = Field(
        0.01, gt=0, le=0.05, description="m, pad extent along the gripper axis (tool z axis)"
    )
    pad_points: int = Field(3, ge=2, le=7, description="-, springs per pad side (a square grid)")
    contact_damping_Ns_per_m: float = Field(
        20.0, ge=0, le=1.0e4, description="N·s/m, damping of each contact spring (in parallel)"
    )
    joint_damping_ratio: float = Field(
        1.0,
        gt=0,
        le=10.0,
        description="-, each joint servo's damping as a fraction of critical for its stiffness"
        " (world.joint_stiffness_Nm_per_deg) and the arm's inertia about it at the start"
        " posture: c_i = 2 ζ √(K_j M_ii)",
    )
    gravity_m_s2: tuple[float, float, float] = Field(
        (0.0, 0.0, -9.81), description="m/s², gravity in the base frame"
    )
    valve_mass_kg: float = Field(0.5, gt=0, le=50, description="kg, the valve's turning part")
    valve_inertia_kgm2: float = Field(
        2.0e-3, gt=0, le=10, description="kg·m², the turning part about its axis"
    )
    gripper_mass_kg: float = Field(
        0.925, gt=0, le=5, description="kg, Robotiq 2F-85 (its datasheet: 925 g)"
    )
    gripper_com_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.055),
        description="m, gripper centre of mass in end_effector_link (assumed on the axis,"
        " about half its 0.12 m length: no published figure found)",
    )
    gripper_inertia_kgm2: tuple[float, float, float] = Field(
        (1.2e-3, 1.2e-3, 6e-4),
        description="kg·m², gripper principal inertias about its centre of mass, axes of"
        " end_effector_link (assumed: a 0.925 kg body about 0.09 × 0.08 × 0.12 m)",
    )
    settle_s: float = Field(
        0.3, ge=0, le=5, description="s, the arm settles in the grasp before the clock starts"
    )


class WorldConfig(_Strict):
    """What the simulator simulates: the truth the controller must find, never reads."""

    engine: Literal["paper", "mujoco"] = Field(
        "paper",
        description="-, the physics: paper (quasi-static compliant Gen3 + two springs, no"
        " gravity; the estimator's own model) or mujoco (the same arm and grasp as rigid bodies"
        " with gravity and dynamics in MuJoCo, springs or pad contact: [world.mujoco])",
    )
    misalignment_deg: float = Field(
        5.0, ge=0, le=15, description="deg, tilt between gripper and valve axes at the start"
    )
    misalignment_direction_deg: float = Field(
        0.0, ge=-360, le=360, description="deg, direction of that tilt in the valve frame"
    )
    offset: tuple[float, float, float] = Field(
        (0.005, 0.0, 0.0), description="m, gripper centre in the valve frame at the start"
    )
    _component_bounds = {"offset": (-OFFSET_MAX_M, OFFSET_MAX_M), "q_start_deg": (-360, 360)}
    q_start_deg: tuple[float, float, float, float, float, float, float] = Field(
        (0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0),
        description="deg, joint positions of the grasp (joints 1..7)",
    )
    joint_stiffness_Nm_per_deg: float = Field(
        0.5,
        gt=0,
        le=1e9,
        description="N·m/deg, every joint (Gen3 low-compliance mode, paper III-A)",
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
    wrist_sensor: WorldWristSensorConfig = Field(
        default_factory=WorldWristSensorConfig,
        description="-, the F/T sensor at the wrist (MuJoCo world)",
    )
    joint_torque: WorldJointTorqueConfig = Field(
        default_factory=WorldJointTorqueConfig,
        description="-, the joint torque sensors (MuJoCo world)",
    )
    newton_iterations: int = Field(
        1, ge=1, le=20, description="-, Gauss-Newton iterations per tick of the quasi-static solve"
    )
    mujoco: MujocoWorldConfig = Field(
        default_factory=MujocoWorldConfig, description="-, the MuJoCo world (engine = mujoco)"
    )
    seed: int = Field(0, ge=0, description="-, seed of the sensor noise")

    @field_validator("offset", "tool_offset", mode="before")
    @classmethod
    def _three_components(cls, value: Any) -> Any:
        return _three(value, "m")

    @model_validator(mode="after")
    def _offset_on_the_valve(self) -> WorldConfig:
        _check_offset_on_the_valve("offset", self.offset, self.contact)
        return self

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
    sensing: SensingConfig = Field(default_factory=SensingConfig)
    commissioning: CommissioningConfig = Field(default_factory=CommissioningConfig)
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    runner: RunnerConfig = Field(default_factory=RunnerConfig)
    hardware: HardwareConfig = Field(default_factory=HardwareConfig)
    world: WorldConfig = Field(default_factory=WorldConfig)

    @model_validator(mode="after")
    def _loop_estimator_consistent(self) -> AlignConfig:
        try:
            self.loop_estimator()
        except ValidationError as error:
            problems = "; ".join(item["msg"] for item in error.errors())
            message = f"[estimator] with the [closed_loop.estimator] overrides: {problems}"
            raise ValueError(message) from None
        return self

    @model_validator(mode="after")
    def _saturation_stop_on_real_arms(self) -> AlignConfig:
        # The wrench limits may be looser than the sensor's range (the configuration cannot
        # know a real sensor's): the saturation stop covers the rest, so it stays on with a
        # real arm (docs/configuration.md, "Physical bounds").
        if not self.supervisor.stop_on_saturation and not registry.simulated(
            "arm", self.hardware.arm
        ):
            raise ValueError(
                f"supervisor.stop_on_saturation = false with the real arm {self.hardware.arm!r}"
                " switches off the stop on saturated F/T samples (their values are garbage)."
                " Fix: remove it (it may be off in simulation only)"
            )
        return self

    def loop_estimator(self) -> EstimatorConfig:
        """[estimator] with the [closed_loop.estimator] overrides: the loop's estimator."""
        return EstimatorConfig(**{**self.estimator.model_dump(), **self.closed_loop.estimator})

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
        message = item["msg"].removeprefix("Value error, ")
        got = _short_repr(item.get("input"))
        if item["type"] == "extra_forbidden":
            hint = " Fix: remove it or check its spelling against config/default.toml."
        elif item["type"] in _BOUND_ERRORS:
            interval = _interval(loc) if _is_key(loc) else "its bounds"
            hint = (
                f" Fix: a value in {interval}; docs/configuration.md, 'Physical bounds', says why."
            )
        elif "Fix:" in message:
            hint = ""
        else:
            hint = " Fix: see the commented value in config/default.toml."
        lines.append(f"  {loc}: {message} (got {got}).{hint}")
    return "\n".join(lines)


_BOUND_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}


def _short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a 100,000-item array is not echoed)."""
    try:
        text = repr(value)
    except RecursionError:
        text = f"<a {type(value).__name__} nested too deeply to show>"
    return text if len(text) <= limit else text[: limit - 5] + " ...]"


def _is_key(key: str) -> bool:
    try:
        _field_of(key)
    except KeyError:
        return False
    return True


def _field_of(key: str) -> tuple[type[BaseModel], str]:
    """The model and field name of a dotted key (``closed_loop.estimator.X``: [estimator]'s);
    a ``KeyError`` names a key the schema does not have."""
    model: type[BaseModel] = AlignConfig
    parts = key.split(".")
    if parts[:2] == ["closed_loop", "estimator"] and len(parts) == 3:
        model, parts = EstimatorConfig, parts[2:]
    for index, part in enumerate(parts):
        info = model.model_fields.get(part)
        if info is None:
            raise KeyError(key)
        if index == len(parts) - 1:
            return model, part
        annotation = info.annotation
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            raise KeyError(key)
        model = annotation
    raise KeyError(key)


# Bounds a validator keeps (not a Field's ge/le): dotted key -> (low, high).
_VALIDATOR_BOUNDS = {
    "controller.turn_rate_rad_s": (-TURN_RATE_MAX_RAD_S, TURN_RATE_MAX_RAD_S),
}


def physical_bounds(key: str) -> tuple[float, float]:
    """``(low, high)`` of a numeric key (dotted, e.g. ``"world.misalignment_deg"``; each
    component of a vector key), in the key's unit, read from the schema's own bounds
    (``-inf``/``inf``: none on that side; whether a bound is inclusive: :func:`bound_problem`).
    A ``KeyError`` names a key the schema does not have. Checks that involve two keys
    (r_G/r_V, the offset inside the rim, a bias inside the sensor's range) are the model's:
    validate a whole configuration for those (``AlignConfig.overlay``)."""
    model, name = _field_of(key)
    if key in _VALIDATOR_BOUNDS:
        return _VALIDATOR_BOUNDS[key]
    components = getattr(model, "_component_bounds", {})
    if name in components:
        low, high = components[name]
        return (float(low), float(high))
    low, high = -math.inf, math.inf
    for item in model.model_fields[name].metadata:
        if isinstance(item, annotated_types.Ge | annotated_types.Gt):
            low = float(item.ge if isinstance(item, annotated_types.Ge) else item.gt)
        elif isinstance(item, annotated_types.Le | annotated_types.Lt):
            high = float(item.le if isinstance(item, annotated_types.Le) else item.lt)
    return (low, high)


def bound_problem(key: str, value: float) -> str | None:
    """Why ``value`` is outside the schema's bounds of ``key`` (``None``: it is inside, or
    ``key`` has none): for callers that vary a key over a range (study and tune ranges) and
    want to refuse a range before running it. Exclusive bounds (``gt``/``lt``) are honoured."""
    exclusive_low, exclusive_high = _exclusive(key)
    low, high = physical_bounds(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
        return f"{key} must be a number, not {value!r}"
    below = value <= low if exclusive_low else value < low
    above = value >= high if exclusive_high else value > high
    if below or above:
        return (
            f"{key} = {value!r} is outside its physical bounds {_interval(key)}"
            " (docs/configuration.md, 'Physical bounds')"
        )
    return None


def _exclusive(key: str) -> tuple[bool, bool]:
    """Whether the low and high bounds of ``key`` exclude the bound itself (gt, lt)."""
    model, name = _field_of(key)
    if key in _VALIDATOR_BOUNDS or name in getattr(model, "_component_bounds", {}):
        return (False, False)
    metadata = model.model_fields[name].metadata
    return (
        any(isinstance(item, annotated_types.Gt) for item in metadata),
        any(isinstance(item, annotated_types.Lt) for item in metadata),
    )


def _interval(key: str) -> str:
    """``"(0, 0.2]"``: the bounds of ``key`` as an interval."""
    low, high = physical_bounds(key)
    exclusive_low, exclusive_high = _exclusive(key)
    left, right = "(" if exclusive_low else "[", ")" if exclusive_high else "]"
    return f"{left}{low:g}, {high:g}{right}"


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

    Whatever the file is, this ends: at most :data:`MAX_FILE_BYTES` are read (``/dev/zero``
    is "larger than 1 MiB", not 2.4 GB of memory), the text must be UTF-8 (a BOM is
    accepted), and tables and arrays nest at most :data:`MAX_NESTING` deep.
    """
    path = Path(path)
    fix = f"Fix: pass a TOML file ({template} is a template)."
    try:
        with open(path, "rb") as file:
            if stat.S_ISDIR(os.fstat(file.fileno()).st_mode):
                raise IsADirectoryError(path)
            raw = file.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(
            f"{kind} {path} does not exist. Fix: pass an existing TOML file "
            f"({template} is a template)."
        ) from None
    except IsADirectoryError:
        raise ConfigError(f"{kind} {path} is a directory, not a file. {fix}") from None
    except OSError as error:
        reason = error.strerror or str(error)
        raise ConfigError(f"cannot read {kind} {path}: {reason}. {fix}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(
            f"{kind} {path} is larger than {MAX_FILE_BYTES >> 20} MiB: not a configuration"
            f" (config/default.toml is ~20 kB). {fix}"
        )
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise ConfigError(
            f"{kind} {path} is not UTF-8 text (byte 0x{raw[error.start]:02x} at offset"
            f" {error.start}; a binary file?). Fix: save it as UTF-8 TOML."
        ) from None
    if not text.strip():
        raise ConfigError(
            f"{kind} {path} is empty. Fix: write the keys to change (copy them from {template}),"
            " or leave the file out"
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path} is not valid TOML: {error}{_at_line(text, error)}") from None
    except RecursionError:
        raise ConfigError(
            f"{path}: tables or arrays nested too deeply to read (at most {MAX_NESTING}"
            " levels; no key of the schema nests more than 5). Fix: flatten them."
        ) from None
    where = _too_deep(data)
    if where is not None:
        raise ConfigError(
            f"{path}: {where} is nested deeper than {MAX_NESTING} levels; no key of the schema"
            " is. Fix: remove it or check it against config/default.toml."
        )
    return data


def _at_line(text: str, error: tomllib.TOMLDecodeError) -> str:
    """``"; line 3 reads 'k = 2.0'"``: the line a TOML error points at (a duplicate key's
    message names no key)."""
    found = re.search(r"at line (\d+)", str(error))
    lines = text.splitlines()
    if found is None or not 1 <= int(found.group(1)) <= len(lines):
        return ""
    line = lines[int(found.group(1)) - 1].strip()
    line = line if len(line) <= 60 else line[:57] + "..."
    return f"; line {found.group(1)} reads {line!r}"


def _too_deep(data: Any) -> str | None:
    """The dotted path of the first value nested deeper than :data:`MAX_NESTING` (tables
    and arrays both count), walked without recursion; ``None`` if there is none."""
    stack: list[tuple[Any, str, int]] = [(data, "", 0)]
    while stack:
        node, where, depth = stack.pop()
        if depth > MAX_NESTING:
            return where or "(top level)"
        if isinstance(node, dict):
            prefix = f"{where}." if where else ""
            stack.extend((v, f"{prefix}{k}", depth + 1) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend((v, f"{where}[{i}]", depth + 1) for i, v in enumerate(node))
    return None


def read_kinematic_calibration(path: str | Path) -> KinematicCalibrationConfig:
    """The ``[robot.calibration]`` table of a TOML file (as ``calibrate`` writes it),
    validated (:func:`align_ctrl.configure.load_kinematic_calibration` gives its
    ``KinematicCalibration``)."""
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
        return KinematicCalibrationConfig.model_validate(core)
    except ValidationError as error:
        raise ConfigError(_describe(error, f"{path} [robot.calibration]")) from None


def parse_override(text: str) -> tuple[str, Any]:
    """``"section.key=value"`` → (dotted key, value); the value is read as TOML (numbers,
    booleans, arrays, quoted strings), a bare word as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: write KEY=VALUE, e.g. controller.tilt_gain_per_s=2.5")
    if not all(part.strip() for part in key.split(".")):
        raise ConfigError(
            f"--set {text!r}: the key {key!r} has an empty part. Fix: SECTION.KEY=VALUE, e.g."
            " controller.tilt_gain_per_s=2.5"
        )
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    except RecursionError:
        value = None
    if value is None or _too_deep(value) is not None:
        raise ConfigError(
            f"--set {key}=...: the value is nested deeper than {MAX_NESTING} levels. Fix: give"
            " a number, a boolean, a quoted string or a flat array"
        )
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
        calibration = read_kinematic_calibration(calib_path)
        robot = {k: v for k, v in robot.items() if k != "calibration_file"}
        robot["calibration"] = calibration.model_dump()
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
