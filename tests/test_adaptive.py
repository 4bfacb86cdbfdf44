"""The adaptive axis-estimation peer (Karayiannidis et al., T-RO 2016; align_ctrl/adaptive.py).

The paper's one checkable claim, checked independently of the controller: where the motion is
constrained to rotate about the true axis z (ω = ω_d z), the adaptive law
``dẑ/dt = γ ω_d P(ẑ) ω`` (normalised) brings the estimate onto z, whatever the sign of the
turn; written for the angle φ between them, ``dφ/dt = −γ ω_d² sin φ``, so
``tan(φ/2) = tan(φ₀/2) exp(−γ ω_d² t)``: the tests hold the law to that closed form.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from align_ctrl.adaptive import AdaptiveAxis, AdaptiveSettings, adapt_axis, compliance_rate
from align_ctrl.build import build_pipeline
from align_ctrl.config import AlignConfig, ConfigError, parse_config
from align_ctrl.configure import controller_settings, pipeline_settings, robot_kinematics
from align_ctrl.gen3 import HOME_Q
from align_ctrl.signals import JointState


def _angle(a, b) -> float:
    return math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("turn_rate", [2.0 * math.pi / 10.0, -2.0 * math.pi / 10.0])
def test_the_estimate_converges_to_a_constrained_axis_at_the_papers_rate(turn_rate):
    """A body turned about a fixed axis z 30° off the estimate: the estimate's angle follows
    tan(φ/2) = tan(φ₀/2) exp(−γ ω_d² t) (Euler at 1 ms: within 0.2 % of the closed form over
    two time constants). A flipped sign of the update would double the angle instead."""
    z_true = _unit([0.2, -0.1, 1.0])
    # A start 30° off, about an axis ⊥ z_true.
    axis = _unit(np.cross(z_true, [1.0, 0.0, 0.0]))
    phi0 = math.radians(30.0)
    z_hat = math.cos(phi0) * z_true + math.sin(phi0) * np.cross(axis, z_true)
    gamma, dt = 4.0, 1e-3
    rate = gamma * turn_rate**2  # 1/s
    omega = turn_rate * z_true  # the constrained motion, rad/s
    for k in range(1, 1201):
        z_hat = adapt_axis(z_hat, omega, turn_rate, gamma, dt)
        assert abs(np.linalg.norm(z_hat) - 1.0) < 1e-12  # normalised every step
        if k % 300 == 0:
            expected = 2.0 * math.atan(math.tan(phi0 / 2.0) * math.exp(-rate * k * dt))
            assert _angle(z_hat, z_true) == pytest.approx(expected, rel=2e-3)
    assert math.degrees(_angle(z_hat, z_true)) < 5.0  # it did converge (1.2 s ≈ 1.9 / rate)
    # It moves in the plane of z_hat and z_true (no sideways drift).
    assert abs(float(np.cross(z_hat, z_true) @ axis)) == pytest.approx(
        np.linalg.norm(np.cross(z_hat, z_true)), rel=1e-9
    )


def test_the_motion_along_the_estimate_does_not_move_it():
    """Turning exactly about ẑ is no evidence against it: P(ẑ) ω = 0, the estimate stays."""
    z_hat = _unit([0.05, 0.02, 1.0])
    after = adapt_axis(z_hat, 0.6 * z_hat, 0.6, 50.0, 1e-3)
    np.testing.assert_allclose(after, z_hat, atol=1e-15)


def test_the_compliance_is_the_torque_perpendicular_to_the_estimate_times_its_gains():
    settings = AdaptiveSettings(0.3, 2.0, 5.0, 0.14)
    z_hat = _unit([0.0, 0.1, 1.0])
    torque = np.array([0.4, -0.2, 1.5])
    integral = np.array([0.01, 0.02, 0.0])
    expected = 0.3 * torque + 2.0 * integral
    expected -= (expected @ z_hat) * z_hat
    omega = compliance_rate(torque, integral, z_hat, settings)
    np.testing.assert_allclose(omega, expected, atol=1e-15)
    assert abs(omega @ z_hat) < 1e-15
    # A torque along the axis (the valve's own friction) asks for no tilt.
    np.testing.assert_allclose(
        compliance_rate(2.0 * z_hat, np.zeros(3), z_hat, settings), 0.0, atol=1e-15
    )


def test_the_torque_integral_integrates_the_perpendicular_part_and_is_bounded():
    settings = AdaptiveSettings(0.0, 2.0, 0.0, 0.1)  # β |∫τ| ≤ 0.1 rad/s: |∫τ| ≤ 0.05
    state = AdaptiveAxis(np.array([0.0, 0.0, 2.0]), settings)
    np.testing.assert_allclose(state.z_hat_base, [0.0, 0.0, 1.0])  # normalised
    torque = np.array([0.1, 0.0, 3.0])
    state.add_torque(0.0, torque)  # the first sample starts the clock
    np.testing.assert_allclose(state.torque_integral_base, 0.0)
    for k in range(1, 101):
        state.add_torque(k * 1e-3, torque)
    np.testing.assert_allclose(state.torque_integral_base, [0.1 * 0.1, 0.0, 0.0], atol=1e-12)
    for k in range(101, 2001):
        state.add_torque(k * 1e-3, torque)
    np.testing.assert_allclose(state.torque_integral_base, [0.05, 0.0, 0.0], atol=1e-12)


def _adaptive_config(**controller) -> AlignConfig:
    return AlignConfig().overlay(
        {"controller.mode": "adaptive", **{f"controller.{k}": v for k, v in controller.items()}}
    )


def test_the_pipeline_adapts_its_axis_from_the_measured_joint_velocities():
    """Through the pipeline: the Gen3 at HOME_Q with joint velocities that turn the tool about
    an axis 10° off its own (J_ω dq = ω_d z_true): the pipeline's ẑ, which starts at the tool
    axis, follows the closed form of the paper's law. A wrong Jacobian half or frame (the
    linear rows, the tool's axes instead of the base's) would send it elsewhere."""
    gamma = 3.0
    config = _adaptive_config(adaptive_axis_gain=gamma)
    q = np.array(HOME_Q, dtype=float)
    kinematics = robot_kinematics(config)
    pose, J = kinematics.tool_pose_and_jacobian(q)
    z_g = pose.rotation[:, 2]
    phi0 = math.radians(10.0)
    z_true = math.cos(phi0) * z_g + math.sin(phi0) * pose.rotation[:, 0]
    turn_rate = config.controller.turn_rate_rad_s
    dq = np.linalg.pinv(J[3:]) @ (turn_rate * z_true)
    np.testing.assert_allclose(J[3:] @ dq, turn_rate * z_true, atol=1e-12)
    pipeline = build_pipeline(config, pose.rotation, q)
    try:
        np.testing.assert_allclose(pipeline.policy.axis.z_hat_base, z_g, atol=1e-15)
        dt = config.runner.dt
        n = 1000
        for k in range(n + 1):
            pipeline.sense(JointState(k * dt, q, dq, np.zeros(7)), None)
        expected = 2.0 * math.atan(math.tan(phi0 / 2.0) * math.exp(-gamma * turn_rate**2 * n * dt))
        assert _angle(pipeline.policy.axis.z_hat_base, z_true) == pytest.approx(expected, rel=2e-3)
    finally:
        pipeline.close()


def test_the_adaptive_mode_commands_the_compliance_the_turn_about_the_estimate_and_the_tilt():
    """One decide(): the demanded tilt rate is ω_d P(z_G) ẑ + the tilt law toward ẑ + α P(ẑ) τ
    (what the paper's ω_ref = ω_d ẑ + ω_c leaves to the tilt task, plus the alignment)."""
    alpha = 0.05
    config = _adaptive_config(adaptive_torque_gain=alpha, adaptive_torque_integral_gain=0.0)
    q = np.array(HOME_Q, dtype=float)
    kinematics = robot_kinematics(config)
    pose, _ = kinematics.tool_pose_and_jacobian(q)
    pipeline = build_pipeline(config, pose.rotation, q)
    try:
        z_g = pose.rotation[:, 2]
        z_hat = _unit(z_g + 0.01 * pose.rotation[:, 1])
        pipeline.policy.axis.z_hat_base = z_hat
        pipeline.governor.torque_sensor = (0.2, -0.1, 0.3)  # sensor axes = the tool's at the start
        captured = {}
        original = pipeline.controller.update

        def spy(inp):
            captured["tilt"] = np.array(inp.tilt_rate_base)
            captured["axis"] = inp.valve_axis_base
            return original(inp)

        pipeline.controller.update = spy
        sensed = pipeline.sense(JointState(0.0, q, np.zeros(7), np.zeros(7)), None)
        pipeline.decide(0.0, q, sensed)
        c = controller_settings(config)
        torque_base = pose.rotation @ np.array([0.2, -0.1, 0.3])
        cone = c.turn_rate_rad_s * (z_hat - (z_hat @ z_g) * z_g)
        rotation = _angle(z_g, z_hat) * _unit(np.cross(z_g, z_hat))
        align = c.tilt_gain_per_s * rotation
        align *= min(1.0, c.max_tilt_rate_rad_s / np.linalg.norm(align))
        comp = alpha * (torque_base - (torque_base @ z_hat) * z_hat)
        np.testing.assert_allclose(captured["tilt"], cone + align + comp, atol=1e-12)
        assert captured["axis"] is None
    finally:
        pipeline.close()


@pytest.mark.parametrize(
    "key", ["adaptive_axis_gain", "adaptive_torque_gain", "adaptive_torque_integral_gain"]
)
@pytest.mark.parametrize("value", [-1.0, math.nan])
def test_adaptive_gains_are_validated_in_the_schema(key, value):
    """The schema refuses them (PipelineSettings and AdaptiveSettings do not check them twice)."""
    with pytest.raises(ConfigError, match=key):
        parse_config({"controller": {key: value}})
    assert pipeline_settings(_adaptive_config()).mode == "adaptive"
