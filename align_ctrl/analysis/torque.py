"""The torque-based misalignment: the controller's estimator run over the recorded turn."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from align_ctrl.estimator import EstimatorSettings, TangencyEstimator, WrenchSample
from align_ctrl.model import ValveContact


def floats(values: ArrayLike) -> list[float]:
    """``values`` flattened to a JSON-ready list of floats."""
    return [float(v) for v in np.asarray(values, dtype=float).ravel()]


class TorqueFeed:
    """The online :class:`~align_ctrl.estimator.TangencyEstimator` fed chunk after chunk (the
    recording's frame stands in for the base frame); ``turns_to_ready``: the rotation, turns,
    after which a refit first reported ``ready``."""

    def __init__(self, model: ValveContact, settings: EstimatorSettings) -> None:
        self.estimator = TangencyEstimator(settings, model=model)
        self.every = self.estimator.settings.solve_interval
        self.turns_to_ready: float | None = None
        self.theta0: float | None = None

    def add(self, start, t, theta, force, tau, z) -> None:
        """Samples ``start``, ``start + 1``, … (``z`` may be None)."""
        estimator, every = self.estimator, self.every
        if self.theta0 is None and len(theta):
            self.theta0 = float(theta[0])
        wrench = np.hstack([force, tau]).tolist()
        times, thetas = t.tolist(), theta.tolist()
        zs = [None] * len(times) if z is None else z.tolist()
        for i, (ti, wi, thi, zi) in enumerate(zip(times, wrench, thetas, zs, strict=True)):
            estimator.update(WrenchSample(ti, wi, thi, zi))
            due = self.turns_to_ready is None and (start + i + 1) % every == 0  # a refit
            if due and estimator.estimate().ready:
                self.turns_to_ready = abs(thi - self.theta0) / (2.0 * math.pi)

    def result(self) -> dict[str, Any]:
        """The ``*_torque*`` keys of the analysis (docs/analysis.md)."""
        e = self.estimator.estimate()
        std = np.sqrt(np.diag(e.n_cov))
        return {
            "n_hat_torque": floats(e.n_valve),
            "n_hat_torque_std": floats(std),
            "n_hat_torque_cov": [floats(row) for row in e.n_cov],
            "misalignment_torque_deg": {
                "magnitude": math.degrees(e.tilt_rad),
                "direction": math.degrees(e.direction_rad),
                "direction_std": math.degrees(e.direction_std_rad),
            },
            "torque_bias_Nm": floats(e.bias_torque_xy_Nm),
            "torque_bias_std_Nm": floats(e.bias_torque_xy_std_Nm),
            "torque_scale_Nm": e.torque_scale_Nm,
            "torque_scale_std_Nm": e.torque_scale_std_Nm,
            "k_observable": e.k_observable,
            "torque_noise_std_Nm": e.noise_std_Nm,
            "torque_estimate_ready": e.ready,
            "turns_to_ready": self.turns_to_ready,
            "residual_alarm": e.alarm,
            "residual_alarm_reason": e.alarm_reason or None,
        }
