"""Re-calibration from measured tool poses (Appendix A) on synthetic data with known truth."""

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from align_ctrl.configure import load_kinematic_calibration
from align_ctrl.gen3 import JOINTS
from align_ctrl.kinematic_calibration import identification_jacobian, identify_calibration
from align_ctrl.kinematics import PARAMETER_NAMES, Gen3Kinematics, KinematicCalibration
from align_ctrl.pose_file import PoseFileError, read_pose_csv, write_pose_csv
from sim.poses import random_configurations, simulate_pose_measurements

REPO = Path(__file__).resolve().parents[1]
TABLE2 = load_kinematic_calibration(REPO / "config" / "calibration_table2.toml")
SIGMA_P, SIGMA_R = 1e-4, math.radians(0.05)  # 0.1 mm, 0.05°


def equivalent_truth(calibration: KinematicCalibration) -> np.ndarray:
    """Move each δl_{i+1}.z (a shift along joint i's axis, in link i) into δl_i along the same
    axis written in the parent frame (R_i e_z): the same robot, in the identifiable basis."""
    dl = np.array(calibration.dl)
    for k in range(len(dl) - 1, 0, -1):  # origins ee, 7, …, 2
        axis_in_parent = pin.rpy.rpyToMatrix(*JOINTS[k - 1].rpy)[:, 2]
        dl[k - 1] += dl[k, 2] * axis_in_parent
        dl[k, 2] = 0.0
    return KinematicCalibration(dq=calibration.dq, dl=dl).to_vector()


@pytest.fixture(scope="module")
def table2_fit():
    data = simulate_pose_measurements(TABLE2, n_poses=60, seed=7)
    return data, identify_calibration(data, sigma_position_m=SIGMA_P, sigma_rotation_rad=SIGMA_R)


def test_identification_jacobian_matches_finite_differences():
    kin = Gen3Kinematics(TABLE2)
    q = random_configurations(1, np.random.default_rng(3))[0]
    jac = identification_jacobian(kin, q)
    x = TABLE2.to_vector()
    h = 1e-7
    for j in range(len(x)):
        dx = np.zeros_like(x)
        dx[j] = h
        plus = Gen3Kinematics(KinematicCalibration.from_vector(x + dx)).tool_pose(q)
        minus = Gen3Kinematics(KinematicCalibration.from_vector(x - dx)).tool_pose(q)
        np.testing.assert_allclose(
            jac[:3, j], (plus.translation - minus.translation) / (2 * h), atol=1e-7
        )
        np.testing.assert_allclose(
            jac[3:, j], pin.log3(plus.rotation @ minus.rotation.T) / (2 * h), atol=1e-7
        )


def test_exactly_the_seven_axis_redundancies_are_flagged(table2_fit):
    _, result = table2_fit
    assert result.rank == 24
    expected = tuple(f"dl[{label}].z" for label in ("2", "3", "4", "5", "6", "7", "ee"))
    assert result.unidentifiable == expected
    assert np.all(np.isnan(result.std[~result.identifiable]))
    # A clear gap in the spectrum separates the null directions from the weakest real one.
    ratio = result.singular_values / result.singular_values[0]
    assert ratio[23] > 1e-3
    assert ratio[24] < 1e-12


def test_recovers_every_identifiable_parameter_within_three_standard_errors(table2_fit):
    _, result = table2_fit
    truth = equivalent_truth(TABLE2)
    estimate = result.calibration.to_vector()
    z = (estimate - truth)[result.identifiable] / result.std[result.identifiable]
    worst = int(np.argmax(np.abs(z)))
    names = np.array(PARAMETER_NAMES)[result.identifiable]
    assert np.max(np.abs(z)) < 3.0, f"{names[worst]} off by {z[worst]:.2f} σ"
    assert result.converged
    # Residuals at the stated noise: the a-posteriori variance factor is close to 1.
    assert 0.8 < result.variance_factor < 1.25
    assert 0.7 * SIGMA_P < result.residual_rms_position_m < 1.1 * SIGMA_P


