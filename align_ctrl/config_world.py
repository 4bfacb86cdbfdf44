"""What the simulator simulates (``[world]``, a real robot ignores it): the truth to find."""

from __future__ import annotations

import math
from typing import ClassVar, Literal

from pydantic import Field, field_validator, model_validator

from align_ctrl.config_base import (
    OFFSET_MAX_M,
    PerJoint,
    Reports,
    Strict,
    Vector3,
    Wrench,
    reports_field,
)
from align_ctrl.config_beliefs import (
    KinematicCalibrationConfig,
    SpringsConfig,
    check_offset_on_the_valve,
    paper_table2,
)
from align_ctrl.gen3 import TOOL_OFFSET_2F85


class ValveBearingConfig(Strict):
    """The valve's bearing in the simulated world."""

    coulomb_Nm: float = Field(0.0, ge=0)
    """N·m, Coulomb friction (torque the bearing holds)"""
    viscous_Nms: float = Field(0.0, ge=0)
    """N·m·s, viscous friction"""


class _TransducerConfig(Strict):
    """A simulated six-axis F/T transducer: noise, bias, gain, counts, latency and range."""

    force_noise_N: float = Field(0.03, ge=0)
    """N, white noise std per axis"""
    torque_noise_Nm: float = Field(7.5e-4, ge=0)
    """N·m, white noise std per axis"""
    bias: Wrench = (0.0,) * 6
    """N and N·m, untared bias [fx, fy, fz, tx, ty, tz]"""
    gain: Wrench = (1.0,) * 6
    """-, per-axis gain error [fx, fy, fz, tx, ty, tz]"""
    force_resolution_N: float = Field(1.0 / 50.0, gt=0)
    """N, one count"""
    torque_resolution_Nm: float = Field(1.0 / 2000.0, gt=0)
    """N·m, one count"""
    latency_s: float = Field(0.0, ge=0, le=0.1)
    """s, from the contact to the sample"""
    reports: Reports = reports_field("the simulated sensor")
    flipped: bool = False
    """-, mounted upside down: its frame turned half a turn about x, the load on its tool side
    of the opposite sign (a mirror to a controller that believes the normal mounting)"""
    range: Wrench = (80.0, 80.0, 240.0, 4.0, 4.0, 4.0)
    """N and N·m, calibrated range per axis [fx, fy, fz, tx, ty, tz] (SI-20-1: 20, 20, 60, 1, 1,
    1; SI-40-2: 40, 40, 120, 2, 2, 2); beyond it a sample saturates"""

    @field_validator("range")
    @classmethod
    def _positive_range(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not all(math.isfinite(v) and v > 0 for v in value):
            raise ValueError("every axis's range must be a finite number > 0 (N, N·m)")
        return value

    component_bounds: ClassVar = {"gain": (0.5, 2.0)}  # a calibrated sensor is off by a few %

    @model_validator(mode="after")
    def _bias_within_range(self) -> _TransducerConfig:
        axes = ("fx", "fy", "fz", "tx", "ty", "tz")
        for axis, bias, range_ in zip(axes, self.bias, self.range, strict=True):
            if abs(bias) > range_:
                raise ValueError(
                    f"bias {axis} = {bias} is beyond that axis's range {range_} (N, N·m): the"
                    " axis would read saturated. Fix: a bias within the range"
                )
        return self


class WorldSensorConfig(_TransducerConfig):
    """The simulated F/T sensor under the valve (defaults: ATI Mini40 SI-80-4, whose 4 N·m
    covers the paper's loop at 5°; docs/reference: ati_ft.md)."""

    mount_rpy_deg: Vector3 = (0.0, 0.0, 0.0)
    """deg, the sensor frame in the valve frame (roll, pitch, yaw; fixed axes x-y-z)"""


class WorldWristSensorConfig(_TransducerConfig):
    """The simulated F/T sensor between the Gen3's bracelet and the gripper (MuJoCo world):
    it reads the force and moment the bracelet exerts on the gripper, about the flange
    (end_effector_link's origin), untared. Defaults: the valve's Mini40 SI-80-4, assumed
    (docs/sensing.md)."""

    mount_rpy_deg: Vector3 = (0.0, 0.0, 0.0)
    """deg, the sensor frame in end_effector_link (roll, pitch, yaw; fixed axes x-y-z)"""


class WorldJointTorqueConfig(Strict):
    """The Gen3's joint torque sensors in the simulated world (MuJoCo world): each joint reports
    gain × (its actuator torque) + offset + drift × t + white noise, delayed by the latency.
    The defaults are assumptions: Kinova publishes no such figure (docs/reference:
    kinova_gen3.md §4-5)."""

    noise_Nm: float = Field(0.05, ge=0, le=5)
    """N·m, white noise std per joint"""
    offset_Nm: PerJoint = (0.3, -0.5, 0.4, -0.2, 0.5, -0.3, 0.2)
    """N·m, offset of each joint's reading at t = 0 (assumed, within ±0.5)"""
    drift_Nm_per_s: PerJoint = (0.002, -0.0015, 0.001, -0.002, 0.0015, -0.001, 0.002)
    """N·m/s, linear drift of each offset (assumed: ~0.5 N·m in 5 minutes)"""
    gain: PerJoint = (1.0,) * 7
    """-, per-joint gain error of the readings"""
    latency_s: float = Field(0.0, ge=0, le=0.1)
    """s, from the joint to the reading"""
    component_bounds: ClassVar = {
        "offset_Nm": (-10.0, 10.0),
        "drift_Nm_per_s": (-0.1, 0.1),
        "gain": (0.5, 2.0),
    }


class MujocoWorldConfig(Strict):
    """The MuJoCo world (``[world] engine = "mujoco"``): what it adds to the shared ``[world]``
    (arm, calibration, joint stiffness, contact springs, valve bearing, sensor)."""

    timestep_s: float = Field(1.0e-3, gt=0, le=1.0e-3)
    """s, MuJoCo's step; a whole number of steps make one control period (the stiff contact's
    fastest mode, r_V √(2k/I), needs ≤ 1 ms)"""
    contact_model: Literal["springs", "pads"] = "springs"
    """-, springs: the paper's two zero-length springs; pads: each finger a pad of pad_points ×
    pad_points springs, the same total stiffness (a contact the estimator does not assume)"""
    pad_width_m: float = Field(0.02, gt=0, le=0.05)
    """m, pad extent across the finger (tool y axis)"""
    pad_depth_m: float = Field(0.01, gt=0, le=0.05)
    """m, pad extent along the gripper axis (tool z axis)"""
    pad_points: int = Field(3, ge=2, le=7)
    """-, springs per pad side (a square grid)"""
    contact_damping_Ns_per_m: float = Field(20.0, ge=0, le=1.0e4)
    """N·s/m, damping of each contact spring (in parallel)"""
    joint_damping_ratio: float = Field(1.0, gt=0, le=10.0)
    """-, each joint servo's damping, a fraction of critical at the start: c_i = 2 ζ √(K_j M_ii)"""
    gravity_m_s2: Vector3 = (0.0, 0.0, -9.81)
    """m/s², gravity in the base frame"""
    valve_mass_kg: float = Field(0.5, gt=0, le=50)
    """kg, the valve's turning part"""
    valve_inertia_kgm2: float = Field(2.0e-3, gt=0, le=10)
    """kg·m², the turning part about its axis"""
    gripper_mass_kg: float = Field(0.925, gt=0, le=5)
    """kg, Robotiq 2F-85 (its datasheet: 925 g)"""
    gripper_com_m: Vector3 = (0.0, 0.0, 0.055)
    """m, gripper centre of mass in end_effector_link (assumed: on the axis, half its length)"""
    gripper_inertia_kgm2: Vector3 = (1.2e-3, 1.2e-3, 6e-4)
    """kg·m², gripper principal inertias about its centre of mass, end_effector_link axes
    (assumed: a 0.925 kg body about 0.09 × 0.08 × 0.12 m)"""
    settle_s: float = Field(0.3, ge=0, le=5)
    """s, the arm settles in the grasp before the clock starts"""


class WorldConfig(Strict):
    """What the simulator simulates: the truth the controller must find, never reads."""

    engine: Literal["paper", "mujoco"] = "paper"
    """-, the physics: paper (quasi-static compliant Gen3 + two springs, no gravity: the
    estimator's own model) or mujoco (rigid bodies, gravity and dynamics: [world.mujoco])"""
    misalignment_deg: float = Field(5.0, ge=0, le=15)
    """deg, tilt between gripper and valve axes at the start"""
    misalignment_direction_deg: float = Field(0.0, ge=-360, le=360)
    """deg, direction of that tilt in the valve frame"""
    offset: Vector3 = (0.005, 0.0, 0.0)
    """m, gripper centre in the valve frame at the start"""
    component_bounds: ClassVar = {
        "offset": (-OFFSET_MAX_M, OFFSET_MAX_M),
        "q_start_deg": (-360, 360),
    }
    q_start_deg: PerJoint = (0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0)
    """deg, joint positions of the grasp (joints 1..7)"""
    joint_stiffness_Nm_per_deg: float = Field(0.5, gt=0, le=1e9)
    """N·m/deg, every joint (Gen3 low-compliance mode, paper III-A)"""
    tool_offset: Vector3 = TOOL_OFFSET_2F85
    """m, true tool frame in end_effector_link"""
    calibration: KinematicCalibrationConfig = Field(default_factory=paper_table2)
    """-, the arm's true δq/δl (the paper's Table II)"""
    contact: SpringsConfig = Field(default_factory=SpringsConfig)
    """-, the true contact springs"""
    valve: ValveBearingConfig = Field(default_factory=ValveBearingConfig)
    """-, the valve's bearing"""
    sensor: WorldSensorConfig = Field(default_factory=WorldSensorConfig)
    """-, the F/T sensor under the valve"""
    wrist_sensor: WorldWristSensorConfig = Field(default_factory=WorldWristSensorConfig)
    """-, the F/T sensor at the wrist (MuJoCo world)"""
    joint_torque: WorldJointTorqueConfig = Field(default_factory=WorldJointTorqueConfig)
    """-, the joint torque sensors (MuJoCo world)"""
    newton_iterations: int = Field(1, ge=1, le=20)
    """-, Gauss-Newton iterations per tick of the quasi-static solve"""
    mujoco: MujocoWorldConfig = Field(default_factory=MujocoWorldConfig)
    """-, the MuJoCo world (engine = mujoco)"""
    seed: int = Field(0, ge=0)
    """-, seed of the sensor noise"""

    @model_validator(mode="after")
    def _offset_on_the_valve(self) -> WorldConfig:
        check_offset_on_the_valve(self.offset, self.contact)
        return self

    @property
    def misalignment(self) -> tuple[float, float]:
        """(n1, n2): the valve axis seen from the gripper at the start pose (slopes)."""
        n_abs = math.tan(math.radians(self.misalignment_deg))
        beta = math.radians(self.misalignment_direction_deg)
        return (n_abs * math.cos(beta), n_abs * math.sin(beta))
