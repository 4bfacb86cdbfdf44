"""Kinematic re-calibration of the Gen3 (paper Appendix A) from joint readings and externally
measured tool poses: Levenberg–Marquardt over the 31 parameters of
:class:`~align_ctrl.kinematics.KinematicCalibration`, those the data do not identify fixed at
zero (docs/kinematics.md, "Re-calibration"). :func:`check_pose_data` and
:func:`check_calibration_result` refuse what cannot be a Gen3's ("What is refused").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from align_ctrl.gen3 import END_EFFECTOR, JOINTS, TOOL_OFFSET_2F85
from align_ctrl.kinematics import (
    MAX_ABS_DL_M,
    MAX_ABS_DQ_RAD,
    N_JOINTS,
    N_ORIGINS,
    PARAMETER_NAMES,
    Gen3Kinematics,
    KinematicCalibration,
    calibration_bound_problem,
)
from align_ctrl.pose_file import PoseData
from align_ctrl.pose_file import write_pose_csv as write_pose_csv  # re-exported with PoseData

N_PARAMETERS = len(PARAMETER_NAMES)

# What a Gen3 calibration can be ("What is refused"): constants of the arm and method.
IDENTIFIABLE_PARAMETERS = N_PARAMETERS - N_JOINTS  # 24: 31 less the seven axis redundancies
MIN_POSES = -(-2 * IDENTIFIABLE_PARAMETERS // 6)  # 8: twice as many residuals as parameters
# Ten times the worst of the Gen3's repeatability and a tracker's accuracy (0.5 mm, 0.2°)
# leaves room for compliance under gravity, not for a unit or convention error.
MAX_RESIDUAL_RMS_POSITION_M = 0.002
MAX_RESIDUAL_RMS_ROTATION_RAD = math.radians(0.5)
_JOINT_LIMIT_MARGIN_RAD = 0.1  # readings this far past a limit are not a Gen3's
_CONTINUOUS_LIMIT_RAD = 4 * math.pi  # two turns either way (Kortex reports 0-360°)
_SAME_Q_RAD = 1e-9  # joint readings closer than this count as the same configuration


class CalibrationRejected(ValueError):
    """Pose data or a fit that cannot be a Gen3's calibration; the message says why and the fix."""


def identification_jacobian(kinematics: Gen3Kinematics, q: ArrayLike) -> NDArray[np.float64]:
    """∂(tool pose)/∂(calibration parameters), (6, 31): rows ``[δp; δφ]`` in base axes
    (``R(x + dx) ≈ exp(δφ) R(x)``), columns in :data:`~align_ctrl.kinematics.PARAMETER_NAMES`."""
    frames = kinematics.joint_frames(q)
    p = kinematics.tool_pose(q).translation
    jac = np.zeros((6, N_PARAMETERS))
    for i, frame in enumerate(frames):
        axis = frame.rotation[:, 2]
        jac[:3, i] = np.cross(axis, p - frame.translation)
        jac[3:, i] = axis
    # Origin offsets: joint i's origin is written in the frame of link i-1 (the base for i=1),
    # the end effector's in link 7; a shift there moves the tool rigidly.
    jac[:3, N_JOINTS:] = np.hstack([np.eye(3)] + [frame.rotation for frame in frames])
    return jac


@dataclass(frozen=True)
class CalibrationResult:
    """Outcome of :func:`identify_calibration`: the estimate (unidentifiable parameters at
    their prior), standard errors (rad, m; NaN where not identifiable), the singular values of
    the column-normalised weighted Jacobian and the fit's statistics."""

    calibration: KinematicCalibration
    std: NDArray[np.float64]
    identifiable: NDArray[np.bool_]
    singular_values: NDArray[np.float64]
    rank: int
    residual_rms_position_m: float
    residual_rms_rotation_rad: float
    variance_factor: float
    iterations: int
    converged: bool

    @property
    def unidentifiable(self) -> tuple[str, ...]:
        return tuple(n for n, ok in zip(PARAMETER_NAMES, self.identifiable, strict=True) if not ok)


