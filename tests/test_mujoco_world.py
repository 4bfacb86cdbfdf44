"""The MuJoCo world (sim/mujoco_world.py) against the project's own descriptions.

* its arm is the true kinematics (Pinocchio's nominal + Table II model), to machine precision;
* with the two-spring contact and no friction, its static equilibrium is the paper's model
  (:class:`align_ctrl.model.ValveContact`) to machine precision (docs/mujoco.md): the valve
  angle the free valve settles at for a gripper held at angle θ is α*(θ) within 1e-12 relative
  to α − θ, and the tared F/T under the valve reads the model's wrench within 1e-14 relative,
  on random (n1, n2, θ, offset) over the full circle; gravity on (the valve's weight is tared,
  which this checks as well);
* a plausibly wrong contact fails it: the pad contact (springs spread over each pad) is off
  the paper's torque by far more than the tolerance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from mujoco_springs import held_still, springs_on_gripper  # noqa: E402

from align_ctrl.config import AlignConfig  # noqa: E402
from align_ctrl.configure import valve_contact, world_kinematics  # noqa: E402
from align_ctrl.kinematics import Gen3Kinematics  # noqa: E402
from align_ctrl.model import gripper_frame  # noqa: E402
from sim.mjcf import build_contact_mjcf  # noqa: E402
from sim.mujoco_world import MujocoPlant  # noqa: E402
from sim.world import mujoco_settings  # noqa: E402

BASE = AlignConfig().overlay(
    {"world.engine": "mujoco", "world.valve.viscous_Nms": 0.05, "world.valve.coulomb_Nm": 0.0}
)


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _settled_grasp(config: AlignConfig, n1, n2, theta, offset, seconds=3.0):
    """The valve's angle and the tared valve wrench after the free valve settles with the
    gripper (mocap) held at tilt (n1, n2), turn angle θ and centre ``offset`` (valve frame)."""
    model = mujoco.MjModel.from_xml_string(build_contact_mjcf(config))
    data = mujoco.MjData(model)
    R = gripper_frame(n1, n2) @ _rz(theta)  # tool axes in the valve frame
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.ravel())
    data.mocap_pos[0], data.mocap_quat[0] = offset, quat
    hinge = model.jnt_qposadr[model.joint("valve_hinge").id]
    data.qpos[hinge] = theta  # start near the equilibrium
    for _ in range(round(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    body = model.body("valve_mount").id
    tare = model.body_subtreemass[body] * np.asarray(config.world.mujoco.gravity_m_s2)
    f = data.sensor("valve_force").data + tare  # valve frame = world here
    tau = data.sensor("valve_torque").data.copy()
    return float(data.qpos[hinge]), f, tau


def _cases(n: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        tilt = math.radians(rng.uniform(1.0, 15.0))
        beta = rng.uniform(0.0, 2.0 * math.pi)
        n1, n2 = math.tan(tilt) * math.cos(beta), math.tan(tilt) * math.sin(beta)
        if abs(n1 * n2) < 1e-4:  # n1·n2 ≠ 0: both components present
            n2 += 0.01
        theta = rng.uniform(-math.pi, math.pi)  # the full circle
        offset = rng.uniform(-0.005, 0.005, 3)
        yield n1, n2, theta, offset


@pytest.mark.parametrize("timestep_s", [0.001, 0.0005])  # the default step, and half of it
@pytest.mark.parametrize("case", list(range(20)))
def test_two_spring_equilibrium_is_the_papers_model(case, timestep_s):
    n1, n2, theta, offset = list(_cases(20))[case]
    config = BASE.overlay({"world.offset": offset.tolist(), "world.mujoco.timestep_s": timestep_s})
    alpha, f, tau = _settled_grasp(config, n1, n2, theta, offset)
    contact = valve_contact(config.world.contact, tuple(offset))
    alpha_model = float(contact.alpha_star(theta, n1, n2))
    f_model, tau_model = contact.wrench_at(alpha_model, theta, n1, n2)
    alpha_error = abs(math.remainder(alpha - alpha_model, 2 * math.pi))
    assert alpha_error < 1e-12 * max(abs(alpha_model - theta), 1e-3)
    wrench, wrench_model = np.concatenate([f, tau]), np.concatenate([f_model, tau_model])
    scale = np.array([1.0] * 3 + [1.0 / contact.r_valve] * 3)  # torques as forces at the rim
    error = np.linalg.norm((wrench - wrench_model) * scale)
    assert error <= 1e-14 * np.linalg.norm(wrench_model * scale)


def test_pad_contact_is_not_the_papers_torque_loop():
    """The pad contact (3 × 3 springs per pad, same total k) must differ from the model by far
    more than the equilibrium tolerance: else it would be no test of the estimator."""
    n1, n2, theta, offset = 0.08, -0.05, 0.7, np.zeros(3)
    config = BASE.overlay({"world.mujoco.contact_model": "pads", "world.offset": [0.0] * 3})
    _, _, tau = _settled_grasp(config, n1, n2, theta, offset)
    contact = valve_contact(config.world.contact, (0.0, 0.0, 0.0))
    _, tau_model = contact.wrench_at(contact.alpha_star(theta, n1, n2), theta, n1, n2)
    assert np.linalg.norm(tau[:2] - tau_model[:2]) > 0.01 * np.linalg.norm(tau_model[:2])


def test_the_arm_is_the_true_kinematics():
    """The MuJoCo arm's tool site equals Pinocchio's tool frame on the true calibration
    (nominal + the world's δq/δl) at random joint positions."""
    plant = MujocoPlant(mujoco_settings(BASE.overlay({"world.mujoco.settle_s": 0.0})))
    w = BASE.world
    robot = world_kinematics(w)
    data = mujoco.MjData(plant.model)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-2.0, 2.0, 7)
        data.qpos[plant._arm_qpos] = q
        mujoco.mj_kinematics(plant.model, data)
        pose = robot.tool_pose(q)
        site = plant.model.site("tool").id
        np.testing.assert_allclose(data.site_xpos[site], pose.translation, atol=1e-12)
        np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3), pose.rotation, atol=1e-12)


