"""Where the reaction wrench comes from: the F/T under the valve, at the wrist, or the joint
torques (docs/sensing.md).

The estimator and the controller work on one quantity, the *contact wrench* on the gripper in
the paper's sign (spring forces on the gripper, their moments about the valve centre), in the
*sensing frame* ``R_base_sensor``: the valve sensor's believed mounting, or the tool frame at
the start of the turn (wrist, joints). The moment about the tool origin is the one about the
valve centre, since ``p_G × f = 0`` for the model's springs (docs/sensing.md, "Moments about
the valve centre"). How a sensor reports is configuration (:func:`reading_sign`): ATI sensors
report the load applied to the tool side (ATI Net F/T manual 9620-05-NET FT). Each adapter is a
loop sensor (``read()`` → :class:`WrenchReading`) around the driver; the driver's lifecycle,
status words and statistics pass through.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.constants import SENSOR_REPORTS
from align_ctrl.gen3 import GEN3_INERTIALS
from align_ctrl.kinematics import Gen3Kinematics
from align_ctrl.signals import JointState, WrenchReading


def reading_sign(reports: str, tool_side_toward_load: bool) -> float:
    """``s`` in ``wrench the controller uses = s · wrench the sensor reports`` for a sensor
    reporting as ``reports`` (:data:`SENSOR_REPORTS`) with its tool side toward the load or
    away from it (upside down). The controller's wrench is the one on the load-side body, what
    the tool side exerts when it faces the load. Simulated sensors sign with it too."""
    if reports not in SENSOR_REPORTS:
        raise ValueError(f"reports = {reports!r}: one of {', '.join(SENSOR_REPORTS)}")
    exerted = 1.0 if reports == "exerted_by_tool_side" else -1.0
    return exerted if tool_side_toward_load else -exerted


class SignedSensor:
    """A sensor driver whose samples are multiplied by ``sign`` (:func:`reading_sign`)."""

    def __init__(self, driver: Any, sign: float) -> None:
        if sign not in (1.0, -1.0):
            raise ValueError(f"sign = {sign!r}: +1 or -1")
        self.driver, self.sign = driver, float(sign)

    def read(self) -> WrenchReading | None:
        reading = self.driver.read()
        if reading is None or self.sign == 1.0:
            return reading
        return replace(reading, wrench_sensor=-reading.wrench_sensor)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.driver, name)


@dataclass(frozen=True)
class ToolLoad:
    """The believed tool load on the wrist sensor: mass (kg), centre of mass in
    end_effector_link (m) and gravity in the base frame (m/s²)."""

    mass_kg: float
    com_ee_m: tuple[float, float, float]
    gravity_base_m_s2: tuple[float, float, float]


def contact_from_wrist(
    wrench_wrist: NDArray[np.float64],
    R_base_ee: NDArray[np.float64],
    R_ee_wrist: NDArray[np.float64],
    p_ee_tool: NDArray[np.float64],
    load: ToolLoad,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The contact's wrench on the gripper, base axes ``(f, m about the tool origin)``, from the
    bracelet's wrench on the gripper (sensor axes, about the flange). Static equilibrium with
    the weight ``W`` at ``c`` (the turn is slow)::

        f = −F_b − W,    m_tool = −M_b − c × W − p_tool × f
    """
    F_b, M_b = R_ee_wrist @ wrench_wrist[:3], R_ee_wrist @ wrench_wrist[3:]
    weight = load.mass_kg * (R_base_ee.T @ np.asarray(load.gravity_base_m_s2, dtype=float))
    f = -F_b - weight
    com = np.asarray(load.com_ee_m, dtype=float)
    m_tool = -M_b - np.cross(com, weight) - np.cross(p_ee_tool, f)
    return R_base_ee @ f, R_base_ee @ m_tool


class ArmStateTap:
    """An arm driver that keeps the last :class:`JointState` it read (``last_state``)."""

    def __init__(self, arm: Any) -> None:
        self._arm = arm
        self.last_state: JointState | None = None

    def read(self) -> JointState:
        self.last_state = self._arm.read()
        return self.last_state

    def __getattr__(self, name: str) -> Any:
        return getattr(self._arm, name)


