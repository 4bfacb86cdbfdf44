"""QP admittance controller: turn the valve, tilt and shift the gripper to cancel misalignment.

One tick maps the measured joints ``q`` (rad), the estimated valve axis and the measured contact
force to a joint velocity command ``dq`` (rad/s) by solving a small QP in ``dq`` (7 variables):

    minimise   Σ_tasks w ‖C_task dq − v_task‖²    (C = S J for the tool-twist tasks)
    subject to l ≤ A dq ≤ u,   A = [I; C_limits]

Each task and limit is a small class that writes its own piece of that QP (Pink style), and
:meth:`QPComposer.compose` is the one place that puts the pieces together; the 1 kHz path, the
tests and every backend use that same composition. ``z_G`` = gripper axis, ``J = [J_v; J_ω]``
the tool Jacobian in base axes (LOCAL_WORLD_ALIGNED), ``[v; ω] = J dq`` the tool twist.

Tasks (cost terms ``w ‖C dq − v‖²``: ``H += w CᵀC``, ``g −= w Cᵀv``):

* :class:`TurnTask`        ``z_Gᵀ ω = turn_rate`` (rad/s, right-handed about z_G).
* :class:`TiltTask`        ``e_iᵀ ω = e_iᵀ ω_tilt`` for the two axes e_i ⊥ z_G, with the tilt
  law :func:`tilt_rate`: ``ω_tilt = clip(k_tilt · γ â, max_tilt_rate)``, γ â the rotation
  vector from z_G to the valve axis z_V (:func:`tilt_rotation_vector`); or a demanded tilt
  rate (``ControllerInput.tilt_rate_base``); zero without either: the tilt is held.
* :class:`TranslationTask` ``v = v_lateral`` with ``v_lateral = k_f · P⊥ f_V`` (m/s),
  magnitude clipped; zero along z_G (the grasp is held along the axis).
* :class:`PostureTask`     ``N dq = N k_p (q_start − q)`` with the damped null-space projector
  ``N`` of ``J``, so it never competes with the tasks above.
* :class:`DampingTask`     Tikhonov ``λ ‖dq‖²``.

Limits (rows ``l ≤ C dq ≤ u``):

* :class:`JointVelocityLimit`   ``max(−s v_max, (q_min − q)/T) ≤ dq ≤ min(s v_max, (q_max − q)/T)``
  (position part only for joints 2, 4, 6), each bound clipped to include 0: the box rows.
* :class:`TiltRateLimit`        ``|e_iᵀ ω| ≤ max_tilt_rate`` (``e_1`` along the demanded tilt).
* :class:`TotalTiltLimit`       ``d/dt ∠(z_G, z_G,start) ≤ max(0, (max_total_tilt − ∠)/T)``.
* :class:`TotalShiftLimit`      ``d/dt |p − p_start| ≤ max(0, (max_total_shift − |Δp|)/T)``.

Every upper/lower bound includes ``dq = 0``, so the QP is always feasible. Sign of the lateral
force, see :class:`ControllerInput` and docs/controller.md.

Solving is :mod:`align_ctrl.qp_backend`'s job: ``"osqp"`` (one persistent, warm-started
workspace; the solver-side speed tricks and the osqp version check live there) or
``"qpsolvers:<name>"`` for comparisons, both on the composed QP.
:meth:`QPAdmittanceController.update` never raises on bad data or solver failure: it returns
``ok=False``, a zero velocity and the reason.
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dgesv as _dgesv

from align_ctrl.kinematics import N_JOINTS, Gen3Kinematics
from align_ctrl.qp_backend import QPData, QPSolution, make_backend

__all__ = [
    "ControllerDiagnostics",
    "ControllerInput",
    "ControllerOutput",
    "ControllerSettings",
    "DampingTask",
    "JointVelocityLimit",
    "PostureTask",
    "QPAdmittanceController",
    "QPComposer",
    "TaskReferences",
    "TiltRateLimit",
    "TiltTask",
    "ToolState",
    "TotalShiftLimit",
    "TotalTiltLimit",
    "TranslationTask",
    "TurnTask",
    "tilt_rate",
    "tilt_rotation_vector",
    "time_controller",
]

_NULLSPACE_DAMPING = 1e-8  # (m/s or rad/s)² per (rad/s)²: regularises N near singularities
_MIN_AXIS_NORM = 1e-12  # below this a cross product has no direction
_TINY = 1e-300  # guards a division by a norm that may be 0 (the numerator is then 0 too)


# -- settings and signals ---------------------------------------------------------------------


@dataclass(frozen=True)
class ControllerSettings:
    """Tuning of :class:`QPAdmittanceController`; SI units, radians.

    Attributes:
        turn_rate_rad_s: Commanded tool angular velocity about z_G, rad/s (sign = direction;
            default one turn per 10 s, right-handed about z_G).
        tilt_gain_per_s: Tilt admittance, 1/s: desired ω_tilt = gain × misalignment rotation
            vector (rad) → first-order decay of the tilt error with time constant 1/gain.
        max_tilt_rate_rad_s: Bound on the tool angular velocity perpendicular to z_G, rad/s.
        max_total_tilt_rad: Largest angle between z_G and its value at start, rad.
        force_gain_m_per_Ns: Lateral force admittance, (m/s)/N.
        max_lateral_speed_m_s: Bound on the commanded lateral speed of the grasp centre, m/s.
        max_total_shift_m: Largest distance of the tool origin from its start position, m.
        posture_gain_per_s: Null-space pull towards the start posture, 1/s.
        posture_joints: Joints the posture task pulls (joint 7 is the turning joint: its axis
            is z_G, so by default it is left free).
        position_limit_horizon_s: Horizon T of the position-type bounds, s: a bound x ≤ x_max
            becomes dx/dt ≤ (x_max − x)/T (joints 2, 4, 6, total tilt, total shift).
        velocity_scale: Fraction of the Gen3 joint velocity limits the command may use. The
            default 0.6 leaves joint 7 (1.22 rad/s × 0.6 = 0.73 rad/s) room above the default
            turn rate 0.63 rad/s; 0.5 would saturate it (0.61 rad/s).
        weight_turn: Task weight, 1/(rad/s)².
        weight_tilt: Task weight, 1/(rad/s)² (per perpendicular component).
        weight_translation: Task weight, 1/(m/s)² (10: 1 mm/s weighs as 3.2 mrad/s).
        weight_posture: Null-space posture weight, 1/(rad/s)².
        damping: Tikhonov weight λ on ‖dq‖², 1/(rad/s)².
        backend: ``"osqp"`` (persistent workspace) or ``"qpsolvers:<solver name>"``.
        solver_eps: OSQP absolute and relative tolerance (also passed to qpsolvers:osqp).
        solver_max_iter: OSQP iteration cap (bounds the worst-case tick).
        osqp_polishing: OSQP solution polishing (exact active-set refinement).
    """

    turn_rate_rad_s: float = 2.0 * math.pi / 10.0
    tilt_gain_per_s: float = 2.0
    max_tilt_rate_rad_s: float = math.radians(2.0)
    max_total_tilt_rad: float = math.radians(10.0)
    force_gain_m_per_Ns: float = 2.0e-4
    max_lateral_speed_m_s: float = 5.0e-3
    max_total_shift_m: float = 0.020
    posture_gain_per_s: float = 0.5
    posture_joints: tuple[bool, ...] = (True, True, True, True, True, True, False)
    position_limit_horizon_s: float = 0.1
    velocity_scale: float = 0.6
    weight_turn: float = 1.0
    weight_tilt: float = 1.0
    weight_translation: float = 10.0
    weight_posture: float = 0.1
    damping: float = 1.0e-6
    backend: str = "osqp"
    solver_eps: float = 1.0e-6
    solver_max_iter: int = 1000
    osqp_polishing: bool = False

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, rule: str) -> None:
            value = getattr(self, name)
            if not ok:
                raise ValueError(f"ControllerSettings.{name} must be {rule}; got {value!r}")

        def finite(name: str) -> float:
            value = getattr(self, name)
            try:
                number = float(value)
            except (TypeError, ValueError):
                number = math.nan
            check(name, math.isfinite(number), "a finite number")
            return number

        finite("turn_rate_rad_s")
        for name in (
            "max_tilt_rate_rad_s",
            "max_total_tilt_rad",
            "max_lateral_speed_m_s",
            "max_total_shift_m",
            "position_limit_horizon_s",
            "weight_turn",
            "weight_tilt",
            "weight_translation",
            "solver_eps",
        ):
            check(name, finite(name) > 0, "> 0")
        for name in (
            "tilt_gain_per_s",
            "force_gain_m_per_Ns",
            "posture_gain_per_s",
            "weight_posture",
            "damping",
        ):
            check(name, finite(name) >= 0, ">= 0")
        check("max_total_tilt_rad", self.max_total_tilt_rad < math.pi / 2, "< π/2")
        check("velocity_scale", 0 < finite("velocity_scale") <= 1, "in (0, 1]")
        check(
            "posture_joints",
            len(self.posture_joints) == N_JOINTS
            and all(isinstance(b, bool | np.bool_) for b in self.posture_joints),
            f"{N_JOINTS} booleans (joints 1..7)",
        )
        check(
            "solver_max_iter",
            isinstance(self.solver_max_iter, int) and self.solver_max_iter >= 1,
            "an integer >= 1",
        )
        check("osqp_polishing", isinstance(self.osqp_polishing, bool), "a bool")
        backend = self.backend
        check(
            "backend",
            isinstance(backend, str)
            and (backend == "osqp" or (backend.startswith("qpsolvers:") and len(backend) > 10)),
            '"osqp" or "qpsolvers:<solver name>" (e.g. "qpsolvers:osqp")',
        )


def _vector(name: str, value: ArrayLike | None, size: int) -> NDArray[np.float64] | None:
    if value is None:
        return None
    if type(value) is np.ndarray and value.dtype == np.float64 and value.shape == (size,):
        arr = value.copy()  # the 1 kHz loop's case: a float64 vector already
        arr.flags.writeable = False
        return arr
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"ControllerInput.{name} must be {size} numbers; got {value!r}") from None
    if arr.shape != (size,):
        raise ValueError(f"ControllerInput.{name} must have shape ({size},); got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class ControllerInput:
    """One tick of controller input. Shapes are checked here; values (NaN) in ``update``.

    Attributes:
        t: Time, s.
        q: Measured joint positions, rad (7,).
        valve_axis_base: Estimated valve axis z_V in base axes (3,), normalised by the
            controller; same sense as z_G (a vector against z_G is read as the same line
            flipped). ``None``: no tilt correction (the tilt is held).
        force_valve_base: Contact force f_V in the paper's convention (3,), N, base axes:
            ``f_V = Σ k (c_V − c_G) = −2 k p_G`` (docs/model.md §3-4), i.e. it points from the
            gripper centre towards the valve centre. The grasp centre is moved along
            ``+P⊥ f_V``, so ``d p_G/dt = −2 k k_f P⊥ p_G``: the lateral offset and force decay
            at the rate 2 k k_f (4 1/s at the defaults). A sensor reading with the opposite
            sign must be negated by the caller. ``None``: no lateral correction.
        turn: Turn the valve (False: hold the rotation about z_G).
        tool: ``(R_base_tool, p_base_tool, J_tool)`` already computed at ``q`` with the
            controller's own kinematics (:meth:`Gen3Kinematics.tool_pose_and_jacobian`:
            rotation (3, 3), position (3,) m, LOCAL_WORLD_ALIGNED Jacobian (6, 7)), so a loop
            that needs the pose anyway does not pay for forward kinematics twice. ``None``:
            the controller computes them. Not checked against ``q``: the caller's promise.
        tilt_rate_base: A demanded tilt angular velocity (3,), rad/s, base axes, instead of a
            valve axis: the tilt task's target is its component ⊥ z_G, norm-clipped to
            ``max_tilt_rate_rad_s`` (a baseline that computes its own tilt rate, e.g. the
            torque admittance of :mod:`align_ctrl.pipeline`). Not with ``valve_axis_base``.
    """

    t: float
    q: ArrayLike
    valve_axis_base: ArrayLike | None = None
    force_valve_base: ArrayLike | None = None
    turn: bool = True
    tool: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = None
    tilt_rate_base: ArrayLike | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "q", _vector("q", self.q, N_JOINTS))
        object.__setattr__(
            self, "valve_axis_base", _vector("valve_axis_base", self.valve_axis_base, 3)
        )
        object.__setattr__(
            self, "force_valve_base", _vector("force_valve_base", self.force_valve_base, 3)
        )
        object.__setattr__(
            self, "tilt_rate_base", _vector("tilt_rate_base", self.tilt_rate_base, 3)
        )
        if self.valve_axis_base is not None and self.tilt_rate_base is not None:
            raise ValueError(
                "ControllerInput: give valve_axis_base (the tilt law chases it) or "
                "tilt_rate_base (a demanded tilt rate), not both"
            )


@dataclass(frozen=True)
class ControllerDiagnostics:
    """What the controller computed this tick (NaN where it did not get that far).

    Attributes:
        tilt_error_rad: Angle between z_G and the valve axis, rad (NaN without an axis).
        omega_tilt_base: Commanded (desired) tilt angular velocity, rad/s, base axes.
        v_lateral_base: Commanded (desired) lateral velocity of the grasp centre, m/s.
        total_tilt_rad: Angle between z_G and its start value, rad.
        total_shift_m: Distance of the tool origin from its start position, m.
        active_constraints: Names of the constraint rows at a bound in the solution.
        iterations: Solver iterations (−1 when the backend does not report them).
        solve_time_s: Solver time, s (backend-reported).
    """

    tilt_error_rad: float = math.nan
    omega_tilt_base: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    v_lateral_base: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    total_tilt_rad: float = math.nan
    total_shift_m: float = math.nan
    iterations: int = -1
    solve_time_s: float = math.nan
    # (row names, (dq, C dq), lower, upper, tolerance) of the solved QP, A = [I; C]; the names
    # of the active rows are worked out only when asked for (the 1 kHz loop rarely does).
    activity: tuple | None = field(default=None, repr=False, compare=False)

    @property
    def active_constraints(self) -> tuple[str, ...]:
        """Names of the constraint rows at a finite bound (within 10 × solver_eps),
        ``"<row> upper"`` or ``"<row> lower"``."""
        if self.activity is None:
            return ()
        names, (dq, c_dq), lower, upper, tol = self.activity
        a = [*dq.tolist(), *c_dq.tolist()]
        active = []
        for name, a_i, lo, hi in zip(names, a, lower.tolist(), upper.tolist(), strict=True):
            if hi - a_i <= tol * (1.0 + abs(hi)) and math.isfinite(hi):
                active.append(name + " upper")
            elif a_i - lo <= tol * (1.0 + abs(lo)) and math.isfinite(lo):
                active.append(name + " lower")
        return tuple(active)


@dataclass(frozen=True)
class ControllerOutput:
    """One tick of output: joint velocity command ``dq`` (rad/s, (7,)) at time ``t`` (s).

    ``ok`` False means ``dq`` is the safe zero command and ``status`` says why; otherwise
    ``status == "solved"``.
    """

    t: float
    dq: NDArray[np.float64]
    ok: bool
    status: str
    diagnostics: ControllerDiagnostics


# -- per-tick kinematics and references -------------------------------------------------------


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


class TaskReferences(NamedTuple):
    """Targets of one tick: turn rate (rad/s), ω_tilt (rad/s, base, ⊥ z_G), v_lateral (m/s,
    base, ⊥ z_G), posture joint velocity (rad/s, (7,)), and the basis ``E_perp_base`` (3, 2)
    of the plane ⊥ z_G (first column along ω_tilt when it is not zero); ``tilt_error_rad`` is
    ∠(z_G, z_V) (NaN without a valve axis)."""

    turn_rate_rad_s: float
    omega_tilt_base: NDArray[np.float64]
    v_lateral_base: NDArray[np.float64]
    dq_posture: NDArray[np.float64]
    E_perp_base: NDArray[np.float64]
    tilt_error_rad: float = math.nan


def tilt_rotation_vector(
    z_gripper_base: NDArray[np.float64], z_valve_base: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Rotation vector (rad, base axes) that takes z_G onto z_V: angle γ along z_G × z_V.

    Both inputs are unit vectors. Rotating the tool with ω ∥ this vector moves z_G towards z_V
    (``dz_G/dt = ω × z_G``).
    """
    axis = _cross(z_gripper_base, z_valve_base)
    s = _norm(axis)
    if s < _MIN_AXIS_NORM:
        return np.zeros(3)
    angle = math.atan2(s, float(z_gripper_base @ z_valve_base))
    return axis * (angle / s)


