"""Kinematic re-calibration of the Gen3 (paper Appendix A) from measured tool poses.

Data: joint readings ``q`` (rad) and the tool pose measured externally (motion capture or a
tracker registered to the robot base), ``p_base_tool`` (m) and ``R_base_tool``. Unknowns: the
31 parameters of :class:`~align_ctrl.kinematics.KinematicCalibration` (δq: 7, δl: 8 × 3).

Method: weighted nonlinear least squares, Levenberg–Marquardt, on the residuals
``[(p_meas − p(x))/σ_p ; log(R_meas R(x)ᵀ)/σ_R]`` with the analytic identification Jacobian
(joint columns ``[ω_i × (p − o_i); ω_i]``, origin-offset columns ``[R_parent_i; 0]``).

Identifiability: before fitting, the column-normalised Jacobian is examined by SVD. Parameters
whose removal does not lower the rank are fixed at their prior (zero, the nominal value) and
reported as not identifiable, scanning from the tool back to the base so that the kept set
is the one closest to the base. For the Gen3 with full pose data this finds the seven exact
redundancies of the δl convention (an offset along a joint axis can sit on either side of the
joint); with poorly exciting data it also finds the directions the data cannot see.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from align_ctrl.gen3 import TOOL_OFFSET_2F85
from align_ctrl.kinematics import (
    N_JOINTS,
    N_ORIGINS,
    PARAMETER_NAMES,
    Gen3Kinematics,
    KinematicCalibration,
)

__all__ = [
    "POSE_CSV_COLUMNS",
    "CalibrationResult",
    "PoseData",
    "PoseFileError",
    "identification_jacobian",
    "identify_calibration",
    "read_pose_csv",
    "write_pose_csv",
]

POSE_CSV_COLUMNS = (*(f"q{i}" for i in range(1, N_JOINTS + 1)), "px", "py", "pz")
POSE_CSV_COLUMNS += ("qx", "qy", "qz", "qw")
N_PARAMETERS = len(PARAMETER_NAMES)


class PoseFileError(ValueError):
    """A pose CSV is malformed; the message names the row and column."""


@dataclass(frozen=True)
class PoseData:
    """Joint readings and measured tool poses, base frame.

    ``q`` (N, 7) rad; ``p_base_tool`` (N, 3) m; ``R_base_tool`` (N, 3, 3).
    """

    q: NDArray[np.float64]
    p_base_tool: NDArray[np.float64]
    R_base_tool: NDArray[np.float64]

    def __post_init__(self) -> None:
        n = len(self.q)
        shapes = {
            "q": (self.q.shape, (n, N_JOINTS)),
            "p_base_tool": (self.p_base_tool.shape, (n, 3)),
            "R_base_tool": (self.R_base_tool.shape, (n, 3, 3)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise ValueError(f"PoseData.{name} must have shape {want}; got {got}")


def read_pose_csv(path: str | Path) -> PoseData:
    """Read a pose file: columns ``q1..q7`` (rad), ``px, py, pz`` (m, tool position in the
    base frame), ``qx, qy, qz, qw`` (unit quaternion of R_base_tool, scalar last). Other
    columns are ignored. Errors name the 1-based data row and the column."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise PoseFileError(f"cannot open pose file {path}: {error}") from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    header = reader.fieldnames or []
    missing = [c for c in POSE_CSV_COLUMNS if c not in header]
    if missing:
        raise PoseFileError(
            f"{path}: missing column(s) {', '.join(missing)}; the header needs "
            f"{', '.join(POSE_CSV_COLUMNS)}"
        )
    rows = []
    for index, row in enumerate(reader, start=1):
        values = []
        for column in POSE_CSV_COLUMNS:
            cell = row.get(column)
            try:
                value = float(cell)  # type: ignore[arg-type]
            except (TypeError, ValueError):
                value = math.nan
            if not math.isfinite(value):
                raise PoseFileError(
                    f"{path}: data row {index} (line {index + 1}), column {column}:"
                    f" {cell!r} is not a finite number"
                )
            values.append(value)
        quat = np.array(values[10:14])
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > 1e-3:
            raise PoseFileError(
                f"{path}: data row {index} (line {index + 1}), columns qx..qw: quaternion"
                f" norm {norm:.6f} is not 1 (tolerance 1e-3)"
            )
        rows.append(values[:10] + list(quat / norm))
    if len(rows) < 2:
        raise PoseFileError(f"{path}: needs at least 2 data rows, found {len(rows)}")
    data = np.array(rows)
    rotations = np.array([pin.Quaternion(r[13], r[10], r[11], r[12]).matrix() for r in data])
    return PoseData(q=data[:, :7], p_base_tool=data[:, 7:10], R_base_tool=rotations)


