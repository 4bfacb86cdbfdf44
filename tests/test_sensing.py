"""Sensing away from the valve (align_ctrl/sensing.py): the wrist F/T and the joint torques.

* the moment about the grasp centre is the moment about the valve centre in the paper's model
  (``p_G × f = 0`` because ``f = −2 k p_G``), checked on the two springs written out here, and
  not for a contact whose springs differ (so the check can fail);
* :func:`contact_from_wrist` on the MuJoCo world at rest gives the springs' wrench on the
  gripper from the wrist sensor's reading (the gripper's weight removed), and misses it by the
  weight's wrench when the tool load is wrong (so the weight is really removed);
* the closed loop on the MuJoCo world with the wrist sensor and a wrong tool load (5 % mass,
  5 mm centre of mass) ends within 2× of the documented 0.0011° in the 8 directions, no
  alarm; the turn harmonic is what takes out the load error that turns with the gripper;
* the joint torques of the MuJoCo world at rest (MuJoCo's own dynamics) minus
  :class:`JointGravity` (Pinocchio, the published inertials and the tool load the controller
  believes) give the springs' wrench at the tool through Jᵀ, and miss it by the gripper's
  weight when the tool load is left out;
* the closed loop from the joint torques (noise 0.05 N·m, offsets and drift of
  ``[world.joint_torque]``) ends within 2× of the documented 0.0144° after two turns;
* a world without a wrist sensor refuses ``sensing.source = "wrist"`` with the key and the fix.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from align_ctrl.config import AlignConfig, ConfigError
from align_ctrl.configure import robot_kinematics
from align_ctrl.model import gripper_frame
from align_ctrl.sensing import (
    JointGravity,
    ToolLoad,
    contact_from_joint_torques,
    contact_from_wrist,
)

mujoco = pytest.importorskip("mujoco")

from closed_loop_runs import metrics  # noqa: E402
from mujoco_springs import held_still, springs_on_gripper  # noqa: E402

BASE = AlignConfig().overlay({"world.engine": "mujoco"})


def _spring_wrench(n1, n2, theta, alpha, p_G, k=(1e4, 1e4), r_g=0.045, r_v=0.043):
    """Forces on the gripper of two zero-length springs (stiffness k[i]) from finger i to rim
    point i, valve frame: (f, moment about the valve centre, moment about the grasp centre)."""
    R = gripper_frame(n1, n2) @ np.array(
        [[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]]
    )
    f, m_valve, m_grasp = np.zeros(3), np.zeros(3), np.zeros(3)
    for sign, k_i in zip((1.0, -1.0), k, strict=True):
        c_v = sign * r_v * np.array([math.cos(alpha), math.sin(alpha), 0.0])
        c_g = p_G + R @ (sign * r_g * np.array([1.0, 0.0, 0.0]))
        f_i = k_i * (c_v - c_g)
        f += f_i
        m_valve += np.cross(c_v, f_i)
        m_grasp += np.cross(c_g - p_G, f_i)
    return f, m_valve, m_grasp


def test_the_moment_about_the_grasp_is_the_moment_about_the_valve_centre_in_the_model():
    rng = np.random.default_rng(7)
    for _ in range(20):
        n1, n2 = rng.uniform(-0.25, 0.25, 2)
        theta, alpha = rng.uniform(-math.pi, math.pi, 2)
        p_G = rng.uniform(-0.005, 0.005, 3)
        f, m_valve, m_grasp = _spring_wrench(n1, n2, theta, alpha, p_G)
        np.testing.assert_allclose(f, -2.0e4 * p_G, rtol=0, atol=1e-12)  # f = −2 k p_G
        scale = np.linalg.norm(m_valve)
        np.testing.assert_allclose(m_grasp, m_valve, rtol=0, atol=1e-12 * max(scale, 1.0))
    # Springs of different stiffness (not the model): the two moments differ by p_G × f.
    p_G = np.array([0.004, -0.003, 0.002])
    f, m_valve, m_grasp = _spring_wrench(0.05, -0.08, 0.3, 0.25, p_G, k=(1.2e4, 0.8e4))
    assert np.linalg.norm(m_grasp - m_valve) > 1e-3


def _springs_on_gripper_base(plant):
    """(force, moment about the tool origin) of the springs on the gripper, base axes."""
    c_g, _, forces = springs_on_gripper(plant)
    p_tool = plant.data.site_xpos[plant._tool]
    return forces.sum(axis=0), np.cross(c_g - p_tool, forces).sum(axis=0)


@pytest.mark.parametrize("contact_model", ["springs", "pads"])
def test_contact_from_wrist_is_the_springs_wrench_once_the_weight_is_removed(contact_model):
    config = BASE.overlay({"world.mujoco.contact_model": contact_model})
    plant = held_still(config)
    mj = config.world.mujoco
    body = plant.model.body("gripper").id
    R_base_ee = plant.data.xmat[body].reshape(3, 3).copy()
    p_ee_tool = np.array(config.world.tool_offset)
    wrench = np.concatenate(plant.wrist_wrench())
    true_load = ToolLoad(mj.gripper_mass_kg, tuple(mj.gripper_com_m), tuple(mj.gravity_m_s2))
    f, m = contact_from_wrist(wrench, R_base_ee, np.eye(3), p_ee_tool, true_load)
    f_ref, m_ref = _springs_on_gripper_base(plant)
    assert np.linalg.norm(m_ref) > 1.0  # the 5° loop is in it
    np.testing.assert_allclose(f, f_ref, rtol=0, atol=1e-6 * np.linalg.norm(f_ref))
    np.testing.assert_allclose(m, m_ref, rtol=0, atol=1e-6 * np.linalg.norm(m_ref))
    # A tool load 10 % heavier than the gripper misses by that 10 % of its weight (~0.9 N).
    heavy = ToolLoad(1.1 * mj.gripper_mass_kg, true_load.com_ee_m, true_load.gravity_base_m_s2)
    f_heavy, _ = contact_from_wrist(wrench, R_base_ee, np.eye(3), p_ee_tool, heavy)
    np.testing.assert_allclose(
        f_heavy - f, -0.1 * mj.gripper_mass_kg * np.asarray(mj.gravity_m_s2), atol=1e-9
    )


def test_joint_torques_minus_gravity_are_the_springs_wrench_through_the_jacobian():
    plant = held_still(BASE)
    kin, s = robot_kinematics(BASE), BASE.sensing
    q = plant.joint_state().q
    _, J = kin.tool_pose_and_jacobian(q)
    tau = plant.joint_torques_true()  # the world's readings without noise, offset, drift
    f_ref, m_ref = _springs_on_gripper_base(plant)
    load = ToolLoad(s.tool_mass_kg, tuple(s.tool_com_m), tuple(s.gravity_m_s2))
    f, m = contact_from_joint_torques(tau, JointGravity(kin, load).torques(q), J)
    # Measured: 1.3e-5 N and 4e-6 N·m off (4.6 N, 2.5 N·m).
    np.testing.assert_allclose(f, f_ref, rtol=0, atol=1e-4 * np.linalg.norm(f_ref))
    np.testing.assert_allclose(m, m_ref, rtol=0, atol=1e-4 * np.linalg.norm(m_ref))
    no_tool = ToolLoad(1e-9, load.com_ee_m, load.gravity_base_m_s2)
    f_bare, _ = contact_from_joint_torques(tau, JointGravity(kin, no_tool).torques(q), J)
    weight = s.tool_mass_kg * np.asarray(s.gravity_m_s2)
    np.testing.assert_allclose(f_bare - f, weight, atol=1e-3 * np.linalg.norm(weight))


def test_a_world_without_a_wrist_sensor_refuses_wrist_sensing():
    from sim.closed_loop import prepare_closed_loop

    with pytest.raises(ConfigError, match=r"sensing\.source = 'wrist'.*Fix: world\.engine"):
        prepare_closed_loop(AlignConfig().overlay({"sensing.source": "wrist"}))


# -- the closed loop from the wrist and the joints ------------------------------------------

# The tool load the controller believes, wrong by 5 % in mass and 5 mm in its centre of mass
# along one axis (of the default [sensing] tool load); index 1 is the error of
# ``align-ctrl bench sensing`` (+5 %, +5 mm along x).
LOAD_ERRORS = [
    (0.95, (0.0, 0.005, 0.060)),
    (1.05, (0.005, 0.0, 0.055)),
    (1.05, (-0.005, 0.0, 0.050)),
    (0.95, (0.0, -0.005, 0.055)),
]


def wrist_config(direction_deg: float, **keys) -> AlignConfig:
    """The README scenario on the MuJoCo world, sensed at the wrist, the tool load believed
    with error ``LOAD_ERRORS[direction // 45 % 4]`` (each error in two opposite-ish
    directions; the bench's error at 45° and 225°), and ``keys`` changed."""
    mass_factor, com = LOAD_ERRORS[int(direction_deg) // 45 % len(LOAD_ERRORS)]
    return BASE.overlay(
        {
            "sensing.source": "wrist",
            "sensing.tool_mass_kg": mass_factor * BASE.world.mujoco.gripper_mass_kg,
            "sensing.tool_com_m": list(com),
            "world.misalignment_direction_deg": direction_deg,
            **keys,
        }
    )


def joints_config(direction_deg: float) -> AlignConfig:
    """The README scenario on the MuJoCo world, sensed by the seven joint torques with the
    world's default noise (0.05 N·m), offsets (±0.5 N·m) and drift, two turns."""
    return BASE.overlay(
        {
            "sensing.source": "joints",
            "runner.turns": 2.0,
            "world.misalignment_direction_deg": direction_deg,
        }
    )


# 0°'s samples go through the real Net F/T UDP driver and its emulator (the same adapter on top).
WRIST_TRANSPORTS = {0: "netft-udp"}


@pytest.mark.parametrize("direction_deg", range(0, 360, 45))
def test_wrist_sensing_aligns_within_twice_the_documented_figure_in_8_directions(
    direction_deg,
):
    """README scenario on the MuJoCo world (gravity on, the gripper hanging on the wrist
    sensor), the controller's tool load 5 % / 5 mm wrong: the final tilt within 2× of the
    documented 0.0011° (docs/sensing.md), converged within 5 s, the lateral force within
    0.05 N of the mass error's weight (the lateral law zeroes the force it believes)."""
    config = wrist_config(direction_deg)
    mass_factor = config.sensing.tool_mass_kg / BASE.world.mujoco.gripper_mass_kg
    m, run = metrics(config, transport=WRIST_TRANSPORTS.get(direction_deg))
    assert run.stop_reason is None, run.stop_reason
    assert not any("alarm" in event for event in run.events), run.events
    assert m["misalignment_initial_deg"] > 3.5
    assert m["misalignment_final_deg"] < 0.0022
    assert m["convergence_time_s"] is not None
    assert m["convergence_time_s"] < 5.0
    assert m["turns"] > 0.99
    weight_error = abs(mass_factor - 1.0) * BASE.world.mujoco.gripper_mass_kg * 9.81
    assert m["lateral_force_final_N"] < weight_error + 0.05


def test_joint_torque_sensing_aligns_within_twice_the_documented_figure_in_two_turns():
    """The joint-torque scenario (:func:`joints_config`) at 0°, the worst of ``bench
    sensing``'s 8 directions: within 2× of the documented 0.0144° after two turns; the
    lateral force ends at ~4 N, the offsets' force at the tool, which the lateral law takes
    for the contact's."""
    m, run = metrics(joints_config(0.0))
    assert run.stop_reason is None, run.stop_reason
    assert not any("alarm" in event for event in run.events), run.events
    assert m["turns"] > 1.99
    assert m["misalignment_final_deg"] < 0.029
    assert m["convergence_time_s"] is not None
    assert m["convergence_time_s"] < 8.0


def test_the_turn_harmonic_takes_out_what_turns_with_the_gripper():
    """A centre of mass believed 5 mm off leaves a moment that turns with the gripper (the first
    harmonic of θ). Fitted as a nuisance (the default ``auto`` fits it for a wrist sensor) it no
    longer leaks into the loop's estimate: at 225° with the bench's load error, the final tilt
    is within 2× of the 0.00047° docs/sensing.md gives and a fifth of what it is without the
    fit (0.0053°)."""
    from align_ctrl.configure import loop_estimator_settings

    with_fit = wrist_config(225.0)
    assert loop_estimator_settings(with_fit).turn_harmonic
    finals = {}
    for name, config in (
        ("on", with_fit),
        ("off", wrist_config(225.0, **{"estimator.turn_harmonic": "off"})),
    ):
        m, run = metrics(config)
        assert run.stop_reason is None, run.stop_reason
        finals[name] = m["misalignment_final_deg"]
    assert finals["on"] < 0.001
    assert finals["off"] > 5.0 * finals["on"]