def _cross(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """a × b for 3-vectors (np.cross costs ~10× more at this size)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _norm(v: NDArray[np.float64]) -> float:
    return math.sqrt(float(v @ v))


def _clip_norm(v: NDArray[np.float64], limit: float) -> NDArray[np.float64]:
    n = _norm(v)
    return v * (limit / n) if n > limit else v


def _unit_or_none(v: NDArray[np.float64]) -> NDArray[np.float64] | None:
    n = _norm(v)
    return v / n if n > _MIN_AXIS_NORM else None


# -- tasks: each returns its (H, g) contribution to ½ dqᵀ H dq + gᵀ dq -------------------------


class _LeastSquaresTask:
    """Base of the tasks ``w ‖J dq − v‖²``: subclasses give ``residual() -> (J, v)``.

    The QP piece is ``H = w JᵀJ``, ``g = −w Jᵀ v`` (the objective is halved throughout, as OSQP
    minimises ``½ xᵀ P x + qᵀ x``). The controller stacks the ``√w J`` rows of all tasks and
    forms ``H`` with one product (same result, fewer NumPy calls); :meth:`qp_objective` is the
    per-task piece for inspection and tests.
    """

    n_rows: int = 0

    def __init__(self, weight: float) -> None:
        self.weight = float(weight)

    def residual(
        self, state: ToolState, refs: TaskReferences
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        raise NotImplementedError

    def qp_objective(
        self, state: ToolState, refs: TaskReferences
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(H, g)`` of this task: ``w JᵀJ`` (7, 7) and ``−w Jᵀ v`` (7,)."""
        J, v = self.residual(state, refs)
        J = np.atleast_2d(J)
        WJ = self.weight * J
        return WJ.T @ J, -(WJ.T @ np.atleast_1d(v))


class TurnTask(_LeastSquaresTask):
    """``z_Gᵀ J_ω dq = turn_rate``: the tool turns about its own axis (rad/s)."""

    n_rows = 1

    def residual(self, state, refs):
        return state.z_gripper_base @ state.J_omega, refs.turn_rate_rad_s


class TiltTask(_LeastSquaresTask):
    """``Eᵀ J_ω dq = Eᵀ ω_tilt``: the two components of ω perpendicular to z_G (rad/s)."""

    n_rows = 2

    def residual(self, state, refs):
        E = refs.E_perp_base
        return E.T @ state.J_omega, E.T @ refs.omega_tilt_base


class TranslationTask(_LeastSquaresTask):
    """``J_v dq = v_lateral``: lateral velocity of the tool origin, zero along z_G (m/s)."""

    n_rows = 3

    def residual(self, state, refs):
        return state.J_v, refs.v_lateral_base


class PostureTask(_LeastSquaresTask):
    """``w ‖N (dq − dq_posture)‖²`` with ``N = I − Jᵀ (J Jᵀ + εI)⁻¹ J``, rad/s.

    ``N`` projects onto the (damped) null space of the full tool Jacobian, so the posture only
    uses motions that the turn, tilt and translation tasks do not see.
    """

    n_rows = N_JOINTS

    def residual(self, state, refs):
        J = state.J
        N = np.eye(N_JOINTS) - J.T @ np.linalg.solve(J @ J.T + _NULLSPACE_DAMPING * np.eye(6), J)
        return N, N @ refs.dq_posture


class DampingTask(_LeastSquaresTask):
    """Tikhonov regularisation ``λ ‖dq‖²`` (λ in 1/(rad/s)²)."""

    n_rows = N_JOINTS
    _I = np.eye(N_JOINTS)
    _ZERO = np.zeros(N_JOINTS)

    def residual(self, state, refs):
        return self._I, self._ZERO


# -- constraints: each returns rows (C, l, u) of l ≤ C dq ≤ u ---------------------------------


class JointVelocityLimit:
    """Joint velocity bounds with the position limits folded in over a horizon T (7 rows).

    ``max(−s v_max, (q_min − q)/T) ≤ dq ≤ min(s v_max, (q_max − q)/T)`` for the limited joints
    (2, 4, 6); ``±s v_max`` for the continuous ones. The position parts are clipped to include
    zero, so a reading just past a limit forbids going further without making the QP infeasible.
    """

    n_rows = N_JOINTS

    def __init__(self, kinematics: Gen3Kinematics, velocity_scale: float, horizon_s: float):
        self.v_max = velocity_scale * kinematics.velocity_limits  # rad/s
        self.q_min = kinematics.lower_limits  # rad, −inf for continuous joints
        self.q_max = kinematics.upper_limits
        self.horizon_s = horizon_s
        self.C = np.eye(N_JOINTS)

    def rows(self, state: ToolState, refs: TaskReferences):
        q = state.q
        upper = np.minimum(self.v_max, np.maximum((self.q_max - q) / self.horizon_s, 0.0))
        lower = np.maximum(-self.v_max, np.minimum((self.q_min - q) / self.horizon_s, 0.0))
        return self.C, lower, upper


class TiltRateLimit:
    """``|e_iᵀ J_ω dq| ≤ max_tilt_rate`` for the two axes ``e_i`` ⊥ z_G (2 rows, rad/s).

    ``e_1`` is along the demanded ω_tilt, so the bound is exact in the demanded direction (and
    at most √2 × max_tilt_rate diagonally).
    """

    n_rows = 2

    def __init__(self, max_tilt_rate_rad_s: float) -> None:
        self.bound = np.full(2, max_tilt_rate_rad_s)

    def rows(self, state, refs):
        return refs.E_perp_base.T @ state.J_omega, -self.bound, self.bound


class TotalTiltLimit:
    """``d/dt ∠(z_G, z_G,start) = âᵀ J_ω dq ≤ max(0, (max_total_tilt − ∠)/T)`` (1 row, rad/s).

    ``â = z_G,start × z_G / |…|``; a rotation about ``â`` increases the angle. Inactive (zero
    row, infinite bound) while z_G is at its start value.
    """

    n_rows = 1

    def __init__(self, z_start_base: NDArray[np.float64], max_rad: float, horizon_s: float):
        self.z_start_base = np.array(z_start_base)
        self.max_rad = max_rad
        self.horizon_s = horizon_s

    def angle(self, state: ToolState) -> float:
        """∠(z_G, z_G,start), rad."""
        z = state.z_gripper_base
        return math.atan2(_norm(_cross(self.z_start_base, z)), float(z @ self.z_start_base))

    def rows(self, state, refs):
        z = state.z_gripper_base
        axis = _cross(self.z_start_base, z)
        s = _norm(axis)
        if s < _MIN_AXIS_NORM:
            return np.zeros((1, N_JOINTS)), np.array([-np.inf]), np.array([np.inf])
        angle = math.atan2(s, float(z @ self.z_start_base))
        upper = max(0.0, (self.max_rad - angle) / self.horizon_s)
        return (axis / s @ state.J_omega)[None, :], np.array([-np.inf]), np.array([upper])


class TotalShiftLimit:
    """``d/dt |p − p_start| = êᵀ J_v dq ≤ max(0, (max_total_shift − |Δp|)/T)`` (1 row, m/s)."""

    n_rows = 1

    def __init__(self, p_start_base: NDArray[np.float64], max_m: float, horizon_s: float):
        self.p_start_base = np.array(p_start_base)
        self.max_m = max_m
        self.horizon_s = horizon_s

    def distance(self, state: ToolState) -> float:
        """|p − p_start|, m."""
        return _norm(state.p_base_tool - self.p_start_base)

    def rows(self, state, refs):
        shift = state.p_base_tool - self.p_start_base
        d = _norm(shift)
        if d < _MIN_AXIS_NORM:
            return np.zeros((1, N_JOINTS)), np.array([-np.inf]), np.array([np.inf])
        e = shift / d
        upper = max(0.0, (self.max_m - d) / self.horizon_s)
        return (e @ state.J_v)[None, :], np.array([-np.inf]), np.array([upper])


# -- the controller ---------------------------------------------------------------------------


def _row_slices(items: list) -> list[tuple[Any, slice]]:
    """Each task/constraint with its slice of rows in the stacked problem."""
    out, start = [], 0
    for item in items:
        out.append((item, slice(start, start + item.n_rows)))
        start += item.n_rows
    return out


def _dense_pattern_csc(mask: NDArray[np.bool_]) -> tuple[sp.csc_matrix, NDArray, NDArray]:
    """CSC matrix with an explicit entry at every True of ``mask`` and its (row, col) map."""
    rows, cols = np.nonzero(mask.T)[::-1]  # column-major order = CSC data order
    matrix = sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=mask.shape)
    matrix.sort_indices()
    assert matrix.nnz == rows.size
    return matrix, rows, cols