def _residuals_and_jacobian(
    x: NDArray, data: PoseData, tool_offset: NDArray, sigma: NDArray
) -> tuple[NDArray, NDArray]:
    """Residuals ``[δp; δφ]`` per pose and their Jacobian, each row divided by its ``sigma``."""
    kin = Gen3Kinematics(KinematicCalibration.from_vector(x), tool_offset=tool_offset)
    n = len(data.q)
    residual = np.empty(6 * n)
    jac = np.empty((6 * n, N_PARAMETERS))
    for s in range(n):
        pose, rows = kin.tool_pose(data.q[s]), slice(6 * s, 6 * s + 6)
        rot = pin.log3(data.R_base_tool[s] @ pose.rotation.T)
        residual[rows] = np.concatenate([data.p_base_tool[s] - pose.translation, rot]) / sigma
        jac[rows] = -identification_jacobian(kin, data.q[s]) / sigma[:, None]
    return residual, jac


def _select_identifiable(jac: NDArray, rank_tol: float) -> tuple[NDArray, NDArray, int]:
    """The columns to fit (a mask), the column-normalised Jacobian's singular values, its rank."""
    scale = np.linalg.norm(jac, axis=0)
    scale[scale == 0.0] = 1.0
    normalised = jac / scale
    singular = np.linalg.svd(normalised, compute_uv=False)
    tol = rank_tol * singular[0]
    full_rank = int(np.sum(singular > tol))
    keep = list(range(N_PARAMETERS))
    for p in reversed(range(N_PARAMETERS)):  # from the tool back to the base
        if len(keep) == full_rank:
            break
        trial = [c for c in keep if c != p]
        if np.linalg.matrix_rank(normalised[:, trial], tol) == full_rank:
            keep = trial
    mask = np.zeros(N_PARAMETERS, dtype=bool)
    mask[keep] = True
    return mask, singular, full_rank


def identify_calibration(
    data: PoseData,
    tool_offset: ArrayLike = TOOL_OFFSET_2F85,
    sigma_position_m: float = 1e-4,
    sigma_rotation_rad: float = math.radians(0.05),
    prior: KinematicCalibration | None = None,
    rank_tol: float = 1e-7,
    max_iterations: int = 30,
) -> CalibrationResult:
    """Estimate δq and δl from measured tool poses. ``sigma_*`` weigh position against rotation
    (the standard errors are rescaled by the a-posteriori variance factor); ``rank_tol`` is the
    relative singular value below which a direction is not identifiable."""
    if sigma_position_m <= 0 or sigma_rotation_rad <= 0:
        raise ValueError("sigma_position_m and sigma_rotation_rad must be > 0")
    tool = np.asarray(tool_offset, dtype=float)
    sigma = np.repeat([sigma_position_m, sigma_rotation_rad], 3)
    x = (prior or KinematicCalibration()).to_vector().copy()

    def evaluate(v: NDArray) -> tuple[NDArray, NDArray]:
        return _residuals_and_jacobian(v, data, tool, sigma)

    residual, jac = evaluate(x)
    keep, singular, rank = _select_identifiable(jac, rank_tol)
    if 6 * len(data.q) <= rank:
        raise ValueError(
            f"{len(data.q)} poses give {6 * len(data.q)} residuals for {rank} identifiable"
            " parameters; record more poses"
        )
    fit = _levenberg_marquardt(x, residual, jac, keep, evaluate, max_iterations)
    x, residual, jac, iterations, converged = fit
    # Standard errors by the a-posteriori variance factor; RMS in m and rad.
    jk = jac[:, keep]
    variance_factor = float(residual @ residual) / (residual.size - int(keep.sum()))
    std = np.full(N_PARAMETERS, np.nan)
    std[keep] = np.sqrt(np.diag(np.linalg.pinv(jk.T @ jk) * variance_factor))
    res = residual.reshape(-1, 6)
    return CalibrationResult(
        calibration=KinematicCalibration.from_vector(x),
        std=std,
        identifiable=keep,
        singular_values=singular,
        rank=rank,
        residual_rms_position_m=float(np.sqrt(np.mean(res[:, :3] ** 2)) * sigma_position_m),
        residual_rms_rotation_rad=float(np.sqrt(np.mean(res[:, 3:] ** 2)) * sigma_rotation_rad),
        variance_factor=variance_factor,
        iterations=iterations,
        converged=converged,
    )