class WristContactSensor:
    """The wrist F/T driver's samples as contact wrenches in the sensing frame, at the pose of
    the tapped arm's last state (None before it); flags are kept. ``R_ee_wrist``: sensor axes
    → end_effector_link axes; ``R_base_sensor``: the sensing frame's axes → base axes."""

    def __init__(
        self,
        driver: Any,
        arm: ArmStateTap,
        kinematics: Gen3Kinematics,
        load: ToolLoad,
        R_ee_wrist: NDArray[np.float64],
        R_base_sensor: NDArray[np.float64],
    ) -> None:
        self._driver, self._arm, self._kinematics, self._load = driver, arm, kinematics, load
        self._R_ee_wrist = np.array(R_ee_wrist, dtype=float)
        self._R_sensor_base = np.array(R_base_sensor, dtype=float).T
        self._p_ee_tool = np.array(kinematics.tool_offset, dtype=float)

    @property
    def load(self) -> ToolLoad:
        """The tool load this sensor removes (``[sensing]``)."""
        return self._load

    @property
    def R_ee_wrist(self) -> NDArray[np.float64]:
        """The wrist sensor's mounting in the end-effector frame (``[sensing]``)."""
        return self._R_ee_wrist.copy()

    def read(self) -> WrenchReading | None:
        reading = self._driver.read()
        state = self._arm.last_state
        if reading is None or state is None:
            return None
        R_base_ee = self._kinematics.tool_pose(state.q).rotation
        f, m = contact_from_wrist(
            reading.wrench_sensor, R_base_ee, self._R_ee_wrist, self._p_ee_tool, self._load
        )
        R = self._R_sensor_base
        return replace(reading, wrench_sensor=np.concatenate((R @ f, R @ m)))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._driver, name)


class JointGravity:
    """The believed gravity torque ``g(q)`` (N·m, joints 1..7): the calibrated kinematics,
    Kinova's link inertials (:data:`align_ctrl.gen3.GEN3_INERTIALS`) and the tool load."""

    def __init__(self, kinematics: Gen3Kinematics, load: ToolLoad) -> None:
        model = kinematics.model.copy()
        links = tuple(GEN3_INERTIALS)[1:]  # the child link of joint_1 … joint_7
        for j, link in enumerate(links, start=1):
            mass, com, (ixx, iyy, izz, ixy, ixz, iyz) = GEN3_INERTIALS[link]
            inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
            model.inertias[j] = pin.Inertia(mass, np.array(com), inertia)
        ee = model.frames[model.getFrameId("end_effector_link")].placement  # in joint 7's frame
        # Gravity needs the tool's mass and centre of mass only (its inertia: a point mass).
        tool = pin.Inertia(load.mass_kg, np.asarray(load.com_ee_m, dtype=float), np.zeros((3, 3)))
        model.inertias[7] = model.inertias[7] + ee.act(tool)
        model.gravity.linear = np.asarray(load.gravity_base_m_s2, dtype=float)
        self._model, self._data = model, model.createData()
        self._dq = np.asarray(kinematics.calibration.dq, dtype=float)

    def torques(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """``g(q)`` at the measured joints ``q`` (rad; the calibration's offsets added)."""
        return pin.computeGeneralizedGravity(self._model, self._data, q + self._dq).copy()


def contact_from_joint_torques(
    tau: NDArray[np.float64], gravity: NDArray[np.float64], J_tool: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The contact's wrench on the gripper, base axes ``(f, m_tool)``: at rest
    ``τ = g(q) − J_toolᵀ w``, solved in the least-squares sense ``w = (J Jᵀ)⁻¹ J (g − τ)``
    (torque no wrench at the tool explains is dropped)."""
    w = np.linalg.solve(J_tool @ J_tool.T, J_tool @ (gravity - tau))
    return w[:3], w[3:]


@dataclass
class JointTorqueStats:
    """Counters of :class:`JointTorqueSensor`: the arm states converted."""

    received: int = 0


class JointTorqueSensor:
    """The arm's joint torques, less ``offsets_Nm``, as contact wrenches in the sensing frame:
    one sample per new state of the tapped arm (None until then). Its lifecycle is the arm's:
    the loop's lifecycle calls on it do nothing."""

    def __init__(
        self,
        arm: ArmStateTap,
        kinematics: Gen3Kinematics,
        gravity: JointGravity,
        R_base_sensor: NDArray[np.float64],
        offsets_Nm: NDArray[np.float64],
    ) -> None:
        self._arm, self._kinematics, self._gravity = arm, kinematics, gravity
        self._offsets = np.array(offsets_Nm, dtype=float)
        self._R_sensor_base = np.array(R_base_sensor, dtype=float).T
        self._last_t: float | None = None
        self._sequence = 0
        self.stats = JointTorqueStats()

    @property
    def offsets_Nm(self) -> NDArray[np.float64]:
        """The joint-torque offsets this sensor removes (``[sensing]``), N·m."""
        return self._offsets.copy()

    @property
    def faulted(self) -> bool:
        return bool(self._arm.faulted)

    @property
    def fault_reason(self) -> str:
        return str(self._arm.fault_reason or "")

    def describe(self, status: int) -> str:
        return f"joint-torque sample status 0x{status:08x}"

    def configure(self) -> None:
        """Nothing: the lifecycle is the arm's."""

    activate = deactivate = start = close = configure

    def read(self) -> WrenchReading | None:
        state = self._arm.last_state
        if state is None or state.t == self._last_t:
            return None
        self._last_t = state.t
        _, J = self._kinematics.tool_pose_and_jacobian(state.q)
        tau = state.tau - self._offsets
        f, m = contact_from_joint_torques(tau, self._gravity.torques(state.q), J)
        R = self._R_sensor_base
        self._sequence += 1
        self.stats.received += 1
        return WrenchReading(state.t, self._sequence, np.concatenate((R @ f, R @ m)))
