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
    return ValveContact(springs.k, springs.r_gripper, springs.r_valve, tuple(where))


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
    return Gen3Kinematics(kinematic_calibration(world.calibration), tuple(world.tool_offset))


def _si(section: Any, **dump: Any) -> dict[str, Any]:
    """The keys and values of ``section``, angles in radians (a key's ``_deg`` read ``_rad``)."""
    values = section.model_dump(**dump)
    for key in [key for key in values if "_deg" in key]:
        values[key.replace("_deg", "_rad")] = math.radians(values.pop(key))
    return values


def _same_names(values: dict[str, Any], settings: type) -> dict[str, Any]:
    """The ``values`` that ``settings`` (a dataclass) has a field of the same name for."""
    names = {f.name for f in dataclasses.fields(settings)}
    return {key: value for key, value in values.items() if key in names}


def _estimator(section: EstimatorConfig, sensing_source: str | None) -> EstimatorSettings:
    mode = section.turn_harmonic
    on = mode == "on" or (mode == "auto" and sensing_source == "wrist")
    return EstimatorSettings(**{**_si(section), "turn_harmonic": on})


def estimator_settings(config: AlignConfig, sensing_source: str | None = None) -> EstimatorSettings:
    """``[estimator]`` for an offline fit of a recording made with ``sensing_source``."""
    return _estimator(config.estimator, sensing_source)


def loop_estimator_settings(config: AlignConfig) -> EstimatorSettings:
    """``[estimator]`` with the ``[closed_loop.estimator]`` overrides, as the loop uses it."""
    return _estimator(config.loop_estimator(), config.sensing.source)


def controller_settings(config: AlignConfig) -> ControllerSettings:
    """``[controller]`` (angles in radians) with the arm's compliance from ``[robot]`` and the
    lateral stiffness 2k from ``[contact]``."""
    return ControllerSettings(
        **_same_names(_si(config.controller), ControllerSettings),
        arm_joint_compliance_rad_per_Nm=math.radians(1.0) / config.robot.joint_stiffness_Nm_per_deg,
        contact_lateral_stiffness_N_per_m=valve_contact(config.contact).lateral_stiffness,
    )


def supervisor_settings(config: AlignConfig) -> SupervisorSettings:
    """``[supervisor]``, angles in radians."""
    return SupervisorSettings(**_si(config.supervisor))


def probe_settings(config: AlignConfig) -> ProbeSettings:
    """``[commissioning]``'s probe (without ``file``), angles in radians."""
    return ProbeSettings(**_si(config.commissioning, exclude={"file"}))


def pipeline_settings(config: AlignConfig) -> PipelineSettings:
    """The tick's settings: ``[controller]`` mode and baselines, ``[smoothing]``, the period."""
    sm = config.smoothing
    return PipelineSettings(
        **_same_names({**config.controller.model_dump(), **sm.model_dump()}, PipelineSettings),
        dt=config.runner.dt,
        max_acceleration=sm.max_acceleration_rad_s2,
        max_jerk=sm.max_jerk_rad_s3,
    )