def _levenberg_marquardt(x, residual, jac, keep, evaluate, max_iterations: int):
    """Minimise |residual|² over the ``keep`` parameters from ``x`` (``evaluate(x)``: residuals
    and Jacobian); x, residual, jac, the iterations and whether it converged."""
    cost = float(residual @ residual)
    damping = 1e-3
    for iterations in range(1, max_iterations + 1):
        jk = jac[:, keep]
        normal = jk.T @ jk
        gradient = jk.T @ residual
        for _ in range(20):
            try:
                step = np.linalg.solve(normal + damping * np.diag(np.diag(normal)), -gradient)
            except np.linalg.LinAlgError:
                damping *= 10.0
                continue
            trial = x.copy()
            trial[keep] += step
            r_trial, j_trial = evaluate(trial)
            c_trial = float(r_trial @ r_trial)
            if math.isfinite(c_trial) and c_trial <= cost:
                break
            damping *= 10.0
        else:  # no descent direction left at this noise level: converged
            return x, residual, jac, iterations, True
        relative_drop = (cost - c_trial) / max(cost, 1e-300)
        x, residual, jac, cost = trial, r_trial, j_trial, c_trial
        damping = max(damping / 10.0, 1e-12)
        if relative_drop < 1e-10 or np.max(np.abs(step)) < 1e-12:
            return x, residual, jac, iterations, True
    return x, residual, jac, max_iterations, False


def _joint_spread_note(q: NDArray[np.float64], threshold_rad: float = math.radians(10.0)) -> str:
    still = ", ".join(str(j + 1) for j in np.flatnonzero(np.ptp(q, axis=0) < threshold_rad))
    degrees = math.degrees(threshold_rad)
    return f"; joint(s) {still} move by less than {degrees:g}° over the poses" if still else ""


MAX_POSES = 5000  # more cannot be meant: each LM step factorises a 6 × poses × 31 Jacobian


def check_pose_data(data: PoseData, tool_offset: ArrayLike = TOOL_OFFSET_2F85) -> None:
    """Refuse pose data that cannot identify a Gen3's calibration: too few poses or distinct
    configurations, joints beyond their limits (degrees), positions beyond reach (mm), or
    orientations beyond 7 joint offsets of the nominal model (w-x-y-z quaternions)."""
    n = len(data.q)
    _check_pose_count(n)
    _check_distinct_poses(data, n)
    kin = Gen3Kinematics(tool_offset=tool_offset)
    _check_joint_ranges(data, kin)
    _check_reach(data, tool_offset, n)
    _check_orientations(data, kin)


def _check_pose_count(n: int) -> None:
    if n > MAX_POSES:
        raise CalibrationRejected(
            f"too many poses: {n} (at most {MAX_POSES}: the fit's Jacobian is 6 × poses × 31 and"
            " each Levenberg-Marquardt step factorises it; a calibration needs tens to hundreds)."
            " Fix: use a subset spread over the workspace"
        )
    if n < MIN_POSES:
        raise CalibrationRejected(
            f"too few poses: {n} poses give {6 * n} residuals for the {IDENTIFIABLE_PARAMETERS}"
            f" identifiable parameters of a Gen3 ({N_PARAMETERS} less the {N_JOINTS} axis"
            f" redundancies). Fix: record at least {MIN_POSES} poses (twice as many residuals as"
            " parameters); 30 or more spread over the workspace identify them well"
        )


