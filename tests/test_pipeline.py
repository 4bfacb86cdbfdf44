"""The tick's sensing stage (align_ctrl.pipeline): the lateral law's force low-pass and the
torque governor, on hand-made samples (no world: what goes in is known exactly)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from align_ctrl.build import build_pipeline
from align_ctrl.config import AlignConfig
from align_ctrl.configure import robot_kinematics
from align_ctrl.signals import JointState, WrenchReading

Q0 = np.radians(AlignConfig().world.q_start_deg)
DT = 0.001


def _pipeline(**overrides):
    config = AlignConfig().overlay(
        {"closed_loop.estimator.refit_worker": False, **overrides}  # no worker process here
    )
    return build_pipeline(config, np.eye(3), Q0), config


def _sense(pipeline, k, wrench):
    state = JointState(k * DT, Q0, np.zeros(7), np.zeros(7))
    reading = WrenchReading(k * DT, k, np.asarray(wrench, dtype=float))
    return pipeline.sense(state, reading)


def test_the_force_low_pass_is_first_order_on_the_samples_spacing():
    """A step of force after a first sample of zero: after n samples the lateral law sees
    F (1 − (1 − dt/τ)^n) (explicit Euler on the samples' own spacing)."""
    pipeline, config = _pipeline()
    tau = config.controller.force_filter_s
    step = np.array([1.0, -2.0, 0.5])
    _sense(pipeline, 0, np.zeros(6))
    for n in range(1, 41):
        _, force, _ = _sense(pipeline, n, [*step, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(force, step * (1.0 - (1.0 - DT / tau) ** n), rtol=1e-12)
    pipeline.close()


def test_no_force_filter_passes_every_sample():
    pipeline, _ = _pipeline(**{"controller.force_filter_s": 0.0})
    _sense(pipeline, 0, np.zeros(6))
    _, force, _ = _sense(pipeline, 1, [3.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(force, [3.0, 0.0, 0.0])
    pipeline.close()


@pytest.mark.parametrize(
    ("torque_Nm", "scale"),
    [(0.0, 1.0), (2.6, 1.0), (3.0, 0.5), (3.2, 0.25), (3.4, 0.0), (-3.9, 0.0)],
    ids=["none", "band-edge", "mid-band", "near-limit", "at-limit", "beyond-negative"],
)
def test_the_torque_governor_slows_the_turn_linearly_over_its_band(torque_Nm, scale):
    """Default limit 3.4 N·m, band 0.8 N·m: the turn's fraction is clip((3.4 − |τ|)/0.8, 0, 1)
    of the largest torque axis (any axis, either sign)."""
    pipeline, config = _pipeline()
    c = config.controller
    assert (c.turn_torque_limit_Nm, c.turn_torque_band_Nm) == (3.4, 0.8)  # the cases' premise
    _sense(pipeline, 0, [0.0, 0.0, 0.0, 0.1, torque_Nm, 0.0])
    assert pipeline.governor.scale == pytest.approx(scale, abs=1e-12)
    pipeline.close()


def test_the_governor_sends_its_fraction_of_the_turn_rate_to_the_controller():
    """At 3.0 N·m the QP's turn task gets half the configured turn rate."""
    pipeline, config = _pipeline()
    state = JointState(0.0, Q0, np.zeros(7), np.zeros(7))
    reading = WrenchReading(0.0, 0, np.array([0.0, 0.0, 0.0, 3.0, 0.0, 0.0]))
    result = pipeline.update(state, reading)
    assert result.output.ok, result.output.status
    kin = robot_kinematics(config)
    J = kin.tool_jacobian(Q0)
    z = kin.tool_pose(Q0).rotation[:, 2]
    omega = J[3:] @ result.output.dq
    assert z @ omega == pytest.approx(0.5 * config.controller.turn_rate_rad_s, rel=1e-3)
    assert math.isfinite(result.theta_rad)
    pipeline.close()


def test_a_tick_s_health_is_what_its_qp_and_estimator_said():
    """What the supervisor checks (TickResult.health) is the tick's own QP status, estimator
    alarm and total correction, field by field."""
    from dataclasses import replace

    from align_ctrl.pipeline import TickHealth

    pipeline, _ = _pipeline()
    state = JointState(0.0, Q0, np.zeros(7), np.zeros(7))
    result = pipeline.update(state, WrenchReading(0.0, 0, np.zeros(6)))
    pipeline.close()
    diag = replace(result.output.diagnostics, total_tilt_rad=0.25, total_shift_m=0.0125)
    output = replace(result.output, ok=False, status="QP maximum iterations", diagnostics=diag)
    estimate = replace(result.estimate, alarm=True, alarm_reason="residual too large")
    health = replace(result, output=output, estimate=estimate).health
    assert health == TickHealth(
        False, "QP maximum iterations", True, "residual too large", 0.25, 0.0125
    )
    assert result.health.qp_ok
    assert not result.health.estimator_alarm