def write_pose_csv(path: str | Path, data: PoseData) -> None:
    """Write :class:`PoseData` in the format :func:`read_pose_csv` reads."""
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(POSE_CSV_COLUMNS)
        for q, p, R in zip(data.q, data.p_base_tool, data.R_base_tool, strict=True):
            quat = pin.Quaternion(np.asarray(R))
            quat.normalize()
            coeffs = quat.coeffs()  # x, y, z, w
            writer.writerow([repr(float(v)) for v in (*q, *p, *coeffs)])


def identification_jacobian(kinematics: Gen3Kinematics, q: ArrayLike) -> NDArray[np.float64]:
    """∂(tool pose)/∂(calibration parameters), (6, 31): rows ``[δp; δφ]`` in base axes.

    ``δφ`` is the small rotation (rad) with ``R(x + dx) ≈ exp(δφ) R(x)``. Columns follow
    :data:`~align_ctrl.kinematics.PARAMETER_NAMES`.
    """
    frames = kinematics.joint_frames(q)
    pose = kinematics.tool_pose(q)
    p = pose.translation
    jac = np.zeros((6, N_PARAMETERS))
    for i, frame in enumerate(frames):
        axis = frame.rotation[:, 2]
        jac[:3, i] = np.cross(axis, p - frame.translation)
        jac[3:, i] = axis
    # Origin offsets: joint i's origin is written in the frame of link i-1 (the base for i=1),
    # the end effector's in link 7; a shift there moves the tool rigidly.
    parents = [np.eye(3)] + [frame.rotation for frame in frames]
    for k in range(N_ORIGINS):
        col = N_JOINTS + 3 * k
        jac[:3, col : col + 3] = parents[k]
    return jac


@dataclass(frozen=True)
class CalibrationResult:
    """Outcome of :func:`identify_calibration`.

    ``calibration`` holds the estimate, with the parameters that are not identifiable left at
    their prior. ``std`` is the standard error of each parameter (rad or m; NaN where not
    identifiable). ``singular_values`` are those of the column-normalised weighted Jacobian.
    """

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
    x: NDArray, data: PoseData, tool_offset: NDArray, sigma_p: float, sigma_r: float
) -> tuple[NDArray, NDArray]:
    kin = Gen3Kinematics(KinematicCalibration.from_vector(x), tool_offset=tool_offset)
    n = len(data.q)
    residual = np.empty(6 * n)
    jac = np.empty((6 * n, N_PARAMETERS))
    for s in range(n):
        pose = kin.tool_pose(data.q[s])
        residual[6 * s : 6 * s + 3] = (data.p_base_tool[s] - pose.translation) / sigma_p
        rot = pin.log3(data.R_base_tool[s] @ pose.rotation.T)
        residual[6 * s + 3 : 6 * s + 6] = rot / sigma_r
        model_jac = identification_jacobian(kin, data.q[s])
        jac[6 * s : 6 * s + 3] = -model_jac[:3] / sigma_p
        jac[6 * s + 3 : 6 * s + 6] = -model_jac[3:] / sigma_r
    return residual, jac


