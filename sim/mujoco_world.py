"""The MuJoCo world: the same Gen3, grasp and valve as rigid bodies with gravity and dynamics.

A world the estimator did not write (:class:`sim.plant.SpringPlant` is its own quasi-static
model). The MJCF of :mod:`sim.mjcf` holds:

* **the arm**: the Gen3 chain with the *true* calibration (δl in each body's position, δq
  folded into its orientation, so ``qpos`` is the robot's reading), Kinova's published link
  inertials (ros2_kortex ``gen3_macro.xacro``) and a Robotiq 2F-85 as one rigid body;
* **the joint servos** of low-level servoing: stiffness ``joint_stiffness_Nm_per_deg`` (the
  spring plant's K_j), damped, holding the weight (the servo's integral action as MuJoCo's
  actuator gravity compensation: the torque sensors see it, the posture does not sag);
* **the valve** on a hinge with inertia, viscous (``damping``) and Coulomb (``frictionloss``:
  breakaway equals the Coulomb level) friction, placed as the spring plant places it;
* **the contact**: ``springs``, the paper's two springs as zero-rest-length tendons; or
  ``pads``, a grid of N² springs of k/N² per finger, which also resists rotation.

Sensors: the F/T under the valve (the mount's force on the valve, in static equilibrium the
paper's sign; the valve's weight tared), a wrist F/T (``wrist_ft``) and the seven actuator
torques (with the gravity they hold, as Kortex reports). The valve sensor's samples go through
the spring plant's :class:`sim.plant.SensorModel`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.config import AlignConfig
from align_ctrl.gen3 import JOINTS
from align_ctrl.signals import JointState, WrenchReading
from sim.mjcf import MujocoSettings
from sim.plant import JointTorqueModel, PlantTruth, SensorModel, seven_finite, truth_at
from sim.world import PlantWorld, mujoco_settings


class MujocoPlant:
    """The MuJoCo model of :class:`sim.mjcf.MujocoSettings`, one control period per
    :meth:`tick`, with the spring plant's driver-facing surface."""

    def __init__(self, settings: MujocoSettings) -> None:
        import mujoco

        self._mj = mujoco
        self.settings = s = settings
        self.dt = s.dt
        self.model = mujoco.MjModel.from_xml_string(s.mjcf)
        self.data = mujoco.MjData(self.model)
        model, data = self.model, self.data
        self._find_model_parts()
        self.q_cmd = np.array(s.q_start)
        data.qpos[self._arm_qpos] = self.q_cmd
        self.dq_cmd = np.zeros(7)
        mujoco.mj_forward(model, data)
        self._damp_servos()
        self.R_base_valve = data.xmat[self._valve_body].reshape(3, 3).copy()
        self.p_base_valve = data.xpos[self._valve_body].copy()
        # Tare the valve sensor: the turning part's weight (its centre of mass on the axis at
        # the sensor's origin: a force only), in valve axes.
        g = np.asarray(s.gravity_m_s2)
        self._tare_force = self.R_base_valve.T @ (model.body_subtreemass[self._valve_body] * g)
        # The arm settles in the grasp under the start command, then the clock starts.
        for _ in range(s.settle_steps):
            mujoco.mj_step(model, data)
        self.t, self._t0 = 0.0, data.time
        self.sensor_model = SensorModel(s.sensor, self.dt, np.random.default_rng(s.seed))
        self.R_base_sensor_true = self.R_base_valve @ self.sensor_model.R_valve_sensor
        self._sequence = 0
        rng = np.random.default_rng([s.seed, 2])
        self.joint_torque_model = JointTorqueModel(s.joint_torque, self.dt, rng)
        self.wrist_sensor_model: SensorModel | None = None  # started by start_wrist_sensor()
        self._emit()

    def _find_model_parts(self) -> None:
        """Indices of the joints, sites, sensors and springs, and the springs' constants."""
        model = self.model
        self._arm_qpos = np.array([model.jnt_qposadr[model.joint(s.name).id] for s in JOINTS])
        self._arm_dof = np.array([model.jnt_dofadr[model.joint(s.name).id] for s in JOINTS])
        self._valve_qpos = model.jnt_qposadr[model.joint("valve_hinge").id]
        self._tool = model.site("tool").id
        self._valve_body = model.body("valve_mount").id
        self._valve, self._wrist = (
            (model.sensor(f"{at}_force").adr[0], model.sensor(f"{at}_torque").adr[0])
            for at in ("valve", "wrist")
        )
        self._joint_tau = np.array([model.sensor(f"tau_{s.name}").adr[0] for s in JOINTS])
        pads = model.ntendon // 2  # every tendon is a contact spring, half on each finger
        names = [f"{side}{j}" for side in ("p", "m") for j in range(pads)]
        self._finger_sites = np.array([model.site(f"finger_{n}").id for n in names])
        self._rim_sites = np.array([model.site(f"rim_{n}").id for n in names])
        self._tendons = np.array([model.tendon(f"spring_{n}").id for n in names])
        self._spring_sites = np.concatenate([self._rim_sites, self._finger_sites])
        # The springs' constants as built (set_grasp's "closed") and as they are now.
        tendons = self._tendons
        self._tendon_closed = model.tendon_stiffness[tendons], model.tendon_damping[tendons]
        self._tendon_stiffness, self._tendon_damping = self._tendon_closed

    def _damp_servos(self) -> None:
        """Each servo's velocity gain c_i = 2 ζ √(K_j M_ii) at the start posture (tuned on its
        own joint: no slow ringing the controller would have to fight)."""
        model, data, mj = self.model, self.data, self._mj
        M = np.zeros((model.nv, model.nv))
        mj.mj_fullM(model, data, M)
        kj, zeta = self.settings.joint_stiffness_Nm_per_rad, self.settings.joint_damping_ratio
        for i, dof in enumerate(self._arm_dof):
            model.actuator_biasprm[i, 2] = -2.0 * zeta * math.sqrt(kj * M[dof, dof])
        self.servo_damping_Nms = -model.actuator_biasprm[:7, 2].copy()
        self._kj = kj
        self._set_servo_inputs()

    def _set_servo_inputs(self) -> None:
        """τ = K_j (q_cmd − q) + c (dq_cmd − dq) as an affine actuator: ctrl = K_j q_cmd +
        c dq_cmd. It damps the velocity *error* (damping dq would lag each joint by c·dq/K_j)."""
        self.data.ctrl[:] = self._kj * self.q_cmd + self.servo_damping_Nms * self.dq_cmd

    def tick(self) -> None:
        mj, model, data = self._mj, self.model, self.data
        self._set_servo_inputs()
        for _ in range(self.settings.substeps):
            mj.mj_step(model, data)
        self.t = data.time - self._t0
        self._sequence += 1
        self._emit()

    def set_grasp(self, closed: bool) -> None:
        """Close the grasp (the springs as built) or open it (every spring zero: nothing
        touches the tool), e.g. for commissioning's free poses."""
        stiffness, damping = (c * closed for c in self._tendon_closed)
        self.model.tendon_stiffness[self._tendons] = self._tendon_stiffness = stiffness
        self.model.tendon_damping[self._tendons] = self._tendon_damping = damping

    def valve_wrench(self) -> tuple[NDArray, NDArray]:
        """The F/T under the valve, tared ({V}; N, N·m about the valve centre; paper sign)."""
        s, (i, j) = self.data.sensordata, self._valve
        return s[i : i + 3] + self._tare_force, s[j : j + 3].copy()

    def wrist_wrench(self) -> tuple[NDArray, NDArray]:
        """The F/T between bracelet and gripper, untared (end_effector_link; N, N·m about its
        origin): the bracelet's force on the gripper."""
        s, (i, j) = self.data.sensordata, self._wrist
        return s[i : i + 3].copy(), s[j : j + 3].copy()

    def _emit(self) -> None:
        self.sensor_model.emit(self.t, *self.valve_wrench())
        self.joint_torque_model.emit(self.t, self.data.sensordata[self._joint_tau])
        if self.wrist_sensor_model is not None:
            self.wrist_sensor_model.emit(self.t, *self.wrist_wrench())

    def start_wrist_sensor(self) -> None:
        """Sample the wrist F/T of ``[world.wrist_sensor]`` from now on (its own noise)."""
        if self.wrist_sensor_model is None:
            rng = np.random.default_rng([self.settings.seed, 1])
            self.wrist_sensor_model = SensorModel(self.settings.wrist_sensor, self.dt, rng)
            self.wrist_sensor_model.emit(self.t, *self.wrist_wrench())

    def wrist_sample(self) -> WrenchReading:
        if self.wrist_sensor_model is None:
            raise RuntimeError("the wrist F/T is not started: call start_wrist_sensor()")
        return self.wrist_sensor_model.sample(self._sequence)

    def joint_state(self) -> JointState:
        """Positions, velocities and the joint torque sensors' readings."""
        q, dq = self.data.qpos[self._arm_qpos].copy(), self.data.qvel[self._arm_dof].copy()
        return JointState(self.t, q, dq, self.joint_torque_model.sample())

    def joint_torques_true(self) -> NDArray:
        """The actuator torques themselves (N·m; the servo's, the gravity it holds included)."""
        return self.data.sensordata[self._joint_tau].copy()

    def wrench_sample(self) -> WrenchReading:
        return self.sensor_model.sample(self._sequence)

    def command(self, q_ref: ArrayLike, dq_ref: ArrayLike | None = None) -> None:
        q = seven_finite(q_ref, "the joint reference must be 7 finite positions (rad)")
        velocity_error = "the joint velocity reference must be 7 finite values (rad/s)"
        dq = np.zeros(7) if dq_ref is None else seven_finite(dq_ref, velocity_error)
        self.q_cmd, self.dq_cmd = q, dq

    def contact_wrench(self) -> tuple[NDArray, NDArray]:
        """The springs' wrench on the gripper (paper sign), moments at the rim points about the
        valve centre; {V}; N, N·m. In Python floats: array handling would cost more than the
        physics step, and this runs on every recorded tick."""
        d, tendons = self.data, self._tendons
        sites = d.site_xpos[self._spring_sites].tolist()  # rims, then fingers
        n = len(tendons)
        tension = (
            self._tendon_stiffness * d.ten_length[tendons]
            + self._tendon_damping * d.ten_velocity[tendons]
        ).tolist()
        p0, p1, p2 = self.p_base_valve.tolist()
        f0 = f1 = f2 = m0 = m1 = m2 = 0.0
        for (v0, v1, v2), (g0, g1, g2), t in zip(sites[:n], sites[n:], tension, strict=True):
            g0, g1, g2 = v0 - g0, v1 - g1, v2 - g2  # finger → rim
            scale = t / max(math.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-300)
            g0, g1, g2 = g0 * scale, g1 * scale, g2 * scale  # on the gripper, towards the rim
            a0, a1, a2 = v0 - p0, v1 - p1, v2 - p2
            f0, f1, f2 = f0 + g0, f1 + g1, f2 + g2
            m0, m1, m2 = m0 + a1 * g2 - a2 * g1, m1 + a2 * g0 - a0 * g2, m2 + a0 * g1 - a1 * g0
        R_T = self.R_base_valve.T
        return R_T @ np.array((f0, f1, f2)), R_T @ np.array((m0, m1, m2))

    def truth(self) -> PlantTruth:
        d, tool = self.data, self._tool
        R_tool, q = d.site_xmat[tool].reshape(3, 3), d.qpos[self._arm_qpos]
        alpha = float(d.qpos[self._valve_qpos])
        return truth_at(self, R_tool, d.site_xpos[tool], self.contact_wrench(), alpha, q)

    @property
    def R_base_sensor(self) -> NDArray[np.float64]:
        """The nominal mounting (the valve frame); the true one is ``R_base_sensor_true``."""
        return self.R_base_valve.copy()


class MujocoWorld(PlantWorld):
    """The MuJoCo world (:class:`MujocoPlant`), registered as the world ``mujoco``."""

    name = "mujoco"

    def __init__(self, config: AlignConfig) -> None:
        super().__init__(MujocoPlant(mujoco_settings(config)))

    def set_grasp(self, closed: bool) -> None:
        self.plant.set_grasp(closed)