# The closed loop on the MuJoCo world with the default configuration (docs/mujoco.md): the
# README states ≤ 0.00055° and ≤ 0.013 N over 8 directions and both contacts, converged (0.1°)
# by 3.94 s; three of those runs are held within 2× of it. Without the lateral law's rotation
# term (docs/controller.md, "The shift's rotation") this world oscillated and ended 0.3–0.7° off.
MUJOCO_LOOP = BASE.overlay({"world.valve.viscous_Nms": 0.0})


@pytest.mark.parametrize(
    ("contact_model", "direction_deg"), [("springs", 0.0), ("springs", 90.0), ("pads", 135.0)]
)
def test_closed_loop_on_the_mujoco_world_converges(contact_model, direction_deg):
    from align_ctrl.metrics import closed_loop_metrics
    from sim.closed_loop import run_closed_loop, to_record

    config = MUJOCO_LOOP.overlay(
        {
            "world.mujoco.contact_model": contact_model,
            "world.misalignment_direction_deg": direction_deg,
        }
    )
    run = run_closed_loop(config, record_every=10)
    robot = Gen3Kinematics()  # the joint limits of the record
    m = closed_loop_metrics(to_record(run, robot.lower_limits, robot.upper_limits), "estimator")
    assert run.stop_reason is None, run.stop_reason
    assert not any("alarm" in event for event in run.events), run.events
    assert m["joint_limit_violations"] == 0
    assert m["misalignment_initial_deg"] > 3.5
    assert m["misalignment_final_deg"] < 0.001
    assert m["lateral_force_final_N"] < 0.026
    assert m["convergence_time_s"] is not None
    assert m["convergence_time_s"] < 4.5


# -- the robot's own sensors (recorded on /sensing for sensing away from the valve) ----------


@pytest.mark.parametrize("contact_model", ["springs", "pads"])
def test_true_contact_wrench_is_the_springs_and_what_the_valve_sensor_reads(contact_model):
    """The truth's contact wrench (``contact_wrench``, Python floats for speed) against array
    arithmetic on the same springs (valve frame, moments about the valve centre), and, at rest,
    against the tared F/T under the valve: the hinge passes τ_z to the valve alone, so only
    f and τ_xy must agree there."""
    overlay = {"world.mujoco.contact_model": contact_model, "world.mujoco.settle_s": 1.5}
    plant = MujocoPlant(mujoco_settings(BASE.overlay(overlay)))
    _, c_v, f = springs_on_gripper(plant)
    R = plant.R_base_valve
    force_ref = R.T @ f.sum(axis=0)
    tau_ref = R.T @ np.cross(c_v - plant.p_base_valve, f).sum(axis=0)
    force, tau = plant.contact_wrench()
    np.testing.assert_allclose(force, force_ref, rtol=0, atol=1e-12 * np.linalg.norm(force_ref))
    np.testing.assert_allclose(tau, tau_ref, rtol=0, atol=1e-12 * np.linalg.norm(tau_ref))
    f_sensor, tau_sensor = plant.valve_wrench()
    np.testing.assert_allclose(force, f_sensor, rtol=0, atol=1e-6 * np.linalg.norm(force))
    np.testing.assert_allclose(tau[:2], tau_sensor[:2], rtol=0, atol=1e-6 * np.linalg.norm(tau))
    assert np.linalg.norm(tau[:2]) > 1.0  # the 5° loop torque is in it


