"""The MuJoCo world: the same Gen3, grasp and valve as rigid bodies with gravity and dynamics.

A world the estimator did not write. :class:`sim.plant.SpringPlant` is the estimator's own
quasi-static two-spring model; here MuJoCo's engine integrates the equations of motion of

* **the arm**: the Gen3 chain of :mod:`align_ctrl.gen3` with the *true* calibration
  (nominal + ``[world.calibration]``, the paper's Table II: each origin offset δl in the
  body's position, each joint offset δq folded into the body's orientation, so a joint's
  ``qpos`` is the robot's reading), Kinova's published link masses, centres of mass and
  inertias (ros2_kortex ``gen3_macro.xacro``, in ../shared/reference/kinova_gen3.md), and a
  Robotiq 2F-85 as one rigid body (``[world.mujoco] gripper_mass_kg``, ``gripper_com_m``);
* **the joint servos** as the Gen3 runs them in low-level servoing: a position servo per
  joint of stiffness ``world.joint_stiffness_Nm_per_deg`` (the paper's low-compliance mode,
  the spring plant's K_j) and damping ``joint_damping_Nms_per_rad``, which holds the arm's
  and the gripper's weight (the servo's integral action, modelled as MuJoCo's actuator
  gravity compensation: the joint torque sensors see it, the posture does not sag);
* **the valve** on its bearing: a hinge with inertia, viscous friction (``damping``) and
  Coulomb friction (``frictionloss``, MuJoCo's dry-friction constraint: it holds the valve
  until the torque exceeds it, so breakaway equals the Coulomb level), at the pose that gives
  the configured misalignment and offset at the start (as the spring plant places it);
* **the contact**: ``springs`` — the paper's two springs as zero-rest-length spatial tendons
  between finger and rim sites (stiffness k, a little damping); ``pads`` — each finger a
  square grid of springs over the pad's width and depth, each k/N², paired with points on the
  handle: the same total stiffness, but the pads also resist rotation, so the torque loop is
  no longer the paper's.

Sensors are declared on sites where they are on the set-up: the F/T under the valve (the
valve mount's site; MuJoCo reports the force the mount exerts on the valve, which in static
equilibrium is the paper's sign, f = Σ k (c_V − c_G); the valve's weight is tared), an F/T
between the bracelet and the gripper (``wrist_ft``) and the seven joint torques (the
actuator torque including the gravity it holds, what Kortex's ``ActuatorFeedback.torque``
reports). The valve sensor's samples go through the same :class:`sim.plant.SensorModel` as
the spring plant's (noise, bias, gain, counts, range, latency).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.config import AlignConfig
from align_ctrl.gen3 import JOINTS
from align_ctrl.signals import JointState, WrenchReading
from sim.mjcf import MujocoSettings
from sim.plant import JointTorqueModel, PlantTruth, SensorModel, truth_at
from sim.world import PlantWorld, mujoco_settings

__all__ = ["MujocoPlant", "MujocoWorld"]


class MujocoPlant:
    """The MuJoCo model of :class:`sim.mjcf.MujocoSettings` stepped one control period per
    :meth:`tick`, with the spring plant's driver-facing surface (:class:`sim.world.PlantWorld`).
    """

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
        # Tare the valve sensor: the weight of the turning part (its centre of mass is on the
        # axis at the sensor's origin, so it adds a force only), in valve axes.
        g = np.asarray(s.gravity_m_s2)
        self._tare_force = self.R_base_valve.T @ (model.body_subtreemass[self._valve_body] * g)
        # The arm settles in the grasp under the start command, then the clock starts.
        for _ in range(s.settle_steps):
            mujoco.mj_step(model, data)
        self._t0 = data.time
        self.t = 0.0
        self._rng = np.random.default_rng(s.seed)
        self.sensor_model = SensorModel(s.sensor, self.dt, self._rng)
        self.R_base_sensor_true = self.R_base_valve @ self.sensor_model.R_valve_sensor
        self._sequence = 0
        rng = np.random.default_rng([s.seed, 2])
        self.joint_torque_model = JointTorqueModel(s.joint_torque, self.dt, rng)
        self.wrist_sensor_model: SensorModel | None = None  # started by start_wrist_sensor()
        self._emit()

    def _find_model_parts(self) -> None:
        """The indices of the joints, sites, sensors and springs in the compiled model, and
        the springs' constants (read once: contact_wrench's floats)."""
        model = self.model
        self._arm_qpos = np.array([model.jnt_qposadr[model.joint(s.name).id] for s in JOINTS])
        self._arm_dof = np.array([model.jnt_dofadr[model.joint(s.name).id] for s in JOINTS])
        self._valve_qpos = model.jnt_qposadr[model.joint("valve_hinge").id]
        self._tool = model.site("tool").id
        self._valve_body = model.body("valve_mount").id
        adr = {name: model.sensor(name).adr[0] for name in ("valve_force", "valve_torque")}
        self._valve_force, self._valve_torque = adr["valve_force"], adr["valve_torque"]
        self._wrist = model.sensor("wrist_force").adr[0], model.sensor("wrist_torque").adr[0]
        self._joint_tau = np.array([model.sensor(f"tau_{s.name}").adr[0] for s in JOINTS])
        pads = model.ntendon // 2  # every tendon is a contact spring, half on each finger
        names = [f"{side}{j}" for side in ("p", "m") for j in range(pads)]
        self._finger_sites = np.array([model.site(f"finger_{n}").id for n in names])
        self._rim_sites = np.array([model.site(f"rim_{n}").id for n in names])
        self._tendons = np.array([model.tendon(f"spring_{n}").id for n in names])
        self._spring_sites = np.concatenate([self._rim_sites, self._finger_sites])
        self._tendon_stiffness = model.tendon_stiffness[self._tendons].copy()
        self._tendon_damping = model.tendon_damping[self._tendons].copy()
        self._tendon_stiffness_closed = self._tendon_stiffness.copy()  # set_grasp's "closed"
        self._tendon_damping_closed = self._tendon_damping.copy()

    def _damp_servos(self) -> None:
        """Each servo's velocity gain c_i = 2 ζ √(K_j M_ii), M the arm's joint-space inertia
        at the start posture (a servo tuned on its own joint: no slow ringing of the compliant
        arm that the controller would have to fight)."""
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
        """The servo law τ = K_j (q_cmd − q) + c (dq_cmd − dq) as MuJoCo's affine actuator:
        ctrl = K_j q_cmd + c dq_cmd, bias = −K_j q − c dq. A servo damps the velocity *error*
        (a damper on the absolute velocity would drag every moving joint behind its
        reference by c·dq/K_j: 0.3 s of lag on the big joints)."""
        self.data.ctrl[:] = self._kj * self.q_cmd + self.servo_damping_Nms * self.dq_cmd

    # -- physics -----------------------------------------------------------------------------

    def tick(self) -> None:
        """Advance one control period under the latest command, then sample."""
        mj, model, data = self._mj, self.model, self.data
        self._set_servo_inputs()
        for _ in range(self.settings.substeps):
            mj.mj_step(model, data)
        self.t = data.time - self._t0
        self._sequence += 1
        self._emit()

    def set_grasp(self, closed: bool) -> None:
        """Close the grasp (the springs as built) or open it (every spring's stiffness and
        damping zero: the gripper opened and backed off the rim, nothing touches the tool),
        e.g. for commissioning's free poses. Reopening at the joints it was closed at gives the
        same grasp back."""
        model, tendons = self.model, self._tendons
        model.tendon_stiffness[tendons] = self._tendon_stiffness_closed * closed
        model.tendon_damping[tendons] = self._tendon_damping_closed * closed
        self._tendon_stiffness = model.tendon_stiffness[tendons].copy()
        self._tendon_damping = model.tendon_damping[tendons].copy()

    def valve_wrench(self) -> tuple[NDArray, NDArray]:
        """The F/T under the valve, tared (valve frame; N, N·m about the valve centre; the
        paper's sign): MuJoCo's force of the mount on the valve plus the valve's weight."""
        s = self.data.sensordata
        i, j = self._valve_force, self._valve_torque
        return s[i : i + 3] + self._tare_force, s[j : j + 3].copy()

    def wrist_wrench(self) -> tuple[NDArray, NDArray]:
        """The F/T between bracelet and gripper, untared (gripper frame = end_effector_link;
        N, N·m about its origin): the force the bracelet exerts on the gripper (the contact
        and the gripper's weight)."""
        s = self.data.sensordata
        i, j = self._wrist
        return s[i : i + 3].copy(), s[j : j + 3].copy()

    def _emit(self) -> None:
        self.sensor_model.emit(self.t, *self.valve_wrench())
        self.joint_torque_model.emit(self.t, self.data.sensordata[self._joint_tau])
        if self.wrist_sensor_model is not None:
            self.wrist_sensor_model.emit(self.t, *self.wrist_wrench())

    def start_wrist_sensor(self) -> None:
        """Sample the wrist F/T of ``[world.wrist_sensor]`` from now on (its own noise stream,
        seeded from ``world.seed``; a world nobody reads it in does not pay for it)."""
        if self.wrist_sensor_model is None:
            rng = np.random.default_rng([self.settings.seed, 1])
            self.wrist_sensor_model = SensorModel(self.settings.wrist_sensor, self.dt, rng)
            self.wrist_sensor_model.emit(self.t, *self.wrist_wrench())

    def wrist_sample(self) -> WrenchReading:
        """The wrist sensor's oldest kept sample (:meth:`start_wrist_sensor` first)."""
        if self.wrist_sensor_model is None:
            raise RuntimeError("the wrist F/T is not started: call start_wrist_sensor()")
        return self.wrist_sensor_model.sample(self._sequence)

    # -- what the drivers see ----------------------------------------------------------------

    def joint_state(self) -> JointState:
        """What the arm reports: positions, velocities and the joint torque sensors' readings
        (``[world.joint_torque]``: gain, offset, drift, noise, latency on the actuator torque)."""
        d = self.data
        return JointState(
            t=self.t,
            q=d.qpos[self._arm_qpos].copy(),
            dq=d.qvel[self._arm_dof].copy(),
            tau=self.joint_torque_model.sample(),
        )

    def joint_torques_true(self) -> NDArray:
        """The actuator torques themselves (N·m; the servo's, the gravity it holds included)."""
        return self.data.sensordata[self._joint_tau].copy()

    def wrench_sample(self) -> WrenchReading:
        return self.sensor_model.sample(self._sequence)

    def command(self, q_ref: ArrayLike, dq_ref: ArrayLike | None = None) -> None:
        """The servos' references: positions (rad) and velocities (rad/s; none: 0)."""
        q_ref = np.asarray(q_ref, dtype=float)
        if q_ref.shape != (7,) or not math.isfinite(float(q_ref @ q_ref)):
            raise ValueError("the joint reference must be 7 finite positions (rad)")
        dq = np.zeros(7) if dq_ref is None else np.asarray(dq_ref, dtype=float)
        if dq.shape != (7,) or not math.isfinite(float(dq @ dq)):
            raise ValueError("the joint velocity reference must be 7 finite values (rad/s)")
        self.q_cmd, self.dq_cmd = q_ref, dq

    # -- truth (evaluation only) -------------------------------------------------------------

    def contact_wrench(self) -> tuple[NDArray, NDArray]:
        """The springs' wrench on the gripper (paper sign: f = Σ forces on the gripper), moments
        of those forces at the rim points about the valve centre; valve frame; N, N·m.

        In Python floats over the springs (np.cross, np.linalg.norm and the column operations
        on the springs × 3 arrays cost 35-50 µs of array handling here, more than the physics
        step; this runs on every recorded tick)."""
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
        R_tool = d.site_xmat[tool].reshape(3, 3)
        return truth_at(
            self.t,
            self.R_base_valve,
            self.p_base_valve,
            R_tool,
            d.site_xpos[tool],
            self.contact_wrench(),
            float(d.qpos[self._valve_qpos]),
            d.qpos[self._arm_qpos],
        )

    def tool_pose(self) -> tuple[NDArray, NDArray]:
        """``(R_base_tool, p_base_tool)`` of the true tool site now."""
        d = self.data
        return d.site_xmat[self._tool].reshape(3, 3).copy(), d.site_xpos[self._tool].copy()

    @property
    def R_base_sensor(self) -> NDArray[np.float64]:
        """The sensor's nominal orientation in the base frame: the valve frame (what a
        controller is told; the true mounting is ``R_base_sensor_true``)."""
        return self.R_base_valve.copy()


class MujocoWorld(PlantWorld):
    """The MuJoCo world (:class:`MujocoPlant`), registered as the world ``mujoco``."""

    name = "mujoco"

    def __init__(self, config: AlignConfig) -> None:
        super().__init__(MujocoPlant(mujoco_settings(config)))

    def set_grasp(self, closed: bool) -> None:
        """Open or close the gripper on the valve (:meth:`MujocoPlant.set_grasp`)."""
        self.plant.set_grasp(closed)
