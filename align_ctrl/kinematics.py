"""Nominal and calibrated Gen3 kinematics in Pinocchio: tool pose, Jacobian, gripper axis.

Calibration model (paper eq. 17, ``FK_{l+δl}(q + δq)``): ``δq`` (7, rad) is added to the joint
readings; ``δl`` (8 × 3, m) to the translations of the fixed origins of joints 1-7 and of
``end_effector_link``, each in its parent link frame (where that origin's ``xyz`` is written),
orientations unchanged. Seven combinations are redundant (a translation along a joint axis
commutes with its rotation); :mod:`align_ctrl.kinematic_calibration` reports them. Vectors are
in the base frame (``base_link``) unless a name says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from align_ctrl.constants import MAX_ABS_DL_M as MAX_ABS_DL_M
from align_ctrl.constants import MAX_ABS_DQ_RAD as MAX_ABS_DQ_RAD
from align_ctrl.constants import (
    N_JOINTS,
    N_ORIGINS,
    ORIGIN_LABELS,
    PAPER_TABLE2_DL,
    PAPER_TABLE2_DQ,
)
from align_ctrl.constants import calibration_bound_problem as calibration_bound_problem
from align_ctrl.gen3 import END_EFFECTOR, JOINTS, TOOL_OFFSET_2F85

PARAMETER_NAMES: tuple[str, ...] = tuple(
    [f"dq[{i}]" for i in range(1, N_JOINTS + 1)]
    + [f"dl[{label}].{axis}" for label in ORIGIN_LABELS for axis in "xyz"]
)


def _as_array(name: str, value: ArrayLike, shape: tuple[int, ...]) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numbers with shape {shape}; got {value!r}") from None
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite; got {arr.tolist()}")
    return arr


def _read_only(values: ArrayLike, dtype: type = float) -> NDArray:
    array = np.array(values, dtype=dtype)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class KinematicCalibration:
    """Joint offsets δq (rad, joints 1..7) and origin offsets δl (m, joints 1..7 and the end
    effector, parent frames) of paper Table II / eq. (17)."""

    dq: NDArray[np.float64] = field(default_factory=lambda: np.zeros(N_JOINTS))
    dl: NDArray[np.float64] = field(default_factory=lambda: np.zeros((N_ORIGINS, 3)))

    def __post_init__(self) -> None:
        for name, shape in (("dq", (N_JOINTS,)), ("dl", (N_ORIGINS, 3))):
            array = _as_array(f"KinematicCalibration.{name}", getattr(self, name), shape)
            object.__setattr__(self, name, _read_only(array))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, KinematicCalibration):
            return NotImplemented
        return bool(np.array_equal(self.dq, other.dq) and np.array_equal(self.dl, other.dl))

    __hash__ = None  # type: ignore[assignment]  # arrays inside: equal by value, not hashable

    def to_vector(self) -> NDArray[np.float64]:
        """Parameters in :data:`PARAMETER_NAMES` order: δq (7) then δl row by row (24)."""
        return np.concatenate([self.dq, self.dl.ravel()])

    @classmethod
    def from_vector(cls, vector: ArrayLike) -> KinematicCalibration:
        v = _as_array("calibration vector", vector, (len(PARAMETER_NAMES),))
        return cls(dq=v[:N_JOINTS], dl=v[N_JOINTS:].reshape(N_ORIGINS, 3))


# The paper's Table II: the "true" robot of the simulations.
PAPER_TABLE2 = KinematicCalibration(dq=PAPER_TABLE2_DQ, dl=PAPER_TABLE2_DL)


def build_model(dl: ArrayLike, tool_offset: ArrayLike = TOOL_OFFSET_2F85) -> pin.Model:
    """Pinocchio model of the arm with origin offsets ``dl`` (8 × 3, m): frames ``joint_1`` …
    ``joint_7``, ``end_effector_link`` and ``tool_frame`` (``tool_offset`` from it, m)."""
    dl = _as_array("dl", dl, (N_ORIGINS, 3))
    tool = _as_array("tool_offset", tool_offset, (3,))
    model = pin.Model()
    model.name = "kinova_gen3_7dof"
    parent = 0
    for spec, offset in zip(JOINTS, dl[:N_JOINTS], strict=True):
        placement = pin.SE3(pin.rpy.rpyToMatrix(*spec.rpy), np.add(spec.xyz, offset))
        limits = (np.array([v]) for v in (spec.effort, spec.velocity, spec.lower, spec.upper))
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, spec.name, *limits)
        model.appendBodyToJoint(parent, pin.Inertia.Zero(), pin.SE3.Identity())
        last_frame = model.addJointFrame(parent, -1)
    ee_placement = pin.SE3(
        pin.rpy.rpyToMatrix(*END_EFFECTOR.rpy), np.add(END_EFFECTOR.xyz, dl[N_JOINTS])
    )
    op = pin.FrameType.OP_FRAME
    ee = model.addFrame(pin.Frame(END_EFFECTOR.name, parent, last_frame, ee_placement, op))
    tool_placement = ee_placement * pin.SE3(np.eye(3), tool)
    model.addFrame(pin.Frame("tool_frame", parent, ee, tool_placement, op))
    return model


class Gen3Kinematics:
    """Forward kinematics of the Gen3 tool frame, nominal (no calibration) or
    ``FK_{l+δl}(q + δq)``, at the joint readings ``q`` (7, rad). Holds a Pinocchio ``Data``
    workspace: not to be shared between threads."""

    def __init__(
        self,
        calibration: KinematicCalibration | None = None,
        tool_offset: ArrayLike = TOOL_OFFSET_2F85,
    ) -> None:
        self.calibration = calibration if calibration is not None else KinematicCalibration()
        self.tool_offset = _as_array("tool_offset", tool_offset, (3,))
        self.model = model = build_model(self.calibration.dl, self.tool_offset)
        self.data = model.createData()
        self.tool_frame_id = model.getFrameId("tool_frame")
        self.end_effector_frame_id = model.getFrameId(END_EFFECTOR.name)
        self._dq = np.array(self.calibration.dq)
        # Joint position limits (rad, ±inf for the continuous joints 1, 3, 5, 7), velocity limits
        # (rad/s), and which joints are continuous; read-only.
        limits = model.lowerPositionLimit, model.upperPositionLimit, model.velocityLimit
        self.lower_limits, self.upper_limits, self.velocity_limits = map(_read_only, limits)
        self.continuous = _read_only([spec.continuous for spec in JOINTS], dtype=bool)

    def _q_model(self, q: ArrayLike) -> NDArray[np.float64]:
        # Fast path for the loop's float64 (7,) array: one dot product tests finiteness.
        fast = type(q) is np.ndarray and q.dtype == np.float64 and q.shape == (N_JOINTS,)
        if fast and math.isfinite(q @ q):
            return q + self._dq
        return _as_array("q", q, (N_JOINTS,)) + self._dq

    def frame_pose(self, q: ArrayLike, frame: str = "tool_frame") -> pin.SE3:
        """Pose ``T_base_frame`` of a named frame at joint readings ``q`` (rad)."""
        fid = self.model.getFrameId(frame)
        if fid >= self.model.nframes:
            names = ", ".join(f.name for f in self.model.frames)
            raise ValueError(f"unknown frame {frame!r}; frames are: {names}")
        pin.framesForwardKinematics(self.model, self.data, self._q_model(q))
        return pin.SE3(self.data.oMf[fid])

    def tool_pose(self, q: ArrayLike) -> pin.SE3:
        """Pose ``T_base_tool`` of the tool frame (between the fingers)."""
        pin.forwardKinematics(self.model, self.data, self._q_model(q))
        return pin.SE3(pin.updateFramePlacement(self.model, self.data, self.tool_frame_id))

    def tool_jacobian(self, q: ArrayLike) -> NDArray[np.float64]:
        """Jacobian (6, 7) of the tool frame, rows ``[v; ω]`` of its origin in base axes
        (Pinocchio's LOCAL_WORLD_ALIGNED)."""
        return self.tool_pose_and_jacobian(q)[1]

    def tool_pose_and_jacobian(self, q: ArrayLike) -> tuple[pin.SE3, NDArray[np.float64]]:
        """:meth:`tool_pose` and :meth:`tool_jacobian` from one forward-kinematics pass."""
        model, data, frame = self.model, self.data, self.tool_frame_id
        pin.computeJointJacobians(model, data, self._q_model(q))
        pose = pin.SE3(pin.updateFramePlacement(model, data, frame))
        return pose, pin.getFrameJacobian(
            model, data, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )

    def gripper_axis(self, q: ArrayLike) -> NDArray[np.float64]:
        """``z_G`` in the base frame: the tool frame's z axis (unit vector)."""
        return np.array(self.tool_pose(q).rotation[:, 2])

    def joint_frames(self, q: ArrayLike) -> list[pin.SE3]:
        """Poses ``T_base_joint_i`` of the joint frames after rotation (i = 1..7)."""
        pin.forwardKinematics(self.model, self.data, self._q_model(q))
        return [pin.SE3(self.data.oMi[j]) for j in range(1, N_JOINTS + 1)]
