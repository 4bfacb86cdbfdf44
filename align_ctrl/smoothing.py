"""Jerk-limited joint references from the controller's velocity commands (Ruckig).

The arm is only ever sent the output of :class:`RuckigSmoother`: position, velocity and
acceleration references that track the controller's velocity target within velocity,
acceleration and jerk limits (``[smoothing]``; Ruckig's velocity interface, re-planned each
tick). That interface does not enforce ``max_velocity``, so targets are clipped here
(:attr:`RuckigSmoother.target_clipped`). A non-finite target or a Ruckig error never raises
from :meth:`~RuckigSmoother.step`: the smoother replans towards zero velocity (else brakes with
its own jerk-limited profile) and says why in :attr:`~RuckigSmoother.status`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig

_RUCKIG_OK = (Result.Working, Result.Finished)
_STOPPED_TOL = 1e-9  # rad/s and rad/s²


def _limit(name: str, raw: ArrayLike, n_dof: int) -> NDArray:
    try:
        arr = np.broadcast_to(np.asarray(raw, dtype=float), (n_dof,)).copy()
    except (TypeError, ValueError):
        raise ValueError(
            f"RuckigSmoother.{name} must be a positive number or {n_dof} of them; got {raw!r}"
        ) from None
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"RuckigSmoother.{name} must be finite and > 0; got {arr.tolist()}")
    return arr


class RuckigSmoother:
    """Velocity-target follower, one ``dt`` (s) a step, for ``n_dof`` joints; the limits (rad/s,
    rad/s², rad/s³) are scalars or (n_dof,). :meth:`reset` before the first :meth:`step`."""

    def __init__(
        self,
        n_dof: int,
        dt: float,
        max_velocity: ArrayLike,
        max_acceleration: ArrayLike,
        max_jerk: ArrayLike,
    ) -> None:
        if not isinstance(n_dof, int) or n_dof < 1:
            raise ValueError(f"RuckigSmoother.n_dof must be an integer >= 1; got {n_dof!r}")
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"RuckigSmoother.dt must be a finite number > 0 (s); got {dt!r}")
        self.n_dof = n_dof
        self.dt = float(dt)
        self._otg = Ruckig(n_dof, self.dt)
        self._inp, self._out = InputParameter(n_dof), OutputParameter(n_dof)
        names = "max_velocity", "max_acceleration", "max_jerk"  # rad/s, rad/s², rad/s³
        for name, raw in zip(names, (max_velocity, max_acceleration, max_jerk), strict=True):
            setattr(self, name, _limit(name, raw, n_dof))
            setattr(self._inp, name, getattr(self, name).tolist())
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.target_acceleration = [0.0] * n_dof
        self._v_max = self.max_velocity.tolist()
        self._q: NDArray[np.float64] | None = None
        self._dq, self._ddq = np.zeros(n_dof), np.zeros(n_dof)
        self.status, self.target_clipped, self.error_count = "not reset", False, 0

    @property
    def q(self) -> NDArray[np.float64]:
        """Current position reference, rad."""
        self._require_reset()
        return self._q.copy()

    @property
    def dq(self) -> NDArray[np.float64]:
        """Current velocity reference, rad/s."""
        return self._dq.copy()

    @property
    def ddq(self) -> NDArray[np.float64]:
        """Current acceleration reference, rad/s²."""
        return self._ddq.copy()

    @property
    def is_stopped(self) -> bool:
        """True when the reference is at rest (|dq| and |ddq| ≤ 1e-9)."""
        return bool(max(np.abs(self._dq).max(), np.abs(self._ddq).max()) <= _STOPPED_TOL)

    def reset(self, q: ArrayLike, dq: ArrayLike | None = None) -> None:
        """Start from measured positions ``q`` (rad) and velocities ``dq`` (rad/s, default 0),
        at zero acceleration. Raises ValueError on non-finite or mis-shaped input."""
        q_arr = np.array(q, dtype=float)
        dq_arr = np.zeros(self.n_dof) if dq is None else np.array(dq, dtype=float)
        for name, arr in (("q", q_arr), ("dq", dq_arr)):
            if arr.shape != (self.n_dof,) or not np.all(np.isfinite(arr)):
                raise ValueError(
                    f"RuckigSmoother.reset: {name} must be {self.n_dof} finite numbers; got {arr}"
                )
        self._q, self._dq, self._ddq = q_arr, dq_arr, np.zeros(self.n_dof)
        self._set_current()
        self.status, self.target_clipped = "reset", False

    def step(self, dq_target: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
        """Advance one ``dt`` towards the joint velocity target (rad/s): ``(q_ref, dq_ref,
        ddq_ref)`` (rad, rad/s, rad/s²). Never raises after :meth:`reset`."""
        self._require_reset()
        # Plain floats: NumPy's per-call cost dwarfs 7 comparisons.
        try:
            target = np.asarray(dq_target, dtype=float)
            values = target.tolist() if target.shape == (self.n_dof,) else None
        except (TypeError, ValueError):
            values = None
        if values is None or not all(map(math.isfinite, values)):
            return self._brake(f"invalid target {dq_target!r}: stopping")
        clipped = [max(-v_max, min(v, v_max)) for v, v_max in zip(values, self._v_max, strict=True)]
        self.target_clipped = clipped != values
        error = self._ruckig_step(clipped)
        if error is not None:
            return self._brake(f"ruckig failed ({error}): stopping")
        self.status = "ok (target clipped to max_velocity)" if self.target_clipped else "ok"
        return self._q, self._dq, self._ddq  # fresh arrays every step: safe to hand out

    def stop_step(self) -> tuple[NDArray, NDArray, NDArray]:
        """One ``dt`` of a smooth, limit-respecting stop (target velocity zero)."""
        return self.step(np.zeros(self.n_dof))

    def _require_reset(self) -> None:
        if self._q is None:
            raise RuntimeError("RuckigSmoother: call reset(q) before step()")

    def _set_current(self) -> None:
        self._inp.current_position = self._q.tolist()
        self._inp.current_velocity = self._dq.tolist()
        self._inp.current_acceleration = self._ddq.tolist()

    def _state(self) -> tuple[NDArray, NDArray, NDArray]:
        return self._q.copy(), self._dq.copy(), self._ddq.copy()

    def _ruckig_step(self, target: list[float] | NDArray[np.float64]) -> str | None:
        """Plan from the current reference to ``target`` and advance; an error text or None."""
        self._inp.target_velocity = target if isinstance(target, list) else target.tolist()
        text = None
        try:
            result = self._otg.update(self._inp, self._out)
        except Exception as error:  # RuckigError on invalid input; never let it out
            result, text = None, f"{type(error).__name__}: {error}".strip()
        if result not in _RUCKIG_OK:
            self.error_count += 1
            self._set_current()  # the input may hold a half-updated state
            return text or f"result {result}"
        out = self._out
        self._q = np.array(out.new_position)
        self._dq = np.array(out.new_velocity)
        self._ddq = np.array(out.new_acceleration)
        out.pass_to_input(self._inp)
        return None

    def _brake(self, reason: str) -> tuple[NDArray, NDArray, NDArray]:
        """Decelerate to rest: Ruckig towards zero velocity, else a local jerk-limited brake."""
        self.status = reason
        error = self._ruckig_step(np.zeros(self.n_dof))
        if error is None:
            return self._state()
        self.status = f"{reason}; ruckig stop failed too ({error}): local brake"
        dt, j, a_max = self.dt, self.max_jerk, self.max_acceleration
        v, a = self._dq, self._ddq
        # Jerk-limited regulator towards 0: aim at the velocity reached if a ramped to zero,
        # follow the braking curve a² = 2 j' |v| (j' = j/4: trackable in discrete time), snap
        # to rest within one step of it (|a| ≤ j dt: the snap respects the jerk limit).
        j_curve = 0.25 * j
        v_stop = v + a * np.abs(a) / (2.0 * j_curve)
        a_goal = -np.sign(v_stop) * np.minimum(a_max, np.sqrt(2.0 * j_curve * np.abs(v_stop)))
        a_new = np.clip(a + np.clip(a_goal - a, -j * dt, j * dt), -a_max, a_max)
        v_new = v + 0.5 * (a + a_new) * dt
        at_rest = (np.abs(v_new) <= 0.5 * j * dt * dt) & (np.abs(a_new) <= j * dt)
        v_new = np.where(at_rest, 0.0, v_new)
        a_new = np.where(at_rest, 0.0, a_new)
        self._q = self._q + 0.5 * (v + v_new) * dt
        self._dq, self._ddq = v_new, a_new
        self._set_current()
        return self._state()
