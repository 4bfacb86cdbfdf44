"""The controller's QP in ``dq`` (7 variables), summed from its pieces (Pink style):

    minimise   Σ_tasks w ‖C_task dq − v_task‖²    (C = S J for the tool-twist tasks)
    subject to l ≤ A dq ≤ u,   A = [I; C_limits]

A task is a cost term ``w ‖C dq − v‖²`` (``H = w CᵀC``, ``g = −w Cᵀ v``: the objective is
halved, as OSQP's); a limit gives rows ``l ≤ C dq ≤ u``. Each piece computes its own target or
bounds from the :class:`Tick`; :class:`QPComposer` puts any list of them together.

Twist pieces act on the tool twist ``[v; ω] = J dq`` (base axes, LOCAL_WORLD_ALIGNED) and give
directions d of its linear or angular part (rows ``dᵀ J_v`` or ``dᵀ J_ω``, 3 floats a row, flat)
with their targets or bounds. Joint pieces write their rows (7 columns) and targets or bounds
into views of the composer's workspace: ``prepare`` once, ``fill`` every tick. ``residual`` /
``qp_objective`` / ``rows`` give any piece as fresh arrays, for inspection and tests.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.kinematics import N_JOINTS, Gen3Kinematics
from align_ctrl.qp_backend import QPData
from align_ctrl.vec3 import Vec3

ANGULAR, LINEAR = "angular", "linear"
Floats = tuple[float, ...]


class ToolState(NamedTuple):
    """Kinematic snapshot at ``q`` (rad): ``J`` (6, 7) rows [v; ω] of the tool origin in base
    axes, ``R_base_tool`` (3, 3), ``p_base_tool`` (3,) m."""

    q: NDArray[np.float64]
    J: NDArray[np.float64]
    R_base_tool: NDArray[np.float64]
    p_base_tool: NDArray[np.float64]

    @classmethod
    def at(cls, kinematics: Gen3Kinematics, q: NDArray[np.float64]) -> ToolState:
        pose, J = kinematics.tool_pose_and_jacobian(q)  # one forward-kinematics pass
        return cls(q, J, pose.rotation, pose.translation)

    @property
    def J_v(self) -> NDArray[np.float64]:
        """Linear rows (3, 7), m/s per rad/s."""
        return self.J[:3]

    @property
    def J_omega(self) -> NDArray[np.float64]:
        """Angular rows (3, 7), rad/s per rad/s."""
        return self.J[3:]

    @property
    def z_gripper_base(self) -> NDArray[np.float64]:
        return self.R_base_tool[:, 2]


class Tick(NamedTuple):
    """What every piece of one tick reads: ``t`` (s), ``state``, the tool's ``x`` and ``z``
    (= z_G) axes as floats, and the checked inputs of
    :class:`align_ctrl.controller.ControllerInput`."""

    t: float
    state: ToolState
    x: Vec3
    z: Vec3
    valve_axis: NDArray[np.float64] | None = None
    force: NDArray[np.float64] | None = None
    tilt_rate: NDArray[np.float64] | None = None
    turn: bool = True
    turn_rate_scale: float = 1.0

    @classmethod
    def at(cls, state: ToolState, t: float = 0.0, *inputs, **named_inputs) -> Tick:
        """The tick at ``state``, its axes read from ``R_base_tool``; the inputs as the fields."""
        (x0, _, z0), (x1, _, z1), (x2, _, z2) = state.R_base_tool.tolist()
        return cls(t, state, (x0, x1, x2), (z0, z1, z2), *inputs, **named_inputs)


def fast_tool_kinematics(kin: Gen3Kinematics, checks: tuple[NDArray[np.float64], ...]):
    """``q -> (J, R_base_tool, p_base_tool)``: :meth:`Gen3Kinematics.tool_pose_and_jacobian`
    of ``kin`` without re-validating ``q`` or copying the pose, checked bit for bit against it
    at the postures ``checks`` (the public method if anything differs)."""

    def public(q):
        pose, J = kin.tool_pose_and_jacobian(q)
        return J, pose.rotation, pose.translation

    try:
        model, data, frame = kin.model, kin.data, kin.tool_frame_id
        offset = np.array(kin.calibration.dq, dtype=float)
        axes = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

        def fast(q):
            pin.computeJointJacobians(model, data, q + offset)
            pose = pin.updateFramePlacement(model, data, frame)
            return pin.getFrameJacobian(model, data, frame, axes), pose.rotation, pose.translation

        for q in checks:
            if not all(map(np.array_equal, fast(q), public(q))):
                return public
    except Exception:
        return public
    return fast


def twist_rows(state: ToolState, part: str, directions) -> NDArray[np.float64]:
    """Rows (k, 7) ``dᵀ J_v`` or ``dᵀ J_ω`` of k directions (3 k floats, flat)."""
    J = state.J_v if part == LINEAR else state.J_omega
    return np.array(directions, dtype=float).reshape(-1, 3) @ J


class Task:
    """A cost term ``w ‖C dq − v‖²`` of ``n_rows`` rows (a TwistTask or a JointTask)."""

    n_rows = 0

    def __init__(self, weight: float) -> None:
        self.weight = float(weight)

    def residual(self, tick: Tick) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(C, v)``: rows (n_rows, 7) and targets (n_rows,)."""
        raise NotImplementedError

    def qp_objective(self, tick: Tick) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(H, g)`` of this task: ``w CᵀC`` (7, 7) and ``−w Cᵀ v`` (7,)."""
        C, v = self.residual(tick)
        WC = self.weight * C
        return WC.T @ C, -(WC.T @ v)


class TwistTask(Task):
    """``w Σ_i (d_iᵀ v_part − target_i)²`` over the directions of :meth:`directions`."""

    part = ANGULAR

    def directions(self, tick: Tick) -> tuple[Floats, Floats]:
        """This tick's directions d_i (n_rows of them, flat) and targets (rad/s or m/s)."""
        raise NotImplementedError

    def residual(self, tick):
        directions, targets = self.directions(tick)
        return twist_rows(tick.state, self.part, directions), np.array(targets, dtype=float)


