"""Commissioning: what the grasp and free probes identify (docs/commissioning.md).

The paper's spring model, linearised about the grasp, predicts the change of the contact
wrench (base axes) for a probe move: a shift ``δp`` gives ``δf = −2 k δp`` and no moment; a
tilt ``δφ`` through the grasp centre gives ``δτ = −K (δφ − (δφ·d) d − (δφ·z) z)`` (``d`` the
finger line, ``z`` the valve axis) and no force. Measured changes are ``s T`` times the
predicted ones: ``T`` orthogonal (Procrustes, not forced to be a rotation, so a sensor of the
opposite sign shows as ``det T = −1``), ``s`` the least-squares ratios that give k and K as
they are. The probe's run is :mod:`align_ctrl.probe`'s, the record
:mod:`align_ctrl.commissioning_record`'s; none imports ``hw`` or ``sim``.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.commissioning_record import CommissioningResult, FreeResult
from align_ctrl.model import ValveContact
from align_ctrl.probe import CommissioningError, ProbePose, ProbeRun
from align_ctrl.sensing import JointGravity, ToolLoad
from align_ctrl.tool_load import ToolLoadError, fit_tool_load


def predicted_change(
    kind: str, delta, contact: ValveContact, d_base, z_base
) -> NDArray[np.float64]:
    """The predicted wrench change (f, τ), base axes, for a shift (m) or tilt (rad) ``delta``."""
    if kind == "shift":
        return np.concatenate([-contact.lateral_stiffness * delta, np.zeros(3)])
    in_plane = delta - (delta @ d_base) * d_base - (delta @ z_base) * z_base
    return np.concatenate([np.zeros(3), -contact.K * in_plane])


def _columns(probe: ProbeRun, rows: list, contact: ValveContact) -> tuple[NDArray, NDArray, list]:
    """Predicted and measured wrench changes (3 × N, base axes) of each ± pair, and each kind."""
    kin, R_S = probe.kinematics, probe.R_base_sensing
    by_name = {row["pose"].name: row for row in rows}
    pred_cols, meas_cols, kinds = [], [], []
    for kind in ("shift", "tilt"):
        for axis in range(3 if kind == "shift" else 2):
            plus = by_name.get(ProbePose(kind, axis, 1).name)
            minus = by_name.get(ProbePose(kind, axis, -1).name)
            if plus is None or minus is None:  # the pre-flight tilts about one axis
                continue
            pose_p, pose_m = kin.tool_pose(plus["q"]), kin.tool_pose(minus["q"])
            if kind == "shift":
                delta = pose_p.translation - pose_m.translation
            else:
                delta = pin.log3(pose_p.rotation @ pose_m.rotation.T)
            d_base = 0.5 * (pose_p.rotation[:, 0] + pose_m.rotation[:, 0])
            d_base /= np.linalg.norm(d_base)
            predicted = predicted_change(kind, delta, contact, d_base, R_S[:, 2])
            measured = plus["wrench_sensing"] - minus["wrench_sensing"]
            part = slice(0, 3) if kind == "shift" else slice(3, 6)
            pred_cols.append(predicted[part])
            meas_cols.append(R_S @ measured[part])
            kinds.append(kind)
    return np.array(pred_cols).T, np.array(meas_cols).T, kinds


def identify(
    probe: ProbeRun, source, contact, believed_mount, mount_key, R_base_ee=None, convention=None
) -> CommissioningResult:
    """Fit the module docstring's model to the probe. ``believed_mount``: the believed
    mounting in base axes (None for the joints); ``R_base_ee`` (wrist) gives the found mounting
    in end_effector_link axes; ``convention``: how the sensor was believed to report."""
    rows = probe.measurements()
    pred, meas, kinds = _columns(probe, rows, contact)
    # The frame from the shifts alone (f = −2 k p_G holds at any misalignment; a tilt's torque
    # couples to it at O(|n|)), their columns as measured, in N.
    scale = np.linalg.norm(pred, axis=0)
    weights = np.array([1.0 if c == "shift" else 0.0 for c in kinds])
    # T orthogonal minimising Σ |meas_j − s T pred_j|²: U Vᵀ of the SVD of meas predᵀ.
    U, _, Vt = np.linalg.svd((meas * weights) @ (pred * weights).T)
    T = U @ Vt
    mirrored = bool(np.linalg.det(T) < 0.0)
    angle = float(np.linalg.norm(pin.log3(-T if mirrored else T)))
    mapped = T @ pred
    ratios = {}
    for kind in ("shift", "tilt"):
        cols = [i for i, c in enumerate(kinds) if c == kind]
        ratios[kind] = float(np.sum(mapped[:, cols] * meas[:, cols]) / np.sum(mapped[:, cols] ** 2))
    s = np.array([ratios[c] for c in kinds])
    unit = 1.0 / np.maximum(scale, 1e-300)  # the residual over every column, each alike
    residual = float(np.linalg.norm((meas - s * mapped) * unit) / np.linalg.norm(pred * unit))
    mount_rpy = None
    if believed_mount is not None and not mirrored:
        # measured = M_believed M_trueᵀ truth = T truth, so M_true = Tᵀ M_believed.
        M_true = T.T @ believed_mount
        local = M_true if R_base_ee is None else R_base_ee.T @ M_true
        mount_rpy = tuple(float(math.degrees(v)) for v in pin.rpy.matrixToRpy(local))
    return CommissioningResult(
        source=source,
        T_base=T,
        angle_rad=angle,
        mirrored=mirrored,
        mount_rpy_deg=mount_rpy,
        mount_key=mount_key,
        k_found_N_per_m=ratios["shift"] * contact.k,
        K_found_Nm_per_rad=ratios["tilt"] * contact.K,
        k_believed_N_per_m=contact.k,
        K_believed_Nm_per_rad=contact.K,
        fit_residual=residual,
        poses=rows,
        convention=convention,
    )


def identify_free(probe: ProbeRun, source: str, load: ToolLoad, R_ee_wrist) -> FreeResult:
    """From the free probe: the tool load (wrist, :func:`align_ctrl.tool_load.fit_tool_load`,
    centre of mass in end_effector_link axes) or the joint offsets ``mean(τ − g(q))`` (joints,
    ``g`` the believed gravity model)."""
    rows = probe.measurements()
    kin = probe.kinematics
    if source == "wrist":
        R = np.array(
            [kin.frame_pose(r["q"], "end_effector_link").rotation @ R_ee_wrist for r in rows]
        )
        W = np.array([r["wrench_sensing"] for r in rows])
        try:
            fit = fit_tool_load(R, W, np.asarray(load.gravity_base_m_s2, dtype=float))
        except ToolLoadError as error:
            raise CommissioningError(f"the free probe's tool load: {error}") from None
        com = R_ee_wrist @ np.asarray(fit.com_m)
        com_std = np.abs(R_ee_wrist) @ np.asarray(fit.com_std_m)
        mass = (fit.mass_kg, fit.mass_std_kg, tuple(com.tolist()), tuple(com_std.tolist()))
        return FreeResult(source, *mass, None, None, float(fit.force_residual_N), rows)
    # The tool load is not fitted from the joints: joints 1-5 hardly move in the probe, so a
    # load error stays in the offsets, a constant at the turn's posture.
    gravity = JointGravity(kin, load)
    residual = np.array([r["tau"] - gravity.torques(r["q"]) for r in rows])
    offsets = tuple(residual.mean(axis=0).tolist())
    spread = residual.std(axis=0, ddof=1) if len(rows) > 1 else np.zeros(7)
    std = tuple((spread / math.sqrt(len(rows))).tolist())
    return FreeResult(source, *[None] * 4, offsets, std, float(np.max(spread)), rows)