def _select_identifiable(jac: NDArray, rank_tol: float) -> tuple[NDArray, NDArray, int]:
    scale = np.linalg.norm(jac, axis=0)
    scale[scale == 0.0] = 1.0
    normalised = jac / scale
    singular = np.linalg.svd(normalised, compute_uv=False)

    def rank_of(columns: list[int]) -> int:
        if not columns:
            return 0
        s = np.linalg.svd(normalised[:, columns], compute_uv=False)
        return int(np.sum(s > rank_tol * singular[0]))

    full_rank = int(np.sum(singular > rank_tol * singular[0]))
    keep = list(range(N_PARAMETERS))
    for p in reversed(range(N_PARAMETERS)):  # from the tool back to the base
        if len(keep) == full_rank:
            break
        trial = [c for c in keep if c != p]
        if rank_of(trial) == full_rank:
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
    """Estimate δq and δl from measured tool poses (Levenberg–Marquardt).

    ``sigma_*`` are the measurement noise levels used to weigh position against rotation;
    the reported standard errors are rescaled by the a-posteriori variance factor, so they
    stay honest if the stated noise is off. ``rank_tol`` is the relative singular-value
    threshold under which a direction counts as not identifiable.
    """
    if sigma_position_m <= 0 or sigma_rotation_rad <= 0:
        raise ValueError("sigma_position_m and sigma_rotation_rad must be > 0")
    tool = np.asarray(tool_offset, dtype=float)
    x = (prior or KinematicCalibration()).to_vector().copy()
    residual, jac = _residuals_and_jacobian(x, data, tool, sigma_position_m, sigma_rotation_rad)
    keep, singular, rank = _select_identifiable(jac, rank_tol)
    if 6 * len(data.q) <= rank:
        raise ValueError(
            f"{len(data.q)} poses give {6 * len(data.q)} residuals for {rank} identifiable"
            " parameters; record more poses"
        )

    cost = float(residual @ residual)
    damping = 1e-3
    converged = False
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 - reported below
        jk = jac[:, keep]
        normal = jk.T @ jk
        gradient = jk.T @ residual
        improved = False
        for _ in range(20):
            step = np.linalg.solve(normal + damping * np.diag(np.diag(normal)), -gradient)
            trial = x.copy()
            trial[keep] += step
            r_trial, j_trial = _residuals_and_jacobian(
                trial, data, tool, sigma_position_m, sigma_rotation_rad
            )
            c_trial = float(r_trial @ r_trial)
            if c_trial <= cost:
                improved = True
                break
            damping *= 10.0
        if not improved:
            converged = True  # no descent direction left at this noise level
            break
        relative_drop = (cost - c_trial) / max(cost, 1e-300)
        x, residual, jac, cost = trial, r_trial, j_trial, c_trial
        damping = max(damping / 10.0, 1e-12)
        if relative_drop < 1e-10 or np.max(np.abs(step)) < 1e-12:
            converged = True
            break

    jk = jac[:, keep]
    dof = residual.size - int(keep.sum())
    variance_factor = cost / dof
    covariance = np.linalg.inv(jk.T @ jk) * variance_factor
    std = np.full(N_PARAMETERS, np.nan)
    std[keep] = np.sqrt(np.diag(covariance))
    res = residual.reshape(-1, 6)
    return CalibrationResult(
        calibration=KinematicCalibration.from_vector(x),
        std=std,
        identifiable=keep,
        singular_values=singular,
        rank=rank,
        residual_rms_position_m=float(np.sqrt(np.mean(res[:, :3] ** 2)) * sigma_position_m),
        residual_rms_rotation_rad=float(np.sqrt(np.mean(res[:, 3:] ** 2)) * sigma_rotation_rad),
        variance_factor=float(variance_factor),
        iterations=iterations,
        converged=converged,
    )
