"""The spring-model plant: its equilibrium, its limits and its sensor, checked by physics."""

import math

import numpy as np
import pytest

from align_ctrl.kinematics import KinematicCalibration
from align_ctrl.model import ValveContact
from align_ctrl.signals import JointCommand
from hw.interfaces import create_arm, create_wrench_sensor
from sim.plant import PlantSettings, SensorSettings, SpringPlant

QUIET = SensorSettings(
    force_noise_N=0.0, torque_noise_Nm=0.0, force_resolution_N=1e-12, torque_resolution_Nm=1e-12
)


def turn(plant, seconds, rate=2 * math.pi / 10):
    """Turn joint 7 at `rate` rad/s (open loop) for `seconds`."""
    for _ in range(round(seconds / plant.settings.dt)):
        q = plant.q_cmd.copy()
        q[6] += rate * plant.settings.dt
        plant.command(q)
        plant.tick()


def test_rigid_arm_reproduces_the_contact_model_with_a_free_valve():
    """With very stiff joints the arm cannot comply: the sensor reads the paper's wrench for the
    configured n and p_G, at the valve-free equilibrium α*(θ) (docs/model.md §2)."""
    n = (0.03, -0.05)
    offset = (0.004, -0.002, 0.003)
    # Nominal kinematics: the tool centre sits on joint 7's axis (Table II's δl would move it).
    plant = SpringPlant(
        PlantSettings(
            misalignment=n,
            offset_m=offset,
            sensor=QUIET,
            joint_stiffness_Nm_per_rad=1e9,
            newton_iterations=3,
            true_calibration=KinematicCalibration(),
        )
    )
    model = ValveContact(offset=offset)
    for _ in range(4):
        turn(plant, 0.7)
        truth = plant.truth()
        theta = -(truth.q[6] - plant.settings.q_start[6])  # tool z is −(joint 7 axis)
        np.testing.assert_allclose(truth.n, n, atol=1e-7)
        alpha = float(model.alpha_star(theta, *n))
        assert truth.alpha_rad == pytest.approx(alpha, abs=1e-6)
        force, tau = model.wrench_at(alpha, theta, *n)
        # 2e-5 N·m of 1.7 N·m: what three Newton steps per tick leave while turning
        np.testing.assert_allclose(truth.tau_valve_Nm, tau, atol=2e-5)
        np.testing.assert_allclose(truth.force_valve_N, force, atol=5e-3)  # of 100 N


def test_compliant_arm_gives_way_to_the_contact():
    """Low-compliance joints (0.5 N·m/deg) absorb most of a 5 mm offset and part of the tilt."""
    plant = SpringPlant(PlantSettings(sensor=QUIET))
    truth = plant.truth()
    assert np.hypot(*truth.offset_m[:2]) < 1e-3  # the grasp centre moved to the valve
    assert math.degrees(truth.tilt_rad) < 5.0
    assert math.degrees(truth.tilt_rad) > 1.0
    # Joint torques balance the contact: K_j (q_cmd − q) is what the joint sensors report.
    state = plant.joint_state()
    np.testing.assert_allclose(
        state.tau, plant.settings.joint_stiffness_Nm_per_rad * (plant.q_cmd - state.q), rtol=1e-12
    )


def test_one_newton_iteration_tracks_the_converged_equilibrium():
    fast = SpringPlant(PlantSettings(sensor=QUIET, newton_iterations=1))
    exact = SpringPlant(PlantSettings(sensor=QUIET, newton_iterations=6))
    turn(fast, 3.0)
    turn(exact, 3.0)
    a, b = fast.truth(), exact.truth()
    np.testing.assert_allclose(a.tau_valve_Nm[:2], b.tau_valve_Nm[:2], atol=2e-4)
    assert abs(a.tau_valve_Nm[2] - b.tau_valve_Nm[2]) < 3e-3  # a small lag about the axis
    np.testing.assert_allclose(a.q, b.q, atol=1e-5)


def test_bearing_friction_shows_as_axial_torque_while_turning():
    plant = SpringPlant(PlantSettings(sensor=QUIET, coulomb_Nm=0.05, newton_iterations=4))
    turn(plant, 1.0)
    assert abs(plant.truth().tau_valve_Nm[2]) == pytest.approx(0.05, rel=0.05)


def test_sensor_model_bias_gain_quantisation_and_latency():
    settings = SensorSettings(
        force_noise_N=0.0,
        torque_noise_Nm=0.0,
        bias=(0.1, 0, 0, 0.05, 0, 0),
        gain=(1.02, 1, 1, 0.98, 1, 1),
        latency_s=0.002,
    )
    plant = SpringPlant(PlantSettings(sensor=settings))
    sensor = create_wrench_sensor("sim", plant=plant)
    sensor.start()
    history = []
    for _ in range(10):
        turn(plant, 0.001)
        history.append(np.concatenate([plant.truth().force_valve_N, plant.truth().tau_valve_Nm]))
        reading = sensor.read()
    truth_then = history[-3]  # two ticks of latency
    expected = truth_then * np.array(settings.gain) + np.array(settings.bias)
    np.testing.assert_allclose(reading.wrench_sensor[3:], expected[3:], atol=1 / 8000)
    np.testing.assert_allclose(reading.wrench_sensor[:3], expected[:3], atol=1 / 200)
    counts = reading.wrench_sensor[3:] / (1 / 8000)
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert reading.t == pytest.approx(plant.t - 0.002)
    assert sensor.read() is None  # nothing new until the next tick


def test_drivers_by_name_and_servoing_gate():
    plant = SpringPlant()
    arm = create_arm("sim", plant=plant)
    q0 = plant.q_cmd.copy()
    arm.write(JointCommand(t=0.0, q=q0 + 0.01, dq=np.zeros(7)))
    np.testing.assert_array_equal(plant.q_cmd, q0)  # not servoing: ignored
    arm.start_servoing()
    arm.write(JointCommand(t=0.0, q=q0 + 0.01, dq=np.zeros(7)))
    np.testing.assert_allclose(plant.q_cmd, q0 + 0.01)
    with pytest.raises(ValueError, match="unknown arm driver 'kortexx'"):
        create_arm("kortexx")