class QPAdmittanceController:
    """The admittance QP of the module docstring, one solve per :meth:`update`.

    State beyond the solver workspace: the start pose (z_G and tool origin at ``q_start``, for
    the total-correction limits; ``q_start`` for the posture) and :attr:`last_output`.
    One instance per thread (it owns the kinematics workspace and the solver).
    """

    def __init__(
        self,
        kinematics: Gen3Kinematics,
        settings: ControllerSettings | None = None,
        q_start: ArrayLike | None = None,
    ) -> None:
        self.kinematics = kinematics
        self.settings = s = settings if settings is not None else ControllerSettings()
        try:
            q0 = _vector("q", q_start, N_JOINTS)
        except ValueError:
            q0 = None
        if q0 is None or not np.all(np.isfinite(q0)):
            raise ValueError(f"q_start must be 7 finite joint positions (rad); got {q_start!r}")
        self.q_start = q0
        start = ToolState.at(kinematics, q0)
        self.z_start_base = np.array(start.z_gripper_base)
        self.p_start_base = np.array(start.p_base_tool)
        self.tasks: list[_LeastSquaresTask] = [
            TurnTask(s.weight_turn),
            TiltTask(s.weight_tilt),
            TranslationTask(s.weight_translation),
            PostureTask(s.weight_posture),
            DampingTask(s.damping),
        ]
        self.joint_limit = JointVelocityLimit(
            kinematics, s.velocity_scale, s.position_limit_horizon_s
        )
        self.tilt_limit = TotalTiltLimit(
            self.z_start_base, s.max_total_tilt_rad, s.position_limit_horizon_s
        )
        self.shift_limit = TotalShiftLimit(
            self.p_start_base, s.max_total_shift_m, s.position_limit_horizon_s
        )
        self.constraints = [
            self.joint_limit,
            TiltRateLimit(s.max_tilt_rate_rad_s),
            self.tilt_limit,
            self.shift_limit,
        ]
        self._task_rows = _row_slices(self.tasks)
        self._constraint_rows = _row_slices(self.constraints)
        n_task_rows = sum(t.n_rows for t in self.tasks)
        self._J_stack = np.zeros((n_task_rows, N_JOINTS))
        self._v_stack = np.zeros(n_task_rows)
        self._row_weights = np.concatenate([np.full(t.n_rows, t.weight) for t in self.tasks])
        self._n_rows = sum(c.n_rows for c in self.constraints)
        self._A = np.zeros((self._n_rows, N_JOINTS))
        self._lower = np.zeros(self._n_rows)
        self._upper = np.zeros(self._n_rows)
        self._row_names = tuple(
            [f"joint_{i + 1}" for i in range(N_JOINTS)]
            + ["tilt_rate"] * 2
            + ["total_tilt", "total_shift"]
        )
        self._posture_mask = np.array(s.posture_joints, dtype=float)
        self._continuous = kinematics.continuous
        self.last_output: ControllerOutput | None = None
        self._x_prev = np.zeros(N_JOINTS)

        self._qpsolver: str | None = None
        self._fused = False  # the fused OSQP path (_update_fused); False: task classes
        if s.backend.startswith("qpsolvers:"):
            import qpsolvers

            name = s.backend.split(":", 1)[1]
            if name not in qpsolvers.available_solvers:
                raise ValueError(
                    f"ControllerSettings.backend: solver {name!r} is not installed; available: "
                    f"{', '.join(qpsolvers.available_solvers)}"
                )
            self._qpsolver = name
            return
        # One persistent OSQP workspace with a fixed pattern: dense upper-triangular P and
        # A = [I (joint rows, diagonal only); dense rows of the Cartesian constraints].
        refs0 = self._references(start, None, None, turn=False)
        H, g, A, lower, upper = self._assemble(start, refs0)
        P_csc, self._P_rows, self._P_cols = _dense_pattern_csc(np.triu(np.ones((7, 7), bool)))
        a_mask = np.zeros(A.shape, bool)
        a_mask[:N_JOINTS] = np.eye(N_JOINTS, dtype=bool)
        a_mask[N_JOINTS:] = True
        A_csc, self._A_rows, self._A_cols = _dense_pattern_csc(a_mask)
        P_csc.data[:] = H[self._P_rows, self._P_cols]
        A_csc.data[:] = A[self._A_rows, self._A_cols]
        self._osqp = osqp.OSQP()
        self._osqp.setup(
            P_csc,
            g,
            A_csc,
            lower,
            upper,
            verbose=False,
            eps_abs=s.solver_eps,
            eps_rel=s.solver_eps,
            max_iter=s.solver_max_iter,
            polishing=s.osqp_polishing,
            warm_starting=True,
            check_termination=5,
        )
        self._setup_fused()

    # -- public --------------------------------------------------------------------------------

    def update(self, inp: ControllerInput) -> ControllerOutput:
        """One tick: joint velocity command for ``inp``. Never raises; O(1)."""
        try:
            out = self._update(inp)
        except Exception as error:  # the 1 kHz loop must get a command whatever happens
            out = self._fallback(inp, f"controller exception: {type(error).__name__}: {error}")
        self.last_output = out
        return out

    # -- internals -----------------------------------------------------------------------------

    def _fallback(
        self, inp: ControllerInput, reason: str, diagnostics: ControllerDiagnostics | None = None
    ) -> ControllerOutput:
        if self._qpsolver is None:
            with contextlib.suppress(Exception):  # a failed solve must not seed the next one
                self._osqp.warm_start(x=np.zeros(N_JOINTS), y=np.zeros(self._n_rows))
        self._x_prev = np.zeros(N_JOINTS)
        t = float(inp.t) if isinstance(inp, ControllerInput) else math.nan
        return ControllerOutput(
            t=t,
            dq=np.zeros(N_JOINTS),
            ok=False,
            status=reason,
            diagnostics=diagnostics or ControllerDiagnostics(),
        )

    def _references(
        self,
        state: ToolState,
        z_valve_base: NDArray[np.float64] | None,
        force_valve_base: NDArray[np.float64] | None,
        turn: bool,
    ) -> TaskReferences:
        s = self.settings
        z = state.z_gripper_base
        if z_valve_base is None:
            omega_tilt = np.zeros(3)
            tilt_error = math.nan
        else:
            rotation = tilt_rotation_vector(z, z_valve_base)
            tilt_error = _norm(rotation)
            omega_tilt = _clip_norm(s.tilt_gain_per_s * rotation, s.max_tilt_rate_rad_s)
        if force_valve_base is None:
            v_lateral = np.zeros(3)
        else:
            f_perp = force_valve_base - (force_valve_base @ z) * z
            v_lateral = _clip_norm(s.force_gain_m_per_Ns * f_perp, s.max_lateral_speed_m_s)
        e1 = _unit_or_none(omega_tilt)
        if e1 is None:
            e1 = state.R_base_tool[:, 0]
        E = np.column_stack([e1, _cross(z, e1)])
        error = self.q_start - state.q
        wrapped = np.mod(error + np.pi, 2.0 * np.pi) - np.pi
        error = np.where(self._continuous, wrapped, error)
        return TaskReferences(
            turn_rate_rad_s=s.turn_rate_rad_s if turn else 0.0,
            omega_tilt_base=omega_tilt,
            v_lateral_base=v_lateral,
            dq_posture=s.posture_gain_per_s * self._posture_mask * error,
            E_perp_base=E,
            tilt_error_rad=tilt_error,
        )

    def _assemble(self, state: ToolState, refs: TaskReferences):
        """``H, g`` of ½ dqᵀ H dq + gᵀ dq and ``A, l, u`` of l ≤ A dq ≤ u."""
        J_stack, v_stack = self._J_stack, self._v_stack
        for task, rows in self._task_rows:
            J_stack[rows], v_stack[rows] = task.residual(state, refs)
        WJ = self._row_weights[:, None] * J_stack
        H = WJ.T @ J_stack
        g = -(WJ.T @ v_stack)
        A, lower, upper = self._A, self._lower, self._upper
        for constraint, rows in self._constraint_rows:
            A[rows], lower[rows], upper[rows] = constraint.rows(state, refs)
        return H, g, A, lower, upper  # buffers: valid until the next call

    def _update(self, inp: ControllerInput) -> ControllerOutput:
        if not isinstance(inp, ControllerInput):
            return self._fallback(inp, f"invalid input type {type(inp).__name__}")
        q, axis, force = inp.q, inp.valve_axis_base, inp.force_valve_base
        if not math.isfinite(float(q @ q)):
            return self._fallback(inp, "non-finite input: q")
        if axis is not None:
            axis_sq = float(axis @ axis)
            if not math.isfinite(axis_sq):
                return self._fallback(inp, "non-finite input: valve_axis_base")
        if force is not None and not math.isfinite(float(force @ force)):
            return self._fallback(inp, "non-finite input: force_valve_base")
        if not math.isfinite(inp.t):
            return self._fallback(inp, "non-finite input: t")
        axis_norm = 0.0
        if axis is not None:
            axis_norm = math.sqrt(axis_sq)  # = _norm(axis)
            if not axis_norm > _MIN_AXIS_NORM:
                return self._fallback(inp, "invalid input: valve_axis_base has zero length")
        if self._fused:
            return self._update_fused(inp, axis_norm)
        z_valve = None if axis is None else axis / axis_norm
        state = ToolState.at(self.kinematics, q)
        if z_valve is not None and z_valve @ state.z_gripper_base < 0:
            z_valve = -z_valve  # an axis is a line; take the sense of z_G
        refs = self._references(state, z_valve, force, bool(inp.turn))
        H, g, A, lower, upper = self._assemble(state, refs)
        if self._qpsolver is None:
            x, status, iterations, solve_time = self._solve_osqp(H, g, A, lower, upper)
        else:
            x, status, iterations, solve_time = self._solve_qpsolvers(H, g, A, lower, upper)
        diagnostics = {
            "tilt_error_rad": refs.tilt_error_rad,
            "omega_tilt_base": refs.omega_tilt_base,
            "v_lateral_base": refs.v_lateral_base,
            "total_tilt_rad": self.tilt_limit.angle(state),
            "total_shift_m": self.shift_limit.distance(state),
            "iterations": iterations,
            "solve_time_s": solve_time,
        }
        return self._output(inp, x, status, diagnostics, lower, upper, A[N_JOINTS:])

    def _output(
        self,
        inp: ControllerInput,
        x: NDArray[np.float64] | None,
        status: str,
        diagnostics: dict[str, Any],
        lower: NDArray[np.float64],
        upper: NDArray[np.float64],
        C: NDArray[np.float64],
    ) -> ControllerOutput:
        """The command from the solution ``x`` of ``l ≤ [I; C] dq ≤ u``, or the fallback;
        ``diagnostics``: the :class:`ControllerDiagnostics` fields but the active rows."""
        if status != "solved":
            return self._fallback(inp, status, ControllerDiagnostics(**diagnostics))
        if x is None or not math.isfinite(float(x @ x)):
            reason = "solver returned a non-finite solution"
            return self._fallback(inp, reason, ControllerDiagnostics(**diagnostics))
        # Solver tolerance (~eps) may leave the joint box by a hair: clip onto it.
        dq = np.maximum(x, lower[:N_JOINTS])
        np.minimum(dq, upper[:N_JOINTS], out=dq)  # = np.clip
        self._x_prev = dq
        # A dq (the identity rows' is dq) and the bounds, copied: the buffers are reused.
        activity = (
            self._row_names,
            (dq, C @ dq),
            lower.copy(),
            upper.copy(),
            10.0 * self.settings.solver_eps,
        )
        return ControllerOutput(
            t=float(inp.t),
            dq=dq,
            ok=True,
            status="solved",
            diagnostics=ControllerDiagnostics(**diagnostics, activity=activity),
        )

    # -- the fused OSQP path -------------------------------------------------------------------
    #
    # The same QP as the task and constraint classes (:meth:`_references` + :meth:`_assemble`),
    # assembled in one pass: float math on the 3-vectors, a dozen NumPy calls writing into
    # preallocated buffers, and P, A handed to OSQP directly in its CSC data order. The classes
    # stay the readable reference (and the qpsolvers backends use them); tests check that both
    # paths give the same P, q, A, l, u and dq.
    #
    # Stacked rows K (22 × 8; column 7 holds −targets): rows 0-7 are S @ J with the selector
    # S (8 × 6) holding
    #   0 turn z_Gᵀ J_ω | 1-3 translation J_v | 4-5 tilt e_1ᵀ J_ω, e_2ᵀ J_ω |
    #   6 total tilt âᵀ J_ω | 7 total shift êᵀ J_v,
    # then rows 8-14 the posture projector N and 15-21 the damping identity. With row weights w
    # (0 for the constraint-only rows 6-7), Kᵀ (w K[:, :7]) = [H; gᵀ]; rows 4-7 are the Cartesian
    # rows of A, whose CSC data is [1, K[4, j], K[5, j], K[6, j], K[7, j]] for column j.

    def _setup_fused(self) -> None:
        s = self.settings
        n = N_JOINTS
        self._S = np.zeros((8, 6))
        self._S[1:4, :3] = np.eye(3)
        self._S_index = np.array(
            [
                6 * row + col + k
                for row, col in ((0, 3), (4, 3), (5, 3), (6, 3), (7, 0))
                for k in range(3)
            ]
        )
        self._K = np.zeros((22, n + 1))
        self._K[15:, :n] = np.eye(n)
        self._K_rows = self._K[:8, :n]
        self._K_posture = self._K[8:15, :n]
        self._K_cartesian = self._K[4:8, :n]
        self._K_cartesian_T = self._K_cartesian.T
        self._K_weighted = self._K[:, :n]
        self._neg_target = self._K[:, n]
        self._w = np.array(
            [s.weight_turn]
            + [s.weight_translation] * 3
            + [s.weight_tilt] * 2
            + [0.0, 0.0]
            + [s.weight_posture] * n
            + [s.damping] * n
        )[:, None]
        self._WK = np.empty((22, n))
        self._M = np.empty((6, 6))
        self._JtX = np.empty((n, n))
        self._eye = np.eye(n)
        self._eps_eye6 = _NULLSPACE_DAMPING * np.eye(6)
        self._HG = np.empty((n + 1, n))  # [H; gᵀ] (H is symmetric; g a contiguous row)
        self._P_index = self._P_cols * n + self._P_rows  # flat index of H[row, col] in _HG
        self._Px = np.empty(self._P_index.size)
        self._g = self._HG[n]
        if not np.array_equal(self._A_rows.reshape(n, 5), [[j, 7, 8, 9, 10] for j in range(n)]):
            raise AssertionError("unexpected CSC order of A")  # the fixed pattern of __init__
        self._Ax = np.ones(5 * n)
        self._Ax_cartesian = self._Ax.reshape(n, 5)[:, 1:]  # view: its columns are K[4:8]
        # Bounds: constant except the position-limited joints and the two total limits.
        jl = self.joint_limit
        # Infinite bounds are stored as ±OSQP_INFTY (what OSQP.update would clip them to); the
        # active-row test treats both alike (|bound| ≫ 10 × solver_eps × (1 + |bound|) is false).
        self._infinity = float(self._osqp.constant("OSQP_INFTY"))
        big = self._infinity
        self._lower_f = np.concatenate([-jl.v_max, [-s.max_tilt_rate_rad_s] * 2, [-big] * 2])
        self._upper_f = np.concatenate([jl.v_max, [s.max_tilt_rate_rad_s] * 2, [big] * 2])
        self._limited_joints = [
            (i, float(jl.q_min[i]), float(jl.q_max[i]), float(jl.v_max[i]))
            for i in range(n)
            if math.isfinite(jl.q_min[i]) or math.isfinite(jl.q_max[i])
        ]
        neg_gain = -(s.posture_gain_per_s * self._posture_mask)  # as in _references
        self._posture = list(
            zip(self.q_start.tolist(), neg_gain.tolist(), self._continuous.tolist(), strict=True)
        )
        self._z_start = self.z_start_base.tolist()
        self._p_start = self.p_start_base.tolist()
        self._tool_kinematics = self._fast_tool_kinematics()
        # OSQP.update minus its Python wrapper (np.maximum/minimum against OSQP_INFTY, looked
        # up twice a call, and a cache for derivatives, unused here): ~6 µs a tick. The bounds
        # are clipped already and every buffer is contiguous float64. Public update() if this
        # osqp has no such extension object. (solve() stays public.)
        ext = getattr(self._osqp, "_solver", None)
        fast = all(
            callable(getattr(ext, f, None)) for f in ("update_data_vec", "update_data_mat", "solve")
        )
        self._osqp_ext = ext if fast else None
        self._fused = True

    def _fast_tool_kinematics(self):
        """``q -> (R_base_tool rows, p_base_tool, J)`` as lists, lists, (6, 7) array.

        :meth:`Gen3Kinematics.tool_pose_and_jacobian` without re-validating ``q`` (``update``
        has; ~5 µs a tick): the same Pinocchio calls on the kinematics' public ``model``,
        ``data``, ``tool_frame_id`` and ``calibration.dq``. Checked here against the public
        method (bit for bit, two postures); falls back to it if anything differs.
        """
        kin = self.kinematics

        def public(q):
            pose, J = kin.tool_pose_and_jacobian(q)
            return pose.rotation.tolist(), pose.translation.tolist(), J

        try:
            model, data, frame = kin.model, kin.data, kin.tool_frame_id
            offset = np.array(kin.calibration.dq, dtype=float)
            axes = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

            def fast(q):
                pin.computeJointJacobians(model, data, q + offset)
                pose = pin.updateFramePlacement(model, data, frame)
                J = pin.getFrameJacobian(model, data, frame, axes)
                return pose.rotation.tolist(), pose.translation.tolist(), J

            for q in (self.q_start, self.q_start + 0.1):
                (R_f, p_f, J_f), (R_p, p_p, J_p) = fast(q), public(q)
                if R_f != R_p or p_f != p_p or not np.array_equal(J_f, J_p):
                    return public
        except Exception:
            return public
        return fast

    def _update_fused(self, inp: ControllerInput, axis_norm: float) -> ControllerOutput:
        """:meth:`_update` after validation; ``axis_norm`` = |valve_axis_base| (> 0 if any)."""
        s = self.settings
        q = inp.q.tolist()
        if inp.tool is None:
            R, (p0, p1, p2), J = self._tool_kinematics(inp.q)
        else:
            R_given, p_given, J = inp.tool
            R, (p0, p1, p2) = R_given.tolist(), p_given.tolist()
        (x0, _, z0), (x1, _, z1), (x2, _, z2) = R

        # References (as _references).
        axis = inp.valve_axis_base
        if axis is None:
            w0 = w1 = w2 = 0.0
            tilt_error = math.nan
        else:
            v0, v1, v2 = axis.tolist()
            v0, v1, v2 = v0 / axis_norm, v1 / axis_norm, v2 / axis_norm
            if v0 * z0 + v1 * z1 + v2 * z2 < 0:
                v0, v1, v2 = -v0, -v1, -v2  # an axis is a line; take the sense of z_G
            a0, a1, a2 = z1 * v2 - z2 * v1, z2 * v0 - z0 * v2, z0 * v1 - z1 * v0
            sin = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if sin < _MIN_AXIS_NORM:
                w0 = w1 = w2 = 0.0
            else:
                k = math.atan2(sin, z0 * v0 + z1 * v1 + z2 * v2) / sin
                w0, w1, w2 = a0 * k, a1 * k, a2 * k
            tilt_error = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            k = s.tilt_gain_per_s
            w0, w1, w2 = k * w0, k * w1, k * w2
            norm = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            if norm > s.max_tilt_rate_rad_s:
                k = s.max_tilt_rate_rad_s / norm
                w0, w1, w2 = w0 * k, w1 * k, w2 * k
        force = inp.force_valve_base
        if force is None:
            u0 = u1 = u2 = 0.0
        else:
            f0, f1, f2 = force.tolist()
            fz = f0 * z0 + f1 * z1 + f2 * z2
            k = s.force_gain_m_per_Ns
            u0, u1, u2 = k * (f0 - fz * z0), k * (f1 - fz * z1), k * (f2 - fz * z2)
            norm = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
            if norm > s.max_lateral_speed_m_s:
                k = s.max_lateral_speed_m_s / norm
                u0, u1, u2 = u0 * k, u1 * k, u2 * k
        norm = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if norm > _MIN_AXIS_NORM:
            e0, e1, e2 = w0 / norm, w1 / norm, w2 / norm
        else:
            e0, e1, e2 = x0, x1, x2
        n0, n1, n2 = z1 * e2 - z2 * e1, z2 * e0 - z0 * e2, z0 * e1 - z1 * e0  # e_2 = z_G × e_1

        # Total tilt and shift (as TotalTiltLimit and TotalShiftLimit).
        horizon = s.position_limit_horizon_s
        zs0, zs1, zs2 = self._z_start
        a0, a1, a2 = zs1 * z2 - zs2 * z1, zs2 * z0 - zs0 * z2, zs0 * z1 - zs1 * z0
        sin = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        total_tilt = math.atan2(sin, z0 * zs0 + z1 * zs1 + z2 * zs2)
        if sin < _MIN_AXIS_NORM:
            a0 = a1 = a2 = 0.0
            tilt_upper = self._infinity
        else:
            a0, a1, a2 = a0 / sin, a1 / sin, a2 / sin
            tilt_upper = max(0.0, (s.max_total_tilt_rad - total_tilt) / horizon)
        ps0, ps1, ps2 = self._p_start
        d0, d1, d2 = p0 - ps0, p1 - ps1, p2 - ps2
        total_shift = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if total_shift < _MIN_AXIS_NORM:
            d0 = d1 = d2 = 0.0
            shift_upper = self._infinity
        else:
            d0, d1, d2 = d0 / total_shift, d1 / total_shift, d2 / total_shift
            shift_upper = max(0.0, (s.max_total_shift_m - total_shift) / horizon)

        # Posture target (as _references) and joint bounds (as JointVelocityLimit).
        neg_dq_posture = []
        for q_i, (q_start_i, neg_gain, continuous) in zip(q, self._posture, strict=True):
            error = q_start_i - q_i
            if continuous:
                error = (error + math.pi) % (2.0 * math.pi) - math.pi  # = np.mod (floored)
            neg_dq_posture.append(neg_gain * error)
        lower, upper = self._lower_f, self._upper_f
        for i, q_min, q_max, v_max in self._limited_joints:
            upper[i] = min(v_max, max((q_max - q[i]) / horizon, 0.0))
            lower[i] = max(-v_max, min((q_min - q[i]) / horizon, 0.0))
        upper[9] = tilt_upper
        upper[10] = shift_upper

        # K rows and targets, then [H; gᵀ] and A's data.
        K, M = self._K, self._M
        np.put(self._S, self._S_index, (z0, z1, z2, e0, e1, e2, n0, n1, n2, a0, a1, a2, d0, d1, d2))
        np.matmul(self._S, J, out=self._K_rows)
        np.matmul(J, J.T, out=M)
        np.add(M, self._eps_eye6, out=M)
        _, _, X, info = _dgesv(M, J)  # = np.linalg.solve(M, J) (LAPACK gesv), less overhead
        if info != 0:
            X = np.linalg.solve(M, J)
        np.matmul(J.T, X, out=self._JtX)
        N = np.subtract(self._eye, self._JtX, out=self._K_posture)
        neg_target = self._neg_target
        neg_target[:6] = (
            -s.turn_rate_rad_s if inp.turn else -0.0,
            -u0,
            -u1,
            -u2,
            -(e0 * w0 + e1 * w1 + e2 * w2),
            -(n0 * w0 + n1 * w1 + n2 * w2),
        )
        np.matmul(N, neg_dq_posture, out=neg_target[8:15])
        WK = np.multiply(self._w, self._K_weighted, out=self._WK)
        np.matmul(K.T, WK, out=self._HG)
        np.take(self._HG, self._P_index, out=self._Px)
        np.copyto(self._Ax_cartesian, self._K_cartesian_T)

        try:
            ext = self._osqp_ext
            if ext is None:
                self._osqp.update(Px=self._Px, Ax=self._Ax, q=self._g, l=lower, u=upper)
            else:  # what OSQP.update calls, in its order; nonzero = OSQP error code
                try:
                    code = ext.update_data_vec(q=self._g, l=lower, u=upper)
                    code = code or ext.update_data_mat(
                        P_x=self._Px, P_i=None, A_x=self._Ax, A_i=None
                    )
                except (TypeError, AttributeError):
                    # Another osqp release with other private signatures: use the public
                    # update from now on (same data, a few µs slower).
                    self._osqp_ext = None
                    self._osqp.update(Px=self._Px, Ax=self._Ax, q=self._g, l=lower, u=upper)
                    code = 0
                if code:
                    raise RuntimeError(f"OSQP update failed with code {code}")
            ext = self._osqp_ext  # None if the update just fell back to the public one
            if ext is None:
                result = self._osqp.solve(raise_error=False)
                info, x = result.info, result.x
            else:
                # What OSQP.solve does minus copying every info field into a namespace
                # (~15 µs a tick); the solution and info objects are the extension's own.
                ext.solve()
                info, x = ext.info, ext.solution.x
            iterations, solve_time = int(info.iter), float(info.solve_time)
            solved = info.status_val == _OSQP_SOLVED
            status = "solved" if solved else f"QP {info.status}"
        except Exception as error:
            status = f"QP solver exception: {type(error).__name__}: {error}"
            iterations, solve_time, x = -1, math.nan, None
        diagnostics = {
            "tilt_error_rad": tilt_error,
            "omega_tilt_base": np.array((w0, w1, w2)),
            "v_lateral_base": np.array((u0, u1, u2)),
            "total_tilt_rad": total_tilt,
            "total_shift_m": total_shift,
            "iterations": iterations,
            "solve_time_s": solve_time,
        }
        return self._output(inp, x, status, diagnostics, lower, upper, self._K_cartesian)

    def _solve_osqp(self, H, g, A, lower, upper):
        try:
            self._osqp.update(
                Px=H[self._P_rows, self._P_cols],
                Ax=A[self._A_rows, self._A_cols],
                q=g,
                l=lower,
                u=upper,
            )
            result = self._osqp.solve(raise_error=False)
        except Exception as error:
            return None, f"QP solver exception: {type(error).__name__}: {error}", -1, math.nan
        info = result.info
        status = (
            "solved" if info.status_val == osqp.SolverStatus.OSQP_SOLVED else f"QP {info.status}"
        )
        return np.array(result.x), status, int(info.iter), float(info.solve_time)

    def _solve_qpsolvers(self, H, g, A, lower, upper):
        import qpsolvers

        C = A[N_JOINTS:]
        cl, cu = lower[N_JOINTS:], upper[N_JOINTS:]
        fin_u, fin_l = np.isfinite(cu), np.isfinite(cl)
        G = np.vstack([C[fin_u], -C[fin_l]])
        h = np.concatenate([cu[fin_u], -cl[fin_l]])
        if self._qpsolver in qpsolvers.sparse_solvers:  # hand them CSC (no conversion warning)
            H, G = sp.csc_matrix(H), sp.csc_matrix(G)
        problem = qpsolvers.Problem(
            H, g, G, h, lb=lower[:N_JOINTS].copy(), ub=upper[:N_JOINTS].copy()
        )
        kwargs: dict[str, Any] = {}
        if self._qpsolver == "osqp":
            kwargs = {
                "eps_abs": self.settings.solver_eps,
                "eps_rel": self.settings.solver_eps,
                "max_iter": self.settings.solver_max_iter,
                "polishing": self.settings.osqp_polishing,
            }
        try:
            with warnings.catch_warnings():  # qpsolvers' OSQP wrapper: raise_error notice
                warnings.simplefilter("ignore", PendingDeprecationWarning)
                solution = qpsolvers.solve_problem(
                    problem, solver=self._qpsolver, initvals=self._x_prev, **kwargs
                )
        except Exception as error:
            return None, f"QP solver exception: {type(error).__name__}: {error}", -1, math.nan
        status = "solved" if solution.found else f"QP not solved by {self._qpsolver}"
        solve_time = solution.solve_time if solution.solve_time is not None else math.nan
        return solution.x, status, -1, float(solve_time)


