"""QP admittance controller: turn the valve, tilt and shift the gripper to cancel misalignment.

One tick maps the measured joints ``q`` (rad), the estimated valve axis and the measured contact
force to a joint velocity command ``dq`` (rad/s) by solving a QP in ``dq`` (:mod:`align_ctrl.qp`)
summed from tasks (:mod:`align_ctrl.tasks`) and limits (:mod:`align_ctrl.limits`), solved by
:mod:`align_ctrl.qp_backend`. :meth:`QPAdmittanceController.update` never raises on bad data or
solver failure: it returns ``ok=False``, a zero velocity and the reason.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.kinematics import N_JOINTS, Gen3Kinematics
from align_ctrl.limits import JointVelocityLimit, TiltRateLimit, TotalShiftLimit, TotalTiltLimit
from align_ctrl.qp import (
    BoxLimit,
    QPComposer,
    Task,
    Tick,
    ToolState,
    TwistLimit,
    fast_tool_kinematics,
)
from align_ctrl.qp_backend import QPData, QPSolution, make_backend
from align_ctrl.tasks import (
    DampingTask,
    LateralLaw,
    PostureTask,
    TiltTask,
    TranslationTask,
    TurnTask,
)
from align_ctrl.tilt import TiltLaw
from align_ctrl.vec3 import MIN_AXIS_NORM


@dataclass(frozen=True)
class ControllerSettings:
    """Controller tuning, built (meanings, units, bounds) by config.ControllerConfig.to_settings."""

    turn_rate_rad_s: float
    tilt_gain_per_s: float
    tilt_integral_gain_per_s2: float
    tilt_integral_zone_rad: float
    max_tilt_rate_rad_s: float
    max_total_tilt_rad: float
    force_gain_m_per_Ns: float
    arm_joint_compliance_rad_per_Nm: float
    contact_lateral_stiffness_N_per_m: float
    max_lateral_speed_m_s: float
    max_total_shift_m: float
    posture_gain_per_s: float
    posture_joints: tuple[bool, ...]
    position_limit_horizon_s: float
    velocity_scale: float
    weight_turn: float
    weight_tilt: float
    weight_translation: float
    weight_posture: float
    damping: float
    backend: str
    solver_eps: float
    solver_max_iter: int
    osqp_polishing: bool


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


_INPUT_VECTORS = {"q": N_JOINTS, "valve_axis_base": 3, "force_valve_base": 3, "tilt_rate_base": 3}


@dataclass(frozen=True)
class ControllerInput:
    """One tick of controller input, base axes. Shapes are checked here; values (NaN) in ``update``.

    ``force_valve_base`` is the contact force f_V in the paper's convention: ``f_V = −2 k p_G``
    (docs/model.md §3-4), from the gripper centre towards the valve centre; the grasp centre
    moves along ``+P⊥ f_V``. ``tool`` is ``(R_base_tool, p_base_tool, J_tool)`` already computed
    at ``q`` with the controller's kinematics (LOCAL_WORLD_ALIGNED J (6, 7)), so that forward
    kinematics runs once a tick; it is not checked against ``q``.
    """

    t: float  # s
    q: ArrayLike  # measured joint positions (7,), rad
    valve_axis_base: ArrayLike | None = None  # estimated z_V (3,), any length or sense; None: hold
    force_valve_base: ArrayLike | None = None  # f_V (3,), N; None: no lateral correction
    turn: bool = True  # turn the valve (False: hold the rotation about z_G)
    tool: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = None
    # A demanded tilt rate (3,), rad/s, instead of a valve axis: its part ⊥ z_G, clipped, is the
    # tilt task's target (the baselines).
    tilt_rate_base: ArrayLike | None = None
    turn_rate_scale: float = 1.0  # fraction of turn_rate_rad_s, in [0, 1] (the torque governor)

    def __post_init__(self) -> None:
        if not (0.0 <= self.turn_rate_scale <= 1.0):
            raise ValueError(
                f"ControllerInput.turn_rate_scale must be in [0, 1]; got {self.turn_rate_scale!r}"
            )
        for name, size in _INPUT_VECTORS.items():
            object.__setattr__(self, name, _vector(name, getattr(self, name), size))
        if self.tilt_rate_base is not None and self.valve_axis_base is not None:
            raise ValueError(
                "ControllerInput: give valve_axis_base (the tilt law chases it) or "
                "tilt_rate_base (a demanded tilt rate), not both"
            )


def _nan3() -> NDArray[np.float64]:
    return np.full(3, np.nan)


@dataclass(frozen=True)
class ControllerDiagnostics:
    """What the controller computed this tick (NaN where it did not get that far), base axes."""

    tilt_error_rad: float = math.nan  # ∠(z_G, valve axis), NaN without an axis
    omega_tilt_base: NDArray[np.float64] = field(default_factory=_nan3)  # commanded tilt, rad/s
    v_lateral_base: NDArray[np.float64] = field(default_factory=_nan3)  # grasp centre's, m/s
    # The lateral law's rotation, rad/s (⊥ z_G; zero on a rigid arm).
    omega_lateral_base: NDArray[np.float64] = field(default_factory=_nan3)
    total_tilt_rad: float = math.nan  # ∠(z_G, its start value)
    total_shift_m: float = math.nan  # distance of the tool origin from its start position
    iterations: int = -1  # solver iterations (−1 when the backend does not report them)
    solve_time_s: float = math.nan  # backend-reported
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
    """One tick of output: joint velocity command ``dq`` (rad/s, (7,)) at ``t`` (s); ``ok``
    False: ``dq`` is the safe zero and ``status`` says why (else ``"solved"``)."""

    t: float
    dq: NDArray[np.float64]
    ok: bool
    status: str
    diagnostics: ControllerDiagnostics


def _first(pieces: list, kind: type):
    """The first of ``pieces`` that is a ``kind``, or None."""
    return next((piece for piece in pieces if isinstance(piece, kind)), None)


def default_tasks(
    settings: ControllerSettings, kinematics: Gen3Kinematics, q_start: NDArray[np.float64]
) -> list[Task]:
    """Turn, tilt, translation, posture (towards ``q_start``) and damping, as ``settings``
    describe them (the tilt and translation tasks share the lateral law)."""
    s = settings
    gains = s.tilt_gain_per_s, s.tilt_integral_gain_per_s2, s.tilt_integral_zone_rad
    tilt = TiltLaw(*gains, s.max_tilt_rate_rad_s)
    compliance, stiffness = s.arm_joint_compliance_rad_per_Nm, s.contact_lateral_stiffness_N_per_m
    lateral = LateralLaw(s.force_gain_m_per_Ns, compliance, stiffness, s.max_lateral_speed_m_s)
    posture_gains = s.posture_gain_per_s * np.array(s.posture_joints, dtype=float)
    return [
        TurnTask(s.weight_turn, s.turn_rate_rad_s),
        TiltTask(s.weight_tilt, tilt, lateral),
        TranslationTask(s.weight_translation, lateral),
        PostureTask(s.weight_posture, q_start, posture_gains, kinematics.continuous),
        DampingTask(s.damping),
    ]


def default_limits(
    settings: ControllerSettings, kinematics: Gen3Kinematics, start: ToolState, tasks: list[Task]
) -> list[BoxLimit | TwistLimit]:
    """The joint box, the tilt rate (about the axes of the tilt task's law, if ``tasks`` has
    one) and the total tilt and shift from ``start``, as ``settings`` describe them."""
    s, T = settings, settings.position_limit_horizon_s
    limits: list[BoxLimit | TwistLimit] = [JointVelocityLimit(kinematics, s.velocity_scale, T)]
    tilt = _first(tasks, TiltTask)
    if tilt is not None:
        limits.append(TiltRateLimit(s.max_tilt_rate_rad_s, tilt.law))
    limits.append(TotalTiltLimit(np.array(start.z_gripper_base), s.max_total_tilt_rad, T))
    limits.append(TotalShiftLimit(np.array(start.p_base_tool), s.max_total_shift_m, T))
    return limits


class QPAdmittanceController:
    """The admittance QP over ``tasks`` and ``limits`` (default: :func:`default_tasks`,
    :func:`default_limits`; stateful, one list per controller), one solve per :meth:`update`.
    One instance per thread (it owns the kinematics workspace and the solver)."""

    def __init__(
        self,
        kinematics: Gen3Kinematics,
        settings: ControllerSettings,
        q_start: ArrayLike,
        tasks: list[Task] | None = None,
        limits: list[BoxLimit | TwistLimit] | None = None,
    ) -> None:
        if not isinstance(settings, ControllerSettings):
            raise TypeError(
                "QPAdmittanceController needs ControllerSettings, e.g. "
                f"align_ctrl.configure.controller_settings(config); got {type(settings).__name__}"
            )
        self.kinematics = kinematics
        self.settings = s = settings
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
        self.tasks = default_tasks(s, kinematics, q0) if tasks is None else list(tasks)
        if limits is None:
            limits = default_limits(s, kinematics, start, self.tasks)
        self.limits = list(limits)
        self.composer = QPComposer(self.tasks, self.limits)
        kinds = TiltTask, TranslationTask, TotalTiltLimit, TotalShiftLimit  # what is reported
        self._reporters = [_first([*self.tasks, *self.limits], kind) for kind in kinds]
        self.tool_kinematics = fast_tool_kinematics(kinematics, (q0, q0 + 0.1))  # q -> (J, R, p)
        self.last_output: ControllerOutput | None = None
        qp = self.composer.compose(Tick.at(start, turn=False))
        self.backend = make_backend(
            s.backend, qp, eps=s.solver_eps, max_iter=s.solver_max_iter, polishing=s.osqp_polishing
        )

    def update(self, inp: ControllerInput) -> ControllerOutput:
        """One tick: joint velocity command for ``inp``. Never raises; O(1)."""
        try:
            out = self._update(inp)
        except Exception as error:  # the 1 kHz loop must get a command whatever happens
            out = self._fallback(inp, f"controller exception: {type(error).__name__}: {error}")
        self.last_output = out
        return out

    def _fallback(
        self, inp: ControllerInput, reason: str, diagnostics: ControllerDiagnostics | None = None
    ) -> ControllerOutput:
        with contextlib.suppress(Exception):  # a failed solve must not seed the next one
            self.backend.reset_warm_start()
        t = float(inp.t) if isinstance(inp, ControllerInput) else math.nan
        diagnostics = diagnostics or ControllerDiagnostics()
        return ControllerOutput(t, np.zeros(N_JOINTS), False, reason, diagnostics)

    def _update(self, inp: ControllerInput) -> ControllerOutput:
        if not isinstance(inp, ControllerInput):
            return self._fallback(inp, f"invalid input type {type(inp).__name__}")
        # A NaN or ±inf anywhere in a vector makes its squared norm non-finite.
        for name in _INPUT_VECTORS:
            vector = getattr(inp, name)
            if vector is not None and not math.isfinite(vector @ vector):
                return self._fallback(inp, f"non-finite input: {name}")
        q, axis = inp.q, inp.valve_axis_base
        if axis is not None and not math.sqrt(axis @ axis) > MIN_AXIS_NORM:
            return self._fallback(inp, "invalid input: valve_axis_base has zero length")
        if not math.isfinite(inp.t):
            return self._fallback(inp, "non-finite input: t")
        if inp.tool is None:
            state = ToolState(q, *self.tool_kinematics(q))
        else:
            R, p, J = inp.tool
            state = ToolState(q, J, R, p)
        inputs = axis, inp.force_valve_base, inp.tilt_rate_base, bool(inp.turn), inp.turn_rate_scale
        tick = Tick.at(state, inp.t, *inputs)
        qp = self.composer.compose(tick)
        return self._output(inp, self.backend.solve(qp), tick, qp)

    def _diagnostics(
        self, tick: Tick, solution: QPSolution, activity: tuple | None = None
    ) -> ControllerDiagnostics:
        tilt, translation, tilt_limit, shift_limit = self._reporters
        nan3 = (math.nan,) * 3
        omega_tilt, tilt_error = nan3, math.nan
        if tilt is not None:
            omega_tilt, _, tilt_error = tilt.law.at(tick)
        v_lateral, omega_lateral = (nan3, nan3) if translation is None else translation.law.at(tick)
        # Positional, in field order: this runs every tick.
        return ControllerDiagnostics(
            tilt_error,
            np.array(omega_tilt),
            np.array(v_lateral),
            np.array(omega_lateral),
            math.nan if tilt_limit is None else tilt_limit.amount,  # as measured by compose
            math.nan if shift_limit is None else shift_limit.amount,
            solution.iterations,
            solution.solve_time_s,
            activity,
        )

    def _output(
        self, inp: ControllerInput, solution: QPSolution, tick: Tick, qp: QPData
    ) -> ControllerOutput:
        """The command from ``solution`` of ``qp`` (``l ≤ [I; C] dq ≤ u``), or the fallback."""
        x = solution.x
        if solution.status != "solved":
            return self._fallback(inp, solution.status, self._diagnostics(tick, solution))
        if x is None or not math.isfinite(float(x @ x)):
            reason = "solver returned a non-finite solution"
            return self._fallback(inp, reason, self._diagnostics(tick, solution))
        # Solver tolerance (~eps) may leave the joint box by a hair: clip onto it.
        box_lower, box_upper = self.composer.box_bounds
        dq = np.maximum(x, box_lower)
        np.minimum(dq, box_upper, out=dq)  # = np.clip
        # A dq (the identity rows' is dq) and the bounds, copied: the buffers are reused.
        lower, upper = self.composer.bounds_copy()
        tolerance = 10.0 * self.settings.solver_eps
        activity = (self.composer.row_names, (dq, qp.C @ dq), lower, upper, tolerance)
        diagnostics = self._diagnostics(tick, solution, activity)
        return ControllerOutput(float(inp.t), dq, True, "solved", diagnostics)