class JointTask(Task):
    """A cost term on dq whose rows (n_rows × 7) and targets are written in place."""

    def prepare(self, rows: NDArray[np.float64], target: NDArray[np.float64]) -> None:
        """Write the parts that never change (called once, on zeroed buffers)."""

    def fill(self, tick: Tick, rows: NDArray[np.float64], target: NDArray[np.float64]) -> None:
        """Write this tick's rows and targets (leaving :meth:`prepare`'s parts alone)."""
        raise NotImplementedError

    def residual(self, tick):
        rows, target = np.zeros((self.n_rows, N_JOINTS)), np.zeros(self.n_rows)
        self.prepare(rows, target)
        self.fill(tick, rows, target)
        return rows, target


class BoxLimit:
    """Bounds on dq itself: the QP's box, A's identity rows (one per joint)."""

    n_rows = N_JOINTS
    names = tuple(f"joint_{i + 1}" for i in range(N_JOINTS))

    def prepare(self, lower: NDArray[np.float64], upper: NDArray[np.float64]) -> None:
        """Write the bounds that never change (called once)."""

    def fill(self, tick: Tick, lower: NDArray[np.float64], upper: NDArray[np.float64]) -> None:
        """Write this tick's bounds in place."""
        raise NotImplementedError

    def rows(self, tick: Tick):
        """``(I, lower, upper)`` as fresh arrays."""
        lower, upper = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
        self.prepare(lower, upper)
        self.fill(tick, lower, upper)
        return np.eye(N_JOINTS), lower, upper


class TwistLimit:
    """Rows ``lower_i ≤ d_iᵀ v_part ≤ upper_i`` (±inf: no bound); ``names`` label them in
    :attr:`align_ctrl.controller.ControllerDiagnostics.active_constraints`."""

    part = ANGULAR
    n_rows = 0
    names: tuple[str, ...] = ()

    def directions(self, tick: Tick) -> tuple[Floats, Floats, Floats]:
        """This tick's directions d_i (flat) and bounds (lower, upper)."""
        raise NotImplementedError

    def rows(self, tick: Tick):
        """``(C, lower, upper)``: rows (n_rows, 7) in joint space and their bounds."""
        directions, lower, upper = self.directions(tick)
        return twist_rows(tick.state, self.part, directions), np.array(lower), np.array(upper)


