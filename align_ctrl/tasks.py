"""The controller's tasks: cost terms ``w ‖C dq − v‖²`` that compute their own targets.

``z_G`` = gripper axis, ``[v; ω] = J dq`` the tool twist in base axes.

* :class:`TurnTask`        ``z_Gᵀ ω = turn_rate`` (rad/s, right-handed about z_G).
* :class:`TiltTask`        ``e_iᵀ ω = e_iᵀ (ω_tilt + ω_lateral)`` for the two axes e_i ⊥ z_G:
  the tilt law's rate (:class:`align_ctrl.tilt.TiltLaw`) plus the lateral law's rotation.
* :class:`TranslationTask` ``v = v_lateral``: the lateral force law (:class:`LateralLaw`),
  zero along z_G (the grasp is held along the axis).
* :class:`PostureTask`     ``N dq = N k_p (q_start − q)`` with the damped null-space projector
  ``N`` of ``J``, so it never competes with the tasks above.
* :class:`DampingTask`     Tikhonov ``λ ‖dq‖²``.

Sign of the lateral force: :class:`align_ctrl.controller.ControllerInput`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dgesv

from align_ctrl.kinematics import N_JOINTS
from align_ctrl.qp import LINEAR, JointTask, Tick, TwistTask
from align_ctrl.tilt import TiltLaw
from align_ctrl.vec3 import Vec3, perp

_NULLSPACE_DAMPING = 1e-8  # (m/s or rad/s)² per (rad/s)²: regularises N near singularities
_E_XYZ = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)  # the x, y, z directions, flat
_ZERO = (0.0, 0.0, 0.0)


class LateralLaw:
    """The lateral force law on the compliant arm; :meth:`at` evaluates it once per tick.

    ``v = k P⊥ (I + K_c J_v K_j⁻¹ J_vᵀ) P⊥ f_V`` and ``ω = k K_c P⊥ J_ω K_j⁻¹ J_vᵀ P⊥ f_V``
    (``K_j⁻¹`` the joint compliance, ``K_c`` the grasp's lateral stiffness), ``k = k_f`` clipped
    so that ``|v| ≤ max_speed``; zero without a force. Quasi-statically the commanded twist
    ``(I + C6 K6) [v_d; 0]`` realises the pure shift ``v_d = k_f P⊥ f_V`` on the compliant arm;
    without the ω part the shift's force rotates the gripper and the tilt law fights it
    (docs/controller.md). The rotation about z_G is left out: the grasp does not resist it.
    """

    def __init__(
        self, force_gain: float, joint_compliance: float, contact_stiffness: float, max_speed: float
    ) -> None:
        self.force_gain, self.joint_compliance = force_gain, joint_compliance
        self.contact_stiffness, self.max_speed = contact_stiffness, max_speed
        self._tick, self._twist = None, (_ZERO, _ZERO)

    def at(self, tick: Tick) -> tuple[Vec3, Vec3]:
        """``(v_lateral, ω_lateral)`` of this tick, m/s and rad/s, base axes."""
        if tick is not self._tick:
            self._twist = self._evaluate(tick.z, tick.force, tick.state.J)
            self._tick = tick
        return self._twist

    def _evaluate(
        self, z: Vec3, force: NDArray[np.float64] | None, J: NDArray[np.float64]
    ) -> tuple[Vec3, Vec3]:
        if force is None:
            return _ZERO, _ZERO
        f0, f1, f2 = f = perp(force.tolist(), z)  # P⊥ f_V
        w0 = w1 = w2 = 0.0
        if self.joint_compliance > 0.0:
            # The arm's share of a commanded shift made up, the rotation it would give cancelled.
            scale = self.contact_stiffness * self.joint_compliance
            g0, g1, g2, w0, w1, w2 = (J @ (J[:3].T @ np.array(f))).tolist()
            f0, f1, f2 = perp((f0 + scale * g0, f1 + scale * g1, f2 + scale * g2), z)
            w0, w1, w2 = perp((w0, w1, w2), z)
            w0, w1, w2 = scale * w0, scale * w1, scale * w2
        k = self.force_gain
        speed = k * math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        if speed > self.max_speed:
            k *= self.max_speed / speed
        return (k * f0, k * f1, k * f2), (k * w0, k * w1, k * w2)


class TurnTask(TwistTask):
    """``z_Gᵀ ω = turn_rate × turn_rate_scale`` while turning, else 0: the tool turns about
    its own axis (rad/s)."""

    n_rows = 1

    def __init__(self, weight: float, turn_rate_rad_s: float) -> None:
        super().__init__(weight)
        self.turn_rate_rad_s = turn_rate_rad_s

    def directions(self, tick):
        return tick.z, (self.turn_rate_rad_s * tick.turn_rate_scale if tick.turn else 0.0,)


class TiltTask(TwistTask):
    """``e_iᵀ ω = e_iᵀ (ω_tilt + ω_lateral)``: the two components of ω perpendicular to z_G
    (rad/s): the tilt law's rate plus the rotation the lateral law commands with its shift."""

    n_rows = 2

    def __init__(self, weight: float, law: TiltLaw, lateral: LateralLaw) -> None:
        super().__init__(weight)
        self.law, self.lateral = law, lateral

    def directions(self, tick):
        (w0, w1, w2), (e1, e2), _ = self.law.at(tick)
        l0, l1, l2 = self.lateral.at(tick)[1]
        w0, w1, w2 = w0 + l0, w1 + l1, w2 + l2
        targets = (e1[0] * w0 + e1[1] * w1 + e1[2] * w2, e2[0] * w0 + e2[1] * w1 + e2[2] * w2)
        return e1 + e2, targets


class TranslationTask(TwistTask):
    """``v = v_lateral``: lateral velocity of the tool origin, zero along z_G (m/s)."""

    part = LINEAR
    n_rows = 3

    def __init__(self, weight: float, law: LateralLaw) -> None:
        super().__init__(weight)
        self.law = law

    def directions(self, tick):
        return _E_XYZ, self.law.at(tick)[0]


class PostureTask(JointTask):
    """``w ‖N (dq − dq_posture)‖²``, ``N = I − Jᵀ (J Jᵀ + εI)⁻¹ J`` the damped null space of J
    (motions the other tasks do not see); ``dq_posture = k_p (q_start − q)`` (``gains`` k_p,
    1/s, 0: not pulled; ``continuous`` joints' errors wrapped to [−π, π))."""

    n_rows = N_JOINTS

    def __init__(self, weight: float, q_start, gains, continuous) -> None:
        super().__init__(weight)
        columns = q_start.tolist(), gains.tolist(), continuous.tolist()
        joints = zip(range(N_JOINTS), *columns, strict=True)  # (joint, q_start, gain, continuous)
        self._pulled = [joint for joint in joints if joint[2] != 0.0]
        self._I, self._eps_I6 = np.eye(N_JOINTS), _NULLSPACE_DAMPING * np.eye(6)
        self._M, self._JtX = np.empty((6, 6)), np.empty((N_JOINTS, N_JOINTS))  # workspaces

    def velocity(self, q: NDArray[np.float64]) -> list[float]:
        """``dq_posture`` at ``q``, rad/s."""
        q = q.tolist()
        out = [0.0] * N_JOINTS
        for i, q_start_i, gain, continuous in self._pulled:
            error = q_start_i - q[i]
            if continuous:
                error = (error + math.pi) % (2.0 * math.pi) - math.pi  # = np.mod (floored)
            out[i] = gain * error
        return out

    def fill(self, tick, rows, target):
        J = tick.state.J
        M = np.matmul(J, J.T, out=self._M)
        np.add(M, self._eps_I6, out=M)
        _, _, X, info = dgesv(M, J)  # = np.linalg.solve(M, J) (LAPACK gesv), cheaper
        if info != 0:
            X = np.linalg.solve(M, J)
        np.subtract(self._I, np.matmul(J.T, X, out=self._JtX), out=rows)
        np.matmul(rows, self.velocity(tick.state.q), out=target)


class DampingTask(JointTask):
    """Tikhonov regularisation ``λ ‖dq‖²`` (λ in 1/(rad/s)²): rows I, targets 0."""

    n_rows = N_JOINTS

    def prepare(self, rows, target):
        rows[:] = np.eye(N_JOINTS)

    def fill(self, tick, rows, target):
        pass  # constant