def _check_distinct_poses(data: PoseData, n: int) -> None:
    with np.errstate(over="ignore", invalid="ignore"):
        distinct = len(np.unique(np.round(data.q / _SAME_Q_RAD), axis=0))
    if distinct < MIN_POSES:
        what = f"only {distinct} different joint configurations"
        what = "all the same joint readings" if distinct == 1 else what
        raise CalibrationRejected(
            f"degenerate poses: the {n} poses have {what}; the fit needs at"
            f" least {MIN_POSES} different ones to identify the {IDENTIFIABLE_PARAMETERS}"
            " parameters (the identification Jacobian of repeated poses has the rank of one"
            " pose). Fix: move every joint between poses, over as much of its range as is safe"
        )


def _check_joint_ranges(data: PoseData, kin: Gen3Kinematics) -> None:
    """Every joint reading within its joint's limits (continuous joints: two turns)."""
    lower = np.where(np.isfinite(kin.lower_limits), kin.lower_limits, -_CONTINUOUS_LIMIT_RAD)
    upper = np.where(np.isfinite(kin.upper_limits), kin.upper_limits, _CONTINUOUS_LIMIT_RAD)
    bad = (data.q < lower - _JOINT_LIMIT_MARGIN_RAD) | (data.q > upper + _JOINT_LIMIT_MARGIN_RAD)
    if bad.any():
        row, joint = divmod(int(np.argmax(bad.ravel())), N_JOINTS)
        value = float(data.q[row, joint])
        degrees = bool(np.all(np.abs(np.radians(data.q)) <= upper + _JOINT_LIMIT_MARGIN_RAD))
        hint = "q1..q7 are the joint readings in rad"
        hint = "joint readings look like degrees: convert q1..q7 to rad" if degrees else hint
        raise CalibrationRejected(
            f"data row {row + 1}, column q{joint + 1}: {value:.6g} rad is beyond joint"
            f" {joint + 1}'s range (±{upper[joint]:.3g} rad, {_JOINT_LIMIT_MARGIN_RAD} rad"
            f" margin). Fix: {hint}"
        )


def _check_reach(data: PoseData, tool_offset: ArrayLike, n: int) -> None:
    """Every tool position within a Gen3's reach (mm and cm recognised)."""
    # Upper bound on |p_base_tool| (triangle inequality): links, tool, largest origin offsets.
    links = sum(math.hypot(*spec.xyz) for spec in (*JOINTS, END_EFFECTOR))
    tool = float(np.linalg.norm(np.asarray(tool_offset, dtype=float)))
    reach = links + tool + N_ORIGINS * math.sqrt(3.0) * MAX_ABS_DL_M
    with np.errstate(over="ignore"):
        distance = np.linalg.norm(data.p_base_tool, axis=1)
    far = np.flatnonzero(distance > reach)
    if far.size:
        row = int(far[0])
        for factor, unit in ((1e3, "mm"), (1e2, "cm")):
            if np.all(distance / factor <= reach) and np.median(distance) / factor > 0.05:
                raise CalibrationRejected(
                    f"positions look like {unit}: |p| is up to {distance.max():.4g} (median"
                    f" {np.median(distance):.4g}), and a Gen3 with this tool reaches at most"
                    f" {reach:.2f} m from its base. Fix: write px, py, pz in m (divide by"
                    f" {factor:g})"
                )
        raise CalibrationRejected(
            f"data row {row + 1}, columns px, py, pz: the tool is {distance[row]:.4g} m from the"
            f" base, beyond a Gen3's reach with this tool ({reach:.2f} m; {far.size} of {n}"
            " rows). Fix: positions in m, in the robot base frame (register the tracker to"
            " the base)"
        )


