"""Online misalignment estimator from the reaction torque loop (docs/estimator.md).

The τ_x-τ_y loop is π-periodic in the gripper angle θ, so each sample updates the sufficient
statistics of a linear least-squares problem in the span of ``1, cos 2hθ, sin 2hθ`` (plus the
first-order regressors of the gripper's own tilt Δn) in O(1); a Gauss–Newton refit of
``p = (m = K n0, K, b_x, b_y)`` to those statistics is then the exact nonlinear fit of the
contact model to every sample. K is learnt only from tilt motion above the z_G noise
(``k_learning_snr``), never from the loop shape. The parts, each owning its state:
:mod:`~align_ctrl.estimator_statistics`, :mod:`~align_ctrl.estimator_fit`,
:mod:`~align_ctrl.estimator_monitor` and :mod:`~align_ctrl.refit_worker`.

Frames: wrench and n in the sensor/valve frame {V}; ``z_gripper_base`` and the valve axis in
the robot base frame; ``R_base_sensor`` is the nominal mounting of the sensor.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.estimator_fit import FitState, LoopFit, direction_and_magnitude_std
from align_ctrl.estimator_monitor import ResidualMonitor
from align_ctrl.estimator_settings import EstimatorSettings as EstimatorSettings
from align_ctrl.estimator_statistics import SufficientStatistics, TiltTracker, regressors
from align_ctrl.model import ValveContact
from align_ctrl.refit_worker import RefitScheduler
from align_ctrl.refit_worker import refit_worker_available as refit_worker_available


def _floats(values) -> list[float]:
    """``values`` as a list of Python floats (an ndarray's ``tolist`` is the fast case)."""
    if type(values) is np.ndarray and values.dtype == np.float64:
        return values.tolist()
    return [float(v) for v in values]


def _parse(sample: WrenchSample) -> tuple[list[float], float, float, list[float] | None] | None:
    """The sample's wrench, θ, t and z_G as floats; None when malformed or not finite."""
    try:
        values = _floats(sample.wrench_sensor)
        theta, t = float(sample.theta), float(sample.t)
        z = sample.z_gripper_base
        valid = len(values) == 6 and all(map(math.isfinite, values))
        valid = valid and math.isfinite(theta) and math.isfinite(t)
        if valid and z is not None:
            z = _floats(z)
            valid = len(z) == 3 and all(map(math.isfinite, z)) and z[2] != 0.0
    except (TypeError, ValueError):
        return None
    return (values, theta, t, z) if valid else None


@dataclass(frozen=True)
class WrenchSample:
    """One input sample: time (s), the wrench (fx..tz, N and N·m, {V}), the unwrapped contact
    angle θ (eq. 4, rad) and the gripper axis from the calibrated FK (base, unit; None: Δn = 0)."""

    t: float
    wrench_sensor: ArrayLike
    theta: float
    z_gripper_base: ArrayLike | None = None


@dataclass(frozen=True)
class MisalignmentEstimate:
    """Output of :meth:`TangencyEstimator.estimate`: ``n_valve`` the current misalignment in {V}
    (after the gripper's own tilt since the reference ``n_reference_valve``), ``n_cov`` its
    covariance, ``torque_scale_Nm`` K; ``valve_axis_base`` None without z_G input."""

    t: float
    samples: int
    ready: bool
    n_valve: NDArray[np.float64]
    n_cov: NDArray[np.float64]
    n_reference_valve: NDArray[np.float64]
    direction_std_rad: float
    magnitude_std: float
    bias_torque_xy_Nm: NDArray[np.float64]
    bias_torque_xy_std_Nm: NDArray[np.float64]
    torque_scale_Nm: float
    torque_scale_std_Nm: float
    k_observable: bool
    noise_std_Nm: float
    turns_observed: float
    valve_axis_base: NDArray[np.float64] | None
    alarm: bool
    alarm_reason: str

    @property
    def direction_rad(self) -> float:
        return math.atan2(self.n_valve[1], self.n_valve[0])

    @property
    def magnitude(self) -> float:
        return float(np.hypot(*self.n_valve))

    @property
    def tilt_rad(self) -> float:
        """Angle between the gripper and valve axes, rad."""
        return math.atan(self.magnitude)


class TangencyEstimator:
    """Streaming estimator of the gripper-valve misalignment: ``update`` costs O(1) and never
    raises (an invalid sample or a residual alarm sets ``alarm`` and freezes the statistics
    until ``reset()``); ``estimate()`` refits first when samples arrived since."""

    def __init__(
        self,
        settings: EstimatorSettings,
        *,
        model: ValveContact,
        R_base_sensor: ArrayLike | None = None,
    ) -> None:
        if not isinstance(settings, EstimatorSettings):
            raise TypeError(
                f"TangencyEstimator(settings) needs EstimatorSettings, got {type(settings)}"
                " (e.g. align_ctrl.configure.estimator_settings(config))"
            )
        if not isinstance(model, ValveContact):
            raise TypeError(
                f"TangencyEstimator(model=) needs a ValveContact, got {type(model)}"
                " (e.g. align_ctrl.configure.valve_contact(config.contact))"
            )
        self.model = model
        self.settings = s = settings
        R = np.eye(3) if R_base_sensor is None else np.asarray(R_base_sensor, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
            raise ValueError("R_base_sensor must be a 3 × 3 rotation matrix")
        self.R_base_sensor = R
        self.loop_fit = loop = LoopFit(model, s)
        self.statistics = SufficientStatistics(loop.n_basis, loop.n_base, s.forgetting_time_s)
        self.tilt = TiltTracker(R, s.tilt_filter_s, s.forgetting_time_s)
        self.fit = FitState(loop, s)
        self.monitor = ResidualMonitor(s)
        self.refits = RefitScheduler(loop.fit, loop.n_basis, loop.n_parameters, loop.pieces, s)
        self.reset()

    @property
    def refit_in_worker(self) -> bool:
        return self.refits.in_worker

    @property
    def refits_in_worker(self) -> int:
        return self.refits.refits_in_worker

    def close(self) -> None:
        """Stop the refit worker, if any (idempotent; later refits run in process)."""
        self.refits.close()

    def reset(self) -> None:
        """Forget all data (keeps settings, model and mounting)."""
        for part in (self.statistics, self.tilt, self.fit, self.monitor, self.refits):
            part.reset()
        self._alarm, self._alarm_reason = False, ""
        self._latest: MisalignmentEstimate | None = None
        self._latest_stamp: tuple[int, bool] = (-1, False)

    def _raise_alarm(self, reason: str) -> None:
        if not self._alarm:
            self._alarm, self._alarm_reason = True, reason

    def update(self, sample: WrenchSample) -> None:
        """Add one sample. Never raises for bad data: it raises the alarm instead."""
        if self._alarm:
            return
        parsed = _parse(sample)
        if parsed is None:
            self._raise_alarm(f"invalid sample at t = {sample.t!r}: non-finite or malformed")
            return
        values, theta, t, z = parsed
        statistics, fit = self.statistics, self.fit
        dn = self.tilt.change(z, t, statistics.t)
        h = regressors(theta, *dn, self.loop_fit.H, self.loop_fit.turn_harmonic)
        tx, ty = values[3], values[4]
        self.monitor.hold_peak(math.hypot(tx - fit.p[3], ty - fit.p[4]), t, statistics.t)
        if fit.ready and self._misfit(h, values, t):
            return
        t_prev = statistics.add(h, tx, ty, theta, t)
        counts = z is not None and (fit.ready or not self.settings.k_learning_after_ready)
        self.tilt.accept(dn, counts, t_prev, t)
        self.refits.sample(self._refit)

    def _misfit(self, h: list[float], values: list[float], t: float) -> bool:
        """Whether the residual monitor rejects the sample (then the alarm is raised)."""
        fit = self.fit
        px, py = fit.predict(h)
        bx, by = fit.p[3], fit.p[4]
        count = self.statistics.count
        residual, loop = (values[3] - px, values[4] - py), (px - bx, py - by)
        verdict = self.monitor.check(count, residual, loop, values[5], fit.k_std, self.tilt)
        if verdict is None:
            return False
        first = self.statistics.t_first
        elapsed = 0.0 if first is None else t - first  # a first sample at t = 0 counts too
        self._raise_alarm(self.monitor.diagnose(elapsed, *verdict))
        return True

    def _refit(self) -> Generator[None, None, None]:
        """One refit, one piece per ``yield``: the first folds the statistics in, re-anchors Δn
        (keeping its first-order error small) and states the problem; only the last publishes."""
        self.statistics.flush()
        moved = self.tilt.reanchor()
        if moved is not None:
            self.statistics.reanchor(*moved)
            self.fit.reanchor(*moved)
        if self.statistics.count < 4:
            self.fit.solves += 1
            return
        problem = self.fit.problem(self.statistics, self.tilt.rms())
        result = yield from self.refits.solve(problem)
        if self.fit.ready:
            self.monitor.hold(self.statistics.count, self.fit.k_std, self.tilt)
        ready_now = self.fit.publish(result, self.statistics.turns)
        self.monitor.set_noise(self.fit.noise)
        if ready_now and self.settings.k_learning_after_ready:
            # Tilt so far is the arm's compliance answering the loop torque: no information on K.
            self.tilt.restart_origin()

    def estimate(self) -> MisalignmentEstimate:
        """The current estimate (refits first when samples arrived since the last fit)."""
        if self.refits.dirty and not self._alarm:
            self.refits.run(self._refit)
        return self._build_estimate()

    def latest(self) -> MisalignmentEstimate:
        """The estimate of the last periodic refit, without refitting (a 1 kHz loop's read)."""
        stamp = (self.fit.solves, self._alarm)
        if self._latest is None or self._latest_stamp != stamp:
            self._latest = self._build_estimate()
            self._latest_stamp = stamp
        return self._latest

    def _build_estimate(self) -> MisalignmentEstimate:
        fit, statistics = self.fit, self.statistics
        n0, cov = fit.n_and_cov()
        n_now = n0 + np.array(self.tilt.dn)
        direction_std, magnitude_std = direction_and_magnitude_std(n_now, cov)
        k_std = math.sqrt(max(float(fit.P[2, 2]), 0.0))
        prior_k_std = self.settings.torque_scale_rel_std * self.loop_fit.K0
        return MisalignmentEstimate(
            t=statistics.t,
            samples=statistics.count,
            ready=fit.ready and not self._alarm,
            n_valve=n_now,
            n_cov=cov,
            n_reference_valve=n0,
            direction_std_rad=direction_std,
            magnitude_std=magnitude_std,
            bias_torque_xy_Nm=fit.p[3:5].copy(),
            bias_torque_xy_std_Nm=np.sqrt(np.diag(fit.P)[3:5]),
            torque_scale_Nm=float(fit.p[2]),
            torque_scale_std_Nm=k_std,
            k_observable=fit.learning_k and k_std < 0.5 * prior_k_std,
            noise_std_Nm=fit.noise,
            turns_observed=statistics.turns,
            valve_axis_base=self.tilt.valve_axis_base(n0),
            alarm=self._alarm,
            alarm_reason=self._alarm_reason,
        )
