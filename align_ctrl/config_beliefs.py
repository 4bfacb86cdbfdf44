"""What the controller believes: the contact, the arm's model and where it senses."""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

from align_ctrl.config_base import (
    OFFSET_MAX_M,
    RADIUS_RATIO_MAX,
    SENSING_SOURCES,
    PerJoint,
    Reports,
    Strict,
    Vector3,
    reports_field,
)
from align_ctrl.constants import (
    N_JOINTS,
    N_ORIGINS,
    PAPER_TABLE2_DL,
    PAPER_TABLE2_DQ,
    calibration_bound_problem,
)
from align_ctrl.gen3 import TOOL_OFFSET_2F85


class SpringsConfig(Strict):
    """The two contact springs of paper Sec. II (values of its Fig. 3)."""

    k: float = Field(1.0e4, ge=1.0e2, le=1.0e7)
    """N/m, stiffness of each finger-pad spring"""
    r_gripper: float = Field(0.045, ge=0.005, le=0.2)
    """m, radius r_G of the finger contacts"""
    r_valve: float = Field(0.043, ge=0.005, le=0.2)
    """m, radius r_V of the valve at the contacts"""

    @model_validator(mode="after")
    def _a_grasp(self) -> SpringsConfig:
        # Radii apart by more than RADIUS_RATIO_MAX are no grasp of that valve.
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

    offset: Vector3 = (0.005, 0.005, 0.005)
    """m, gripper centre p_G in the valve frame (figure, synth-run)"""
    component_bounds: ClassVar = {"offset": (-OFFSET_MAX_M, OFFSET_MAX_M)}

    @model_validator(mode="after")
    def _offset_on_the_valve(self) -> ContactConfig:
        check_offset_on_the_valve(self.offset, self)
        return self


def check_offset_on_the_valve(offset: Any, springs: SpringsConfig) -> None:
    """Refuse a gripper centre off the axis by the smaller radius or more (a finger off the rim)."""
    lateral = math.hypot(offset[0], offset[1])
    radius = min(springs.r_gripper, springs.r_valve)
    if lateral >= radius:
        raise ValueError(
            f"offset is {1e3 * lateral:.3g} mm off the valve axis, not less than the radius"
            f" {1e3 * radius:.3g} mm (min of r_gripper, r_valve): a finger is off the rim."
            " Fix: give the offset in metres"
        )


class KinematicCalibrationConfig(Strict):
    """δq and δl of paper eq. (17) / Table II (conventions in :mod:`align_ctrl.kinematics`)."""

    dq: list[float] = Field(default_factory=lambda: [0.0] * N_JOINTS)
    """rad, added to the readings of joints 1..7"""
    dl: list[list[float]] = Field(default_factory=lambda: [[0.0] * 3 for _ in range(N_ORIGINS)])
    """m, added to the origins of joints 1..7 and the end effector, parent frame"""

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
        if (problem := calibration_bound_problem(self.dq, self.dl)) is not None:
            raise PydanticCustomError("implausible_calibration", "{problem}", {"problem": problem})
        return self


def paper_table2() -> KinematicCalibrationConfig:
    """The paper's Table II: the default calibration of the arm and of the controller."""
    return KinematicCalibrationConfig(dq=list(PAPER_TABLE2_DQ), dl=list(map(list, PAPER_TABLE2_DL)))


class RobotConfig(Strict):
    """The controller's model of the arm: tool frame and kinematic calibration."""

    tool_offset: Vector3 = TOOL_OFFSET_2F85
    """m, tool frame (centre between the fingers) in end_effector_link (2F-85)"""
    calibration: KinematicCalibrationConfig = Field(default_factory=paper_table2)
    """-, δq/δl the controller believes (default: the paper's Table II; zeros: nominal; your
    robot: `align-ctrl calibrate kinematics`)"""
    calibration_file: str | None = None
    """-, TOML file with a [robot.calibration] table, relative to this file"""
    joint_stiffness_Nm_per_deg: float = Field(0.5, gt=0, le=1e9)
    """N·m/deg, every joint's stiffness the controller believes (Gen3 low-compliance mode,
    paper III-A; 1e9: rigid); scales the lateral force law"""

    @model_validator(mode="after")
    def _one_source(self) -> RobotConfig:
        if "calibration" in self.model_fields_set and self.calibration_file is not None:
            raise ValueError(
                "give either calibration or calibration_file, not both. Fix: remove one of them"
            )
        return self


class SensingConfig(Strict):
    """Where the controller measures the reaction wrench (docs/sensing.md), and what it
    believes of the tool between that sensor and the contact."""

    source: Literal[SENSING_SOURCES] = "valve"  # type: ignore[valid-type]
    """-, valve: the F/T under the valve; wrist: the F/T between bracelet and gripper (the
    tool's weight removed); joints: the Gen3's joint torques (gravity removed)"""
    tool_mass_kg: float = Field(0.925, gt=0, le=20)
    """kg, the tool's mass (the wrist sensor's load; Robotiq 2F-85 datasheet: 925 g)"""
    tool_com_m: Vector3 = (0.0, 0.0, 0.055)
    """m, its centre of mass in end_effector_link (assumed: on the axis, half its length)"""
    gravity_m_s2: Vector3 = (0.0, 0.0, -9.81)
    """m/s², gravity in the robot's base frame (upright base)"""
    wrist_sensor_rpy_deg: Vector3 = (0.0, 0.0, 0.0)
    """deg, the wrist sensor frame in end_effector_link (roll, pitch, yaw; fixed axes x-y-z)"""
    wrist_sensor_reports: Reports = reports_field("the wrist F/T")
    wrist_sensor_tool_side: Literal["gripper", "bracelet"] = "gripper"
    """-, which way the wrist F/T's tool side faces: gripper (normal) or bracelet (upside down)"""
    joint_torque_offsets_Nm: PerJoint = (0.0,) * 7
    """N·m, the joint torque offsets the controller removes (from `align-ctrl commission`)"""
    component_bounds: ClassVar = {
        "tool_com_m": (-0.5, 0.5),
        "gravity_m_s2": (-20.0, 20.0),
        "joint_torque_offsets_Nm": (-5.0, 5.0),
    }