def _check_orientations(data: PoseData, kin: Gen3Kinematics) -> None:
    def rotation_gap(rotations: NDArray[np.float64]) -> float:
        gaps = [
            np.linalg.norm(pin.log3(R @ kin.tool_pose(q).rotation.T))
            for q, R in zip(data.q, rotations, strict=True)
        ]
        return float(np.median(gaps))

    bound = N_JOINTS * MAX_ABS_DQ_RAD  # the most seven bounded joint offsets can turn the tool
    gap = rotation_gap(data.R_base_tool)
    if gap > bound:
        # The file's qx, qy, qz, qw columns read as w, x, y, z (Quaternion takes w, x, y, z).
        coeffs = np.array([pin.Quaternion(R).coeffs() for R in data.R_base_tool])
        swapped = np.array([pin.Quaternion(*c).normalized().matrix() for c in coeffs])
        if rotation_gap(swapped) <= bound:
            raise CalibrationRejected(
                f"orientations: the quaternions look like w, x, y, z order (read as qx, qy, qz,"
                f" qw they are a median {math.degrees(gap):.1f}° from the nominal model; read"
                " as w, x, y, z they fit). Fix: reorder the columns to qx, qy, qz, qw (scalar"
                " last) or rename the header to match"
            )
        raise CalibrationRejected(
            f"orientations: the measured tool orientations are a median {math.degrees(gap):.1f}°"
            f" from the nominal model, more than the {math.degrees(bound):.0f}° that seven"
            f" joint offsets of at most {math.degrees(MAX_ABS_DQ_RAD):g}° can turn. Fix: check"
            " the quaternion convention (qx, qy, qz, qw; scalar last; R_base_tool, not its"
            " inverse) and that the tracker is registered to the robot base"
        )


def check_calibration_result(result: CalibrationResult, data: PoseData) -> None:
    """Refuse a fit that is not a calibration: a rank below :data:`IDENTIFIABLE_PARAMETERS`,
    no convergence, residuals beyond the ``MAX_RESIDUAL_RMS_*`` or an implausible estimate."""
    if result.rank < IDENTIFIABLE_PARAMETERS:
        raise CalibrationRejected(
            f"degenerate poses: the rank of the identification Jacobian is {result.rank}, so"
            f" the {len(data.q)} poses identify only {result.rank} of the Gen3's"
            f" {IDENTIFIABLE_PARAMETERS} identifiable parameters"
            f"{_joint_spread_note(data.q)}. Fix: vary every joint between poses, over as much"
            " of its range as is safe"
        )
    if not result.converged:
        raise CalibrationRejected(
            f"the fit did not converge in {result.iterations} iterations (residual rms"
            f" {result.residual_rms_position_m * 1e3:.4g} mm,"
            f" {math.degrees(result.residual_rms_rotation_rad):.4g}°). Fix: check the units"
            " (q in rad, p in m) and the quaternion order (qx, qy, qz, qw)"
        )
    rotation = result.residual_rms_rotation_rad
    for name, value, bound, unit, scale in (
        ("position", result.residual_rms_position_m, MAX_RESIDUAL_RMS_POSITION_M, "mm", 1e3),
        ("rotation", rotation, MAX_RESIDUAL_RMS_ROTATION_RAD, "°", 180.0 / math.pi),
    ):
        if not value <= bound:
            raise CalibrationRejected(
                f"the calibrated model does not describe the data: {name} residual rms"
                f" {value * scale:.4g} {unit} is beyond the plausible"
                f" {bound * scale:g} {unit} (MAX_RESIDUAL_RMS_{name.upper()}: a Gen3 with a"
                " tracker leaves ~0.1 mm, 0.05°). Fix: check the units, the quaternion order"
                " (qx, qy, qz, qw), the tool offset ([robot] tool_offset) and that the tracker"
                " is registered to the robot base"
            )
    problem = calibration_bound_problem(result.calibration.dq, result.calibration.dl)
    if problem is not None:
        raise CalibrationRejected(
            f"implausible estimate: {problem.split('. Fix:')[0]}. Fix:"
            " check the units and the tool offset, and record more poses"
        )
