"""Commissioning: probe the grasp before the turn and identify what the controller believes.

``align-ctrl commission`` (docs/commissioning.md) holds the gripper in the grasp and moves it
by small deliberate shifts (±``shift_m`` along the sensing frame's x, y, z) and tilts
(±``tilt_deg`` about its x and y, through the tool origin), holding still at each pose and
averaging the contact wrench the loop's sensor reports (``[sensing] source``: the valve F/T,
the wrist F/T with the tool's weight removed, or the joint torques). The paper's spring model,
linearised about the grasp, predicts the change of that wrench (base axes) for a measured
change of the tool pose:

* a shift ``δp`` pulls both springs by ``δp``: ``δf = −2 k δp`` and no moment (the rim points
  are symmetric about the centre);
* a tilt ``δφ`` through the grasp centre moves the finger points by ``δφ × c_G``:
  ``δτ = −K (δφ − (δφ·d) d − (δφ·z) z)`` with ``K = 2 k r_G r_V``, ``d`` the finger line and
  ``z`` the valve axis (a tilt about the finger line moves no spring to first order; a turn
  about the axis turns the free valve with it), and no force.

The measured changes are the predicted ones through an unknown 3 × 3 orthogonal map ``T``
(what the sensor's believed frame gets wrong) and two scales (``k`` and ``K`` as they are):
``δw_measured = s T δw_predicted``. ``T`` is the orthogonal Procrustes solution over the force
columns of the shifts and the torque columns of the tilts; it is *not* forced to be a rotation,
so a sensor whose samples have the opposite sign of the convention the configuration gives it
(``[hardware] sensor_reports`` / ``sensor_tool_side``: mounted the other way up, or a driver
that reports the other sign; ``det T = −1``) shows as such instead of being hidden by the
estimator's positive K. The scales are the least-squares ratios of each set of columns.

The poses and the run of a probe are :mod:`align_ctrl.probe`'s; the record, what ``run`` checks
against it and the findings' messages are :mod:`align_ctrl.commissioning_record`'s. None imports
``hw`` or ``sim``: the probe runs in :func:`align_ctrl.loop.run_control_loop` on whatever arm
and sensor the wiring gives.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.commissioning_record import CommissioningResult, FreeResult
from align_ctrl.model import ValveContact
from align_ctrl.probe import CommissioningError, ProbePose, ProbeRun
from align_ctrl.sensing import JointGravity, ToolLoad
from align_ctrl.tool_load import ToolLoadError, fit_tool_load

__all__ = ["identify", "identify_free", "predicted_change"]


def predicted_change(
    kind: str, delta: NDArray, contact: ValveContact, d_base: NDArray, z_base: NDArray
) -> NDArray[np.float64]:
    """The wrench change (f, τ) in base axes the linearised spring model of ``contact``
    predicts for a shift ``delta`` (m) or a tilt ``delta`` (rotation vector, rad): module
    docstring."""
    if kind == "shift":
        return np.concatenate([-contact.lateral_stiffness * delta, np.zeros(3)])
    in_plane = delta - (delta @ d_base) * d_base - (delta @ z_base) * z_base
    return np.concatenate([np.zeros(3), -contact.K * in_plane])


def _orthogonal_fit(pred: NDArray, meas: NDArray) -> NDArray[np.float64]:
    """``T`` orthogonal (rotation or reflection) minimising Σ |meas_j − s T pred_j|² over
    columns (3 × N each): U Vᵀ of the SVD of meas predᵀ."""
    U, _, Vt = np.linalg.svd(meas @ pred.T)
    return U @ Vt


def _columns(
    probe: ProbeRun, rows: list[dict[str, Any]], contact: ValveContact
) -> tuple[NDArray, NDArray, list[str]]:
    """The predicted and the measured wrench change (3 × N each, base axes) of each ± pair of
    the probe (force of a shift, torque of a tilt), and the kind of each column."""
    kin = probe.kinematics
    R_S = probe.R_base_sensing
    by_name = {row["pose"].name: row for row in rows}
    z_base = R_S[:, 2]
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
            predicted = predicted_change(kind, delta, contact, d_base, z_base)
            measured = plus["wrench_sensing"] - minus["wrench_sensing"]
            part = slice(0, 3) if kind == "shift" else slice(3, 6)
            pred_cols.append(predicted[part])
            meas_cols.append(R_S @ measured[part])
            kinds.append(kind)
    return np.array(pred_cols).T, np.array(meas_cols).T, kinds


def identify(
    probe: ProbeRun,
    source: str,
    contact: ValveContact,
    R_base_mount_believed: NDArray | None,
    mount_key: str | None,
    R_base_ee: NDArray | None = None,
    convention: dict[str, Any] | None = None,
) -> CommissioningResult:
    """Fit the module docstring's model to the probe's measurements.

    ``contact``: the believed contact (its k and K are scaled by the fit).
    ``R_base_mount_believed``: the believed sensor mounting in base axes (valve:
    :func:`align_ctrl.build.belief_R_base_sensor`; wrist: R_base_ee · R_ee_wrist at the start); None
    for the joint torques. ``R_base_ee`` (wrist): end_effector_link at the start, to give the found
    mounting in end_effector_link axes. ``convention``: how the sensor was believed to report
    (:func:`align_ctrl.build.sensor_convention`; None for the joints)."""
    rows = probe.measurements()
    pred, meas, kinds = _columns(probe, rows, contact)
    # The frame comes from the shifts alone: f = −2 k p_G holds exactly at any misalignment,
    # while the tilts' torque couples to it at O(|n|) (a 5° misalignment turns a tilt's torque
    # by ~3°). The shift columns count as measured, in N: the compliant arm executes the three
    # axes' shifts unequally, and the errors of a few mN (the tool's small rotations under a
    # weight removed in a wrong frame) weigh on the weakest column least so.
    scale = np.linalg.norm(pred, axis=0)
    weights = np.array([1.0 if c == "shift" else 0.0 for c in kinds])
    T = _orthogonal_fit(pred * weights, meas * weights)
    mirrored = bool(np.linalg.det(T) < 0.0)
    proper = -T if mirrored else T
    angle = float(np.linalg.norm(pin.log3(proper)))
    mapped = T @ pred
    ratios = {}
    for kind in ("shift", "tilt"):
        cols = [i for i, c in enumerate(kinds) if c == kind]
        ratios[kind] = float(np.sum(mapped[:, cols] * meas[:, cols]) / np.sum(mapped[:, cols] ** 2))
    s = np.array([ratios[c] for c in kinds])
    unit = 1.0 / np.maximum(scale, 1e-300)  # the residual over every column, each alike
    residual = float(np.linalg.norm((meas - s * mapped) * unit) / np.linalg.norm(pred * unit))
    mount_rpy = None
    if R_base_mount_believed is not None and not mirrored:
        # The believed path maps a reading to base axes by M_believed; the sensor reads by
        # M_trueᵀ: measured = M_believed M_trueᵀ truth = T truth, so M_true = Tᵀ M_believed.
        M_true = T.T @ R_base_mount_believed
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


def identify_free(
    probe: ProbeRun,
    source: str,
    load: ToolLoad,
    R_ee_wrist: NDArray | None,
) -> FreeResult:
    """The tool load (wrist) or the joint offsets (joints) from the free probe (nothing
    touching the tool). ``load``: the believed tool load; ``R_ee_wrist``: the believed wrist
    sensor mounting (wrist).

    * wrist: :func:`align_ctrl.tool_load.fit_tool_load` on the raw wrist readings (the loop's
      sensor in this phase), the centre of mass turned into end_effector_link axes;
    * joints: ``o = mean(τ − g(q))`` over the poses, ``g`` the gravity model the controller
      removes (:class:`align_ctrl.sensing.JointGravity`, with the believed tool load)."""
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
        return FreeResult(
            source,
            fit.mass_kg,
            fit.mass_std_kg,
            tuple(com.tolist()),
            tuple(com_std.tolist()),
            None,
            None,
            float(fit.force_residual_N),
            rows,
        )
    # Joints: the offsets, each the mean over the poses of the torque the believed gravity
    # model (arm and tool) does not explain. The tool load is not fitted here: joints 1-5 hardly
    # move in a probe the supervisor's shift limit allows, and there a tool mass and an offset
    # are the same constant; a load error then stays in the offsets, as a constant at the turn's
    # posture, where the turn (joint 7, with the tool's centre of mass near its axis) keeps it.
    gravity = JointGravity(kin, load)
    residual = np.array([r["tau"] - gravity.torques(r["q"]) for r in rows])
    offsets = residual.mean(axis=0)
    spread = residual.std(axis=0, ddof=1) if len(rows) > 1 else np.zeros(7)
    return FreeResult(
        source,
        None,
        None,
        None,
        None,
        tuple(offsets.tolist()),
        tuple((spread / math.sqrt(len(rows))).tolist()),
        float(np.max(spread)),
        rows,
    )