# -- benchmark helper -------------------------------------------------------------------------


def time_controller(n_ticks: int = 2000, backend: str = "osqp", warmup: int = 100) -> dict:
    """Wall time of :meth:`QPAdmittanceController.update` in a closed kinematic loop.

    Scene: nominal Gen3 at ``HOME_Q``, valve axis 3° from z_G, a 5 N lateral force, turning;
    ``q += dq · 1 ms`` after every tick, so the QP changes as it would at 1 kHz. Returns
    ``{"backend", "n_ticks", "median_us", "p90_us", "p99_us", "max_us", "failures"}`` (µs,
    ``time.perf_counter_ns`` around ``update`` only; the garbage collector is paused).
    """
    from align_ctrl.gen3 import HOME_Q

    kin = Gen3Kinematics()
    q = np.array(HOME_Q)
    ctrl = QPAdmittanceController(kin, ControllerSettings(backend=backend), q)
    z = kin.gripper_axis(q)
    R = kin.tool_pose(q).rotation
    z_valve = math.cos(math.radians(3.0)) * z + math.sin(math.radians(3.0)) * R[:, 0]
    force = 5.0 * R[:, 1]
    times = np.empty(n_ticks)
    failures = 0
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for k in range(warmup + n_ticks):
            inp = ControllerInput(t=k * 1e-3, q=q, valve_axis_base=z_valve, force_valve_base=force)
            t0 = time.perf_counter_ns()
            out = ctrl.update(inp)
            elapsed = time.perf_counter_ns() - t0
            if k >= warmup:
                times[k - warmup] = elapsed * 1e-3
                failures += not out.ok
            q = q + out.dq * 1e-3
    finally:
        if gc_was_enabled:
            gc.enable()
    return {
        "backend": backend,
        "n_ticks": n_ticks,
        "median_us": float(np.median(times)),
        "p90_us": float(np.percentile(times, 90)),
        "p99_us": float(np.percentile(times, 99)),
        "max_us": float(np.max(times)),
        "failures": failures,
    }