def test_wrist_sensor_reads_the_contact_and_the_tools_weight():
    """Static equilibrium of the gripper: the force the bracelet exerts on it (the wrist F/T,
    gripper frame, moments about the flange) balances the springs and its weight:
    F = −Σ f_i − m g, τ = −Σ (c_i − p) × f_i − (c_m − p) × m g."""
    plant = held_still(BASE)
    d, m = plant.data, plant.model
    body = m.body("gripper").id
    R, p = d.xmat[body].reshape(3, 3), d.xpos[body]
    c_g, _, f = springs_on_gripper(plant)
    weight = m.body_mass[body] * np.asarray(BASE.world.mujoco.gravity_m_s2)
    com = d.xipos[body]
    force = -f.sum(axis=0) - weight
    torque = -np.cross(c_g - p, f).sum(axis=0) - np.cross(com - p, weight)
    f_meas, tau_meas = plant.wrist_wrench()
    np.testing.assert_allclose(R @ f_meas, force, atol=1e-6 * np.linalg.norm(force))
    np.testing.assert_allclose(R @ tau_meas, torque, atol=1e-6 * np.linalg.norm(torque))
    assert np.linalg.norm(weight) > 9.0  # the 0.925 kg gripper is in it (not tared)


def test_joint_torques_are_gravity_plus_the_contact_through_the_jacobian():
    """The seven joint torques the arm reports (actuator torque including the gravity the servo
    holds) against an independent model: Pinocchio's generalized gravity of Kinova's published
    inertials plus the gripper, minus Jᵀ of the springs' wrench on the gripper (at the tool
    origin), on the true kinematics."""
    import pinocchio as pin

    from align_ctrl.gen3 import GEN3_INERTIALS

    plant = held_still(BASE)
    w = BASE.world
    robot = world_kinematics(w)
    model = robot.model.copy()
    # GEN3_INERTIALS after base_link: the child link of joint_1 … joint_7.
    for j, link in enumerate(tuple(GEN3_INERTIALS)[1:], start=1):
        mass, com, (ixx, iyy, izz, ixy, ixz, iyz) = GEN3_INERTIALS[link]
        inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        model.inertias[j] = pin.Inertia(mass, np.array(com), inertia)
    ee = model.frames[model.getFrameId("end_effector_link")].placement  # in joint 7's frame
    m_g = w.mujoco
    gripper = pin.Inertia(
        m_g.gripper_mass_kg, np.array(m_g.gripper_com_m), np.diag(m_g.gripper_inertia_kgm2)
    )
    model.inertias[7] = model.inertias[7] + ee.act(gripper)
    model.gravity.linear = np.asarray(m_g.gravity_m_s2)
    data = model.createData()
    q = plant.joint_state().q
    q_model = q + np.asarray(robot.calibration.dq)
    gravity = pin.computeGeneralizedGravity(model, data, q_model)
    pin.computeJointJacobians(model, data, q_model)
    tool = model.getFrameId("tool_frame")
    pin.updateFramePlacement(model, data, tool)
    J = pin.getFrameJacobian(model, data, tool, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    c_g, _, f = springs_on_gripper(plant)
    p_tool = data.oMf[tool].translation
    wrench = np.concatenate([f.sum(axis=0), np.cross(c_g - p_tool, f).sum(axis=0)])
    expected = gravity - J.T @ wrench
    measured = plant.joint_torques_true()
    np.testing.assert_allclose(measured, expected, atol=2e-4 * np.abs(expected).max())
    assert np.abs(gravity).max() > 5.0  # gravity is really in it
