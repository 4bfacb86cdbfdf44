"""Synthetic calibration data: tool poses of a Gen3 with a known :class:`KinematicCalibration`,
with Gaussian noise (position, m; a small random rotation, rad per axis), at configurations
drawn uniformly within the joint limits (continuous joints ±π) less ``margin``.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from align_ctrl.gen3 import TOOL_OFFSET_2F85
from align_ctrl.kinematic_calibration import PoseData
from align_ctrl.kinematics import Gen3Kinematics, KinematicCalibration


def random_configurations(n: int, rng: np.random.Generator, margin: float = 0.1) -> np.ndarray:
    """``n`` joint configurations (rad), uniform inside the limits less ``margin``."""
    kin = Gen3Kinematics()
    lower = np.where(np.isfinite(kin.lower_limits), kin.lower_limits + margin, -math.pi)
    upper = np.where(np.isfinite(kin.upper_limits), kin.upper_limits - margin, math.pi)
    return rng.uniform(lower, upper, size=(n, len(lower)))


def simulate_pose_measurements(
    truth: KinematicCalibration,
    n_poses: int = 60,
    sigma_position_m: float = 1e-4,
    sigma_rotation_rad: float = math.radians(0.05),
    seed: int = 0,
    tool_offset: ArrayLike = TOOL_OFFSET_2F85,
) -> PoseData:
    """Tool poses of the true robot at random configurations, with measurement noise."""
    rng = np.random.default_rng(seed)
    q = random_configurations(n_poses, rng)
    robot = Gen3Kinematics(truth, tool_offset=tool_offset)
    positions, rotations = np.empty((n_poses, 3)), np.empty((n_poses, 3, 3))
    for i, qi in enumerate(q):
        pose = robot.tool_pose(qi)
        positions[i] = pose.translation + rng.normal(0.0, sigma_position_m, 3)
        rotations[i] = pin.exp3(rng.normal(0.0, sigma_rotation_rad, 3)) @ pose.rotation
    return PoseData(q=q, p_base_tool=positions, R_base_tool=rotations)