class QPComposer:
    """The QP of the module docstring from :class:`TwistTask` and :class:`JointTask` objects
    and limits: one :class:`BoxLimit` (A's first 7 rows) and :class:`TwistLimit` objects.

    One workspace ``K`` (rows × 8, column 7 = −target) holds every row: the twist pieces' (one
    product ``S J``), then the joint tasks'. With the row weights ``w`` (0 on the limit rows),
    ``Kᵀ (w K[:, :7]) = [H; gᵀ]``; ``C`` is the limits' block of K. S, the targets and the
    bounds are views of one flat buffer, filled by one ``put`` of the twist pieces' floats.
    """

    def __init__(self, tasks: list[Task], limits: list[BoxLimit | TwistLimit]) -> None:
        twist = [t for t in tasks if isinstance(t, TwistTask)]
        joint = [t for t in tasks if isinstance(t, JointTask)]
        if len(twist) + len(joint) != len(tasks):
            raise TypeError("QPComposer: a task is neither a TwistTask nor a JointTask")
        boxes = [limit for limit in limits if isinstance(limit, BoxLimit)]
        twist_limits = [limit for limit in limits if isinstance(limit, TwistLimit)]
        if len(boxes) != 1 or len(boxes) + len(twist_limits) != len(limits):
            raise TypeError("QPComposer: the limits must be one BoxLimit and TwistLimits")
        self.tasks, self.limits, self.box = tasks, limits, boxes[0]
        self._twist_pieces = [*twist, *twist_limits]
        n_targets = sum(t.n_rows for t in twist)
        n_twist = n_targets + sum(limit.n_rows for limit in twist_limits)
        n_rows = n_twist + sum(t.n_rows for t in joint)
        self._layout(n_targets, n_twist, n_rows)
        weights = np.zeros(n_rows)
        weights[:n_targets] = [t.weight for t in twist for _ in range(t.n_rows)]
        self._joint_slots = []
        n, row = N_JOINTS, n_twist
        for task in joint:
            rows = slice(row, row + task.n_rows)
            self._joint_slots.append((task, self._K[rows, :n], self._target[rows]))
            weights[rows] = task.weight
            task.prepare(*self._joint_slots[-1][1:])
            row += task.n_rows
        self.box_bounds = (self._lower[:n], self._upper[:n])  # views: the joint box's bounds
        self.box.prepare(*self.box_bounds)
        self._w = weights[:, None]
        self._twist_rows = self._K[:n_twist, :n]
        self._neg_target = self._K[:, n]
        self._weighted = self._K[:, :n]
        self.row_names = self.box.names + tuple(name for lim in twist_limits for name in lim.names)
        C = self._K[n_targets:n_twist, :n]  # the limits' rows: A = [I; C]
        self.qp = QPData(self._HG[:n], self._HG[n], C, self._lower, self._upper)

    def _layout(self, n_targets: int, n_twist: int, n_rows: int) -> None:
        """The buffers, and where the twist pieces' floats go in them."""
        n = N_JOINTS
        m = n + n_twist - n_targets
        # The flat buffer: [S (n_twist × 6) | targets (n_rows) | lower (m) | upper (m)].
        offsets = np.cumsum([0, 6 * n_twist, n_rows, m, m])
        self._data = np.zeros(offsets[-1])
        self._S = self._data[: offsets[1]].reshape(n_twist, 6)
        self._target, self._lower, self._upper = np.split(self._data, offsets[1:4])[1:]
        self._bounds = self._data[offsets[2] :]  # lower and upper, one copy for diagnostics
        self._m = m
        # In compose()'s order, piece by piece: its directions, then its targets or its bounds
        # (the tasks' rows come first in K; the limits' bounds follow the joint box's).
        index, row, limit_row = [], 0, offsets[2:4] + n - n_targets
        for piece in self._twist_pieces:
            rows, column = range(row, row + piece.n_rows), 0 if piece.part == LINEAR else 3
            index += [6 * r + column + k for r in rows for k in range(3)]
            starts = [offsets[1]] if isinstance(piece, TwistTask) else limit_row.tolist()
            index += [start + r for start in starts for r in rows]
            row += piece.n_rows
        self._put_index = np.array(index)
        self._K = np.zeros((n_rows, n + 1))
        self._WK = np.empty((n_rows, n))
        self._HG = np.empty((n + 1, n))  # [H; gᵀ]: H symmetric, g a contiguous row

    def bounds_copy(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Copies of the last composed QP's (lower, upper), with one copy."""
        bounds = self._bounds.copy()
        return bounds[: self._m], bounds[self._m :]

    def compose(self, tick: Tick) -> QPData:
        """This tick's QP. The arrays are the composer's buffers: valid until the next call."""
        floats = []  # each twist piece's directions, then its targets or bounds
        for piece in self._twist_pieces:
            for values in piece.directions(tick):
                floats += values
        self._data.put(self._put_index, floats)
        for task, rows, target in self._joint_slots:
            task.fill(tick, rows, target)
        self.box.fill(tick, *self.box_bounds)
        np.matmul(self._S, tick.state.J, out=self._twist_rows)
        np.negative(self._target, out=self._neg_target)
        np.multiply(self._w, self._weighted, out=self._WK)
        np.matmul(self._K.T, self._WK, out=self._HG)
        return self.qp