def test_unidentifiable_parameters_stay_at_the_prior_and_the_robot_is_reproduced(table2_fit):
    _, result = table2_fit
    estimate = result.calibration.to_vector()
    assert np.all(estimate[~result.identifiable] == 0.0)
    truth_robot = Gen3Kinematics(TABLE2)
    fitted = Gen3Kinematics(result.calibration)
    for q in random_configurations(20, np.random.default_rng(11)):
        a, b = truth_robot.tool_pose(q), fitted.tool_pose(q)
        assert np.linalg.norm(a.translation - b.translation) < 2e-4  # 0.2 mm at new poses
        assert np.linalg.norm(pin.log3(a.rotation @ b.rotation.T)) < math.radians(0.02)


def test_standard_errors_are_honest_over_many_seeds():
    """Coverage: about 95 % of identifiable parameters fall within 2 standard errors."""
    truth = equivalent_truth(TABLE2)
    inside, total = 0, 0
    for seed in range(12):
        data = simulate_pose_measurements(TABLE2, n_poses=40, seed=100 + seed)
        result = identify_calibration(data)
        z = (result.calibration.to_vector() - truth)[result.identifiable]
        z /= result.std[result.identifiable]
        inside += int(np.sum(np.abs(z) < 2.0))
        total += z.size
    assert 0.90 <= inside / total <= 0.99, f"coverage {inside / total:.3f}"


def test_noise_free_data_recover_the_truth_exactly():
    data = simulate_pose_measurements(
        TABLE2, n_poses=30, sigma_position_m=1e-12, sigma_rotation_rad=1e-12, seed=5
    )
    result = identify_calibration(data)
    np.testing.assert_allclose(result.calibration.to_vector(), equivalent_truth(TABLE2), atol=1e-9)


def test_poorly_exciting_data_flag_more_parameters():
    """Only joint 7 moves: the data cannot separate most offsets; they are flagged, not fitted."""
    rng = np.random.default_rng(2)
    q = np.tile(random_configurations(1, rng)[0], (30, 1))
    q[:, 6] = rng.uniform(-math.pi, math.pi, 30)
    robot = Gen3Kinematics(TABLE2)
    poses = [robot.tool_pose(qi) for qi in q]
    from align_ctrl.kinematic_calibration import PoseData

    data = PoseData(
        q=q,
        p_base_tool=np.array([p.translation for p in poses]) + rng.normal(0, SIGMA_P, (30, 3)),
        R_base_tool=np.array([p.rotation for p in poses]),
    )
    result = identify_calibration(data)
    assert result.rank < 24
    assert len(result.unidentifiable) == 31 - result.rank
    assert np.all(np.isfinite(result.std[result.identifiable]))
    # The kept parameters still explain the data (to the noise), the flagged ones stay at 0.
    assert result.residual_rms_position_m < 1.5 * SIGMA_P
    assert np.all(result.calibration.to_vector()[~result.identifiable] == 0.0)


def test_pose_csv_round_trip_and_errors(tmp_path):
    data = simulate_pose_measurements(TABLE2, n_poses=5, seed=1)
    path = tmp_path / "poses.csv"
    write_pose_csv(path, data)
    back = read_pose_csv(path)
    np.testing.assert_array_equal(back.q, data.q)
    np.testing.assert_array_equal(back.p_base_tool, data.p_base_tool)
    np.testing.assert_allclose(back.R_base_tool, data.R_base_tool, atol=1e-15)

    lines = path.read_text().splitlines()
    cells = lines[3].split(",")
    cells[8] = "nan"
    path.write_text("\n".join([*lines[:3], ",".join(cells), *lines[4:]]) + "\n")
    with pytest.raises(PoseFileError, match=r"data row 3 \(line 4\), column py"):
        read_pose_csv(path)
    path.write_text(lines[0].replace(",qw", "") + "\n")
    with pytest.raises(PoseFileError, match="missing column"):
        read_pose_csv(path)
