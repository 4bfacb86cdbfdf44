"""One way to build each part of the loop from the configuration: every command and test builds
the controller here, so a key means the same everywhere and no part has a default of its own."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.config import AlignConfig, ConfigError
from align_ctrl.configure import (
    controller_settings,
    loop_estimator_settings,
    pipeline_settings,
    robot_kinematics,
    supervisor_settings,
    valve_contact,
)
from align_ctrl.pipeline import AlignmentPipeline
from align_ctrl.sensing import (
    ArmStateTap,
    JointGravity,
    JointTorqueSensor,
    SignedSensor,
    ToolLoad,
    WristContactSensor,
    reading_sign,
)
from align_ctrl.supervisor import Supervisor


def belief_R_base_sensor(
    config: AlignConfig, nominal: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """The sensor mounting the controller believes (sensor → base axes): ``[hardware]
    sensor_rpy_deg``, else the simulated set-up's ``nominal`` one."""
    if (rpy := config.hardware.sensor_rpy_deg) is not None:
        return np.array(pin.rpy.rpyToMatrix(*(math.radians(v) for v in rpy)))
    if nominal is None:
        raise ValueError(
            "hardware.sensor_rpy_deg is not set and the devices report no nominal mounting."
            " Fix: measure the F/T sensor's mounting in the base frame and set sensor_rpy_deg."
        )
    return np.array(nominal, dtype=float)


def belief_R_ee_wrist(config: AlignConfig) -> NDArray[np.float64]:
    """The believed wrist sensor mounting (sensor → end_effector_link axes)."""
    return np.array(pin.rpy.rpyToMatrix(*np.radians(config.sensing.wrist_sensor_rpy_deg)))


def sensor_convention(config: AlignConfig, source: str | None = None) -> dict[str, Any]:
    """How the F/T of ``source`` (valve or wrist; default ``[sensing] source``) reports and
    faces: its keys and values, the normal facing and the ``sign`` of ``reading_sign``."""
    source = source or config.sensing.source
    if source == "valve":
        hw = config.hardware
        keys = ("hardware.sensor_reports", "hardware.sensor_tool_side")
        reports, side, normal = hw.sensor_reports, hw.sensor_tool_side, "valve"
    elif source == "wrist":
        s = config.sensing
        keys = ("sensing.wrist_sensor_reports", "sensing.wrist_sensor_tool_side")
        reports, side, normal = s.wrist_sensor_reports, s.wrist_sensor_tool_side, "gripper"
    else:
        raise ValueError(f"source {source!r} has no F/T sensor")
    return {
        "reports_key": keys[0],
        "reports": reports,
        "tool_side_key": keys[1],
        "tool_side": side,
        "normal": normal,
        "sign": reading_sign(reports, side == normal),
    }


def convention_sensor(config: AlignConfig, driver: Any, source: str | None = None) -> Any:
    """The F/T ``driver`` of ``source`` with its samples in the controller's convention."""
    return SignedSensor(driver, sensor_convention(config, source)["sign"])


def check_sensing_source(config: AlignConfig, world_name: str, locations: Sequence[str]) -> None:
    """Refuse a ``[sensing] source`` that the world's sensor ``locations`` cannot serve."""
    source = config.sensing.source
    if source not in locations:
        raise ConfigError(
            f"sensing.source = {source!r}: the {world_name} world has no such sensor (it has:"
            f' {", ".join(locations)}). Fix: world.engine = "mujoco" (it has a wrist F/T and'
            ' joint torques with gravity), or sensing.source = "valve"'
        )


def build_sensing(
    config: AlignConfig, arm: Any, sensor: Any, R_base_sensor_nominal: NDArray[np.float64] | None
) -> tuple[Any, Any, NDArray[np.float64]]:
    """The loop's arm, sensor and sensing frame for ``[sensing] source`` (``sensor``: the F/T's
    driver, None for joints); wrist, joints: the contact wrench in the tool frame at the start."""
    sensing = config.sensing
    if sensing.source == "valve":
        sensor = convention_sensor(config, sensor)
        return arm, sensor, belief_R_base_sensor(config, R_base_sensor_nominal)
    kinematics = robot_kinematics(config)
    tap = ArmStateTap(arm)
    R_base_sensor = kinematics.tool_pose(arm.read().q).rotation.copy()
    load = ToolLoad(sensing.tool_mass_kg, tuple(sensing.tool_com_m), tuple(sensing.gravity_m_s2))
    if sensing.source == "joints":
        gravity = JointGravity(kinematics, load)
        offsets = np.asarray(sensing.joint_torque_offsets_Nm, dtype=float)
        sensor = JointTorqueSensor(tap, kinematics, gravity, R_base_sensor, offsets)
    else:
        signed, R_ee_wrist = convention_sensor(config, sensor), belief_R_ee_wrist(config)
        sensor = WristContactSensor(signed, tap, kinematics, load, R_ee_wrist, R_base_sensor)
    return tap, sensor, R_base_sensor


def build_pipeline(
    config: AlignConfig, R_base_sensor: NDArray[np.float64], q_start: NDArray[np.float64]
) -> AlignmentPipeline:
    """The controller the configuration describes, starting at the measured joints ``q_start``."""
    models = robot_kinematics(config), valve_contact(config.contact), R_base_sensor, q_start
    pipeline, controller = pipeline_settings(config), controller_settings(config)
    return AlignmentPipeline(*models, pipeline, controller, loop_estimator_settings(config))


def build_supervisor(
    config: AlignConfig, tick: Any, describe_sensor: Callable[[int], str] | None = None
) -> Supervisor:
    """The ``[supervisor]`` of the loop's ``tick`` (a pipeline or a probe) and its arm's limits."""
    limits = tick.kinematics.lower_limits, tick.kinematics.upper_limits
    settings = supervisor_settings(config)
    return Supervisor(settings, *limits, describe_sensor, estimate_in_use=tick.uses_estimate)
