"""Gen3 kinematics in Pinocchio: published test vectors, Jacobian, calibration convention."""

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given
from hypothesis import strategies as st

from align_ctrl.configure import load_kinematic_calibration
from align_ctrl.gen3 import HOME_Q, JOINTS, RETRACT_Q
from align_ctrl.kinematics import Gen3Kinematics, KinematicCalibration
from sim.poses import random_configurations

TABLE2 = Path(__file__).resolve().parents[1] / "config" / "calibration_table2.toml"
seeds = st.integers(0, 2**32 - 1)


@pytest.fixture(scope="module")
def nominal():
    return Gen3Kinematics()


@pytest.mark.parametrize(
    ("q", "frame", "position", "euler_deg"),
    [
        # ../shared/reference/kinova_gen3.md, section 1 "FK test vectors"
        (np.zeros(7), "end_effector_link", (0.0, -0.0249, 1.1874), (0.0, 0.0, 0.0)),
        (HOME_Q, "end_effector_link", (0.4567, 0.0013, 0.4337), (90.0, 0.0, 90.0)),
        (HOME_Q, "tool_frame", (0.5767, 0.0013, 0.4337), (90.0, 0.0, 90.0)),
        (RETRACT_Q, "end_effector_link", (0.1221, 0.0013, 0.3284), None),
    ],
)
def test_nominal_fk_matches_published_vectors(nominal, q, frame, position, euler_deg):
    """Within 1 mm and 1e-3 rad of the reference vectors (which are rounded to 0.1 mm)."""
    pose = nominal.frame_pose(q, frame)
    assert np.max(np.abs(pose.translation - np.array(position))) < 1e-3
    if euler_deg is not None:
        expected = pin.rpy.rpyToMatrix(*np.radians(euler_deg))
        assert np.linalg.norm(pin.log3(pose.rotation @ expected.T)) < 1e-3


def test_zero_pose_is_the_arm_straight_up(nominal):
    R = nominal.frame_pose(np.zeros(7), "end_effector_link").rotation
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(pin.rpy.matrixToRpy(R), 0.0, atol=1e-12)
    # Height: sum of the joint offsets along the vertical chain, a length check by hand.
    assert nominal.frame_pose(np.zeros(7), "end_effector_link").translation[2] == pytest.approx(
        0.15643 + 0.12838 + 0.21038 + 0.21038 + 0.20843 + 0.10593 + 0.10593 + 0.061525, abs=1e-9
    )


@given(seed=seeds)
def test_jacobian_matches_finite_differences_of_fk(seed):
    """Pinocchio's frame Jacobian equals central differences of FK to 1e-6."""
    kin = Gen3Kinematics(load_kinematic_calibration(TABLE2))
    q = random_configurations(1, np.random.default_rng(seed))[0]
    jac = kin.tool_jacobian(q)
    pose = kin.tool_pose(q)
    h = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = h
        plus, minus = kin.tool_pose(q + dq), kin.tool_pose(q - dq)
        lin = (plus.translation - minus.translation) / (2 * h)
        ang = pin.log3(plus.rotation @ minus.rotation.T) / (2 * h)
        np.testing.assert_allclose(jac[:3, j], lin, atol=1e-6)
        np.testing.assert_allclose(jac[3:, j], ang, atol=1e-6)
    np.testing.assert_allclose(kin.gripper_axis(q), pose.rotation[:, 2])


def test_limits_mark_the_continuous_joints(nominal):
    assert nominal.continuous.tolist() == [True, False, True, False, True, False, True]
    assert np.all(np.isinf(nominal.lower_limits[nominal.continuous]))
    np.testing.assert_allclose(nominal.upper_limits[[1, 3, 5]], [2.24, 2.57, 2.09])
    np.testing.assert_allclose(nominal.velocity_limits, [1.3963] * 4 + [1.2218] * 3)


@given(seed=seeds)
def test_joint_offsets_act_like_shifted_readings(seed):
    """δq alone: the calibrated model at q equals the nominal model at q + δq."""
    rng = np.random.default_rng(seed)
    dq = rng.normal(0, 0.01, 7)
    q = random_configurations(1, rng)[0]
    calibrated = Gen3Kinematics(KinematicCalibration(dq=dq))
    expected = Gen3Kinematics().tool_pose(q + dq)
    assert calibrated.tool_pose(q).isApprox(expected, 1e-12)


@given(seed=seeds, joint=st.integers(0, 6))
def test_origin_offset_is_applied_in_the_parent_frame(seed, joint):
    """δl_i moves every later frame by R_base_parent(i) δl_i, leaving orientations alone."""
    rng = np.random.default_rng(seed)
    q = random_configurations(1, rng)[0]
    offset = rng.normal(0, 0.002, 3)
    dl = np.zeros((8, 3))
    dl[joint] = offset
    nominal = Gen3Kinematics()
    shifted = Gen3Kinematics(KinematicCalibration(dl=dl))
    parent = np.eye(3) if joint == 0 else nominal.joint_frames(q)[joint - 1].rotation
    a, b = nominal.tool_pose(q), shifted.tool_pose(q)
    np.testing.assert_allclose(b.translation - a.translation, parent @ offset, atol=1e-12)
    np.testing.assert_allclose(b.rotation, a.rotation, atol=1e-12)


@given(seed=seeds, joint=st.integers(0, 6), shift=st.floats(-0.01, 0.01))
def test_offset_along_a_joint_axis_can_sit_on_either_side_of_the_joint(seed, joint, shift):
    """The redundancy the identification must find: a shift along joint i's axis written into
    δl_i (parent frame, axis R_i e_z) or into δl_{i+1}.z (child frame) gives the same robot."""
    q = random_configurations(1, np.random.default_rng(seed))[0]
    before = np.zeros((8, 3))
    before[joint] = pin.rpy.rpyToMatrix(*JOINTS[joint].rpy)[:, 2] * shift
    after = np.zeros((8, 3))
    after[joint + 1, 2] = shift
    a = Gen3Kinematics(KinematicCalibration(dl=before)).tool_pose(q)
    b = Gen3Kinematics(KinematicCalibration(dl=after)).tool_pose(q)
    assert a.isApprox(b, 1e-12)


def test_table2_calibration_moves_the_tool_by_millimetres(nominal):
    """Table II is small: at Home it moves the tool by a few mm and tilts z_G by < 1°."""
    calibrated = Gen3Kinematics(load_kinematic_calibration(TABLE2))
    a, b = nominal.tool_pose(HOME_Q), calibrated.tool_pose(HOME_Q)
    shift = np.linalg.norm(b.translation - a.translation)
    tilt = math.acos(np.clip(nominal.gripper_axis(HOME_Q) @ calibrated.gripper_axis(HOME_Q), -1, 1))
    assert 1e-3 < shift < 2e-2
    assert 1e-3 < tilt < math.radians(1.0)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"dq": np.zeros(6)}, "KinematicCalibration.dq must have shape (7,)"),
        ({"dl": np.zeros((7, 3))}, "KinematicCalibration.dl must have shape (8, 3)"),
        ({"dq": [0, 0, 0, math.nan, 0, 0, 0]}, "KinematicCalibration.dq must be finite"),
    ],
)
def test_bad_calibration_names_the_field(kwargs, needle):
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        KinematicCalibration(**kwargs)


def test_bad_joint_vector_is_rejected(nominal):
    with pytest.raises(ValueError, match=r"q must have shape \(7,\)"):
        nominal.tool_pose(np.zeros(6))
    with pytest.raises(ValueError, match="unknown frame 'flange'"):
        nominal.frame_pose(np.zeros(7), "flange")
