"""From the validated configuration to what the runtime modules take (Settings, the contact
model, the calibration, the arm models): each conversion written once."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

from align_ctrl.config import (
    AlignConfig,
    EstimatorConfig,
    KinematicCalibrationConfig,
    SpringsConfig,
    WorldConfig,
    read_kinematic_calibration,
)
from align_ctrl.controller import ControllerSettings
from align_ctrl.estimator import EstimatorSettings
from align_ctrl.kinematics import Gen3Kinematics, KinematicCalibration
from align_ctrl.model import ValveContact
from align_ctrl.pipeline import PipelineSettings
from align_ctrl.probe import ProbeSettings
from align_ctrl.supervisor import SupervisorSettings


def valve_contact(
    springs: SpringsConfig, offset: tuple[float, float, float] | None = None
) -> ValveContact:
    """The :class:`ValveContact` of ``springs``, gripper centre at ``offset`` (None: its own)."""
    where = springs.offset if offset is None else offset  # type: ignore[attr-defined]
    return ValveContact(
        k=springs.k, r_gripper=springs.r_gripper, r_valve=springs.r_valve, offset=tuple(where)
    )


def kinematic_calibration(section: KinematicCalibrationConfig) -> KinematicCalibration:
    """δq, δl of a ``[robot.calibration]`` / ``[world.calibration]`` table."""
    return KinematicCalibration(dq=section.dq, dl=section.dl)


def load_kinematic_calibration(path: str | Path) -> KinematicCalibration:
    """The ``[robot.calibration]`` table of a TOML file (as ``calibrate`` writes it)."""
    return kinematic_calibration(read_kinematic_calibration(path))


def robot_kinematics(config: AlignConfig) -> Gen3Kinematics:
    """The arm model the controller uses (``[robot]``)."""
    robot = config.robot
    return Gen3Kinematics(kinematic_calibration(robot.calibration), tool_offset=robot.tool_offset)


def world_kinematics(world: WorldConfig) -> Gen3Kinematics:
    """The simulated arm's true model (``[world]`` calibration and tool offset)."""
    return Gen3Kinematics(
        kinematic_calibration(world.calibration), tool_offset=tuple(world.tool_offset)
    )


def _estimator(section: EstimatorConfig, sensing_source: str | None) -> EstimatorSettings:
    values = section.model_dump()
    values["ready_direction_std_rad"] = math.radians(values.pop("ready_direction_std_deg"))
    mode = values.pop("turn_harmonic")
    values["turn_harmonic"] = mode == "on" or (mode == "auto" and sensing_source == "wrist")
    return EstimatorSettings(**values)


def estimator_settings(config: AlignConfig, sensing_source: str | None = None) -> EstimatorSettings:
    """``[estimator]`` for an offline fit of a recording made with ``sensing_source``."""
    return _estimator(config.estimator, sensing_source)


def loop_estimator_settings(config: AlignConfig) -> EstimatorSettings:
    """``[estimator]`` with the ``[closed_loop.estimator]`` overrides, as the loop uses it."""
    return _estimator(config.loop_estimator(), config.sensing.source)


def controller_settings(config: AlignConfig) -> ControllerSettings:
    """``[controller]`` (angles in radians) with the arm's compliance from ``[robot]`` and the
    lateral stiffness 2k from ``[contact]``."""
    c = config.controller
    return ControllerSettings(
        **_same_names(c, ControllerSettings),
        tilt_integral_zone_rad=math.radians(c.tilt_integral_zone_deg),
        max_tilt_rate_rad_s=math.radians(c.max_tilt_rate_deg_s),
        max_total_tilt_rad=math.radians(c.max_total_tilt_deg),
        arm_joint_compliance_rad_per_Nm=math.radians(1.0) / config.robot.joint_stiffness_Nm_per_deg,
        contact_lateral_stiffness_N_per_m=valve_contact(config.contact).lateral_stiffness,
    )


def supervisor_settings(config: AlignConfig) -> SupervisorSettings:
    """``[supervisor]``, angles in radians."""
    values = config.supervisor.model_dump()
    values["max_total_tilt_rad"] = math.radians(values.pop("max_total_tilt_deg"))
    values["joint_limit_margin_rad"] = math.radians(values.pop("joint_limit_margin_deg"))
    return SupervisorSettings(**values)


def probe_settings(config: AlignConfig) -> ProbeSettings:
    """``[commissioning]``'s probe (without ``file``), angles in radians."""
    values = config.commissioning.model_dump()
    values.pop("file")
    for name in ("tilt", "frame_tolerance", "free_tilt", "free_turn"):
        values[f"{name}_rad"] = math.radians(values.pop(f"{name}_deg"))
    return ProbeSettings(**values)


def pipeline_settings(config: AlignConfig) -> PipelineSettings:
    """The tick's settings: ``[controller]`` mode and baselines, ``[smoothing]``, the period."""
    sm = config.smoothing
    return PipelineSettings(
        **_same_names(config.controller, PipelineSettings),
        dt=config.runner.dt,
        velocity_fraction=sm.velocity_fraction,
        max_acceleration=sm.max_acceleration_rad_s2,
        max_jerk=sm.max_jerk_rad_s3,
    )


def _same_names(section: Any, settings: type) -> dict[str, Any]:
    """The keys of ``section`` that ``settings`` (a dataclass) has a field of the same name for."""
    names = {f.name for f in dataclasses.fields(settings)}
    return {key: value for key, value in section.model_dump().items() if key in names}
