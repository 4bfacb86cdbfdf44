"""Ruckig smoother: the references sent to the arm respect velocity, acceleration and jerk.

Derivatives are finite differences of the sampled output at dt = 1 ms; limits hold to 1e-6
relative (Ruckig's own numerics), positions integrate the velocity to the trapezoid error
j dt³ per step.
"""

import numpy as np
import pytest
from ruckig import RuckigError

from align_ctrl.build import build_pipeline
from align_ctrl.config import AlignConfig
from align_ctrl.kinematics import Gen3Kinematics
from align_ctrl.smoothing import RuckigSmoother

DT = 1e-3
REL = 1e-6
CONFIG = AlignConfig()
SM = CONFIG.smoothing
VELOCITY = Gen3Kinematics().velocity_limits * SM.velocity_fraction


def make(dt: float = DT, **limits) -> RuckigSmoother:
    """A 7-joint smoother with the configuration's [smoothing] limits (``limits`` replace)."""
    options = {
        "max_velocity": VELOCITY,
        "max_acceleration": SM.max_acceleration_rad_s2,
        "max_jerk": SM.max_jerk_rad_s3,
        **limits,
    }
    return RuckigSmoother(n_dof=7, dt=dt, **options)


def _run(smoother, targets):
    out = [smoother.step(target) for target in targets]
    q, v, a = (np.array(x) for x in zip(*out, strict=True))
    return q, v, a


def _assert_limits(s, q0, v0, a0, q, v, a):
    q = np.vstack([q0, q])
    v = np.vstack([v0, v])
    a = np.vstack([a0, a])
    assert np.all(np.abs(v) <= s.max_velocity * (1 + REL))
    assert np.all(np.abs(a) <= s.max_acceleration * (1 + REL))
    assert np.all(np.abs(np.diff(v, axis=0)) / DT <= s.max_acceleration * (1 + REL))
    assert np.all(np.abs(np.diff(a, axis=0)) / DT <= s.max_jerk * (1 + REL))
    trapezoid = 0.5 * (v[1:] + v[:-1]) * DT
    assert np.all(np.abs(np.diff(q, axis=0) - trapezoid) <= s.max_jerk * DT**3)


def test_the_pipeline_smoother_has_the_configured_limits():
    """[smoothing] reaches the smoother the loop runs (velocity = fraction × Gen3 limits)."""
    config = CONFIG.overlay(
        {
            "smoothing.velocity_fraction": 0.3,
            "smoothing.max_acceleration_rad_s2": 1.25,
            "smoothing.max_jerk_rad_s3": 12.5,
        }
    )
    q0 = np.radians([0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0])
    pipeline = build_pipeline(config, np.eye(3), q0)
    try:
        s = pipeline.smoother
        np.testing.assert_allclose(s.max_velocity, Gen3Kinematics().velocity_limits * 0.3)
        np.testing.assert_allclose(s.max_acceleration, 1.25)
        np.testing.assert_allclose(s.max_jerk, 12.5)
        assert s.dt == pytest.approx(config.runner.dt)
    finally:
        pipeline.close()


def test_random_targets_respect_all_limits():
    """Piecewise-constant random targets, some beyond max_velocity (clipped)."""
    s = make()
    q0 = np.linspace(-1.0, 1.0, 7)
    s.reset(q0)
    rng = np.random.default_rng(7)
    targets = np.repeat(rng.uniform(-1.5, 1.5, (12, 7)) * s.max_velocity, 500, axis=0)
    q, v, a = _run(s, targets)
    _assert_limits(s, q0, np.zeros(7), np.zeros(7), q, v, a)
    assert np.max(np.abs(v) / s.max_velocity) > 0.95  # reached full speed somewhere


def test_reaches_the_target_velocity_and_integrates_it():
    s = make()
    q0 = np.zeros(7)
    s.reset(q0)
    target = 0.5 * s.max_velocity * np.array([1, -1, 1, -1, 1, -1, 1])
    q, v, a = _run(s, [target] * 1500)
    _assert_limits(s, q0, np.zeros(7), np.zeros(7), q, v, a)
    np.testing.assert_allclose(v[-1], target, atol=1e-12)
    np.testing.assert_allclose(a[-1], 0.0, atol=1e-12)
    trapezoid = np.sum(0.5 * (np.vstack([np.zeros(7), v[:-1]]) + v) * DT, axis=0)
    np.testing.assert_allclose(q[-1] - q0, trapezoid, atol=1500 * SM.max_jerk_rad_s3 * DT**3)
    assert s.status == "ok"


def test_target_beyond_the_velocity_limit_is_clipped():
    s = make()
    s.reset(np.zeros(7))
    for _ in range(1500):
        s.step(2.0 * s.max_velocity)
    assert s.target_clipped
    assert "clipped" in s.status
    np.testing.assert_allclose(s.dq, s.max_velocity, atol=1e-12)


def test_stop_from_full_speed_is_smooth_and_ends_at_rest():
    s = make()
    v0 = s.max_velocity * np.array([1, -1, 1, 1, -1, 1, -1])
    q0 = np.zeros(7)
    s.reset(q0, v0)
    q, v, a = _run(s, [np.zeros(7)] * 1)
    steps = [s.stop_step() for _ in range(2000)]
    q = np.vstack([q, [x[0] for x in steps]])
    v = np.vstack([v, [x[1] for x in steps]])
    a = np.vstack([a, [x[2] for x in steps]])
    _assert_limits(s, q0, v0, np.zeros(7), q, v, a)
    assert s.is_stopped
    assert np.all(v * np.sign(v0) >= -1e-12)  # decelerates without reversing
    assert np.all(np.diff(np.abs(v), axis=0) <= 1e-12)
    # Jerk-limited stop from v_max: t = v/a + a/j (trapezoidal acceleration profile).
    t_stop = np.argmax(np.all(np.abs(v) < 1e-12, axis=1)) * DT
    vm, am, jm = s.max_velocity.max(), SM.max_acceleration_rad_s2, SM.max_jerk_rad_s3
    assert t_stop == pytest.approx(vm / am + am / jm, abs=2 * DT)
    q_rest = s.q
    s.stop_step()
    np.testing.assert_array_equal(s.q, q_rest)


@pytest.mark.parametrize("bad", [[np.nan] * 7, [0.1] * 6, "fast"])
def test_invalid_target_decelerates_without_raising(bad):
    s = make()
    s.reset(np.zeros(7), 0.5 * s.max_velocity)
    q, v, a = _run(s, [bad] * 1000)
    assert "invalid target" in s.status
    assert np.all(np.isfinite(q))
    _assert_limits(s, np.zeros(7), 0.5 * s.max_velocity, np.zeros(7), q, v, a)
    assert s.is_stopped


def test_ruckig_error_falls_back_to_a_local_jerk_limited_brake(monkeypatch):
    s = make()
    v0 = 0.8 * s.max_velocity
    s.reset(np.zeros(7), v0)

    def broken(*_):
        raise RuckigError("simulated failure")

    monkeypatch.setattr(s, "_otg", type("Broken", (), {"update": staticmethod(broken)})())
    q, v, a = _run(s, [s.max_velocity] * 2000)
    assert "local brake" in s.status
    assert "simulated failure" in s.status
    assert s.error_count >= 2000
    assert np.all(np.isfinite(q))
    _assert_limits(s, np.zeros(7), v0, np.zeros(7), q, v, a)
    assert np.all(np.abs(v[-1]) < 1e-12)


def test_arguments_are_validated():
    with pytest.raises(ValueError, match="max_jerk"):
        make(max_jerk=-1.0)
    with pytest.raises(ValueError, match="max_acceleration"):
        make(max_acceleration=[1.0, 2.0])
    with pytest.raises(ValueError, match="dt"):
        make(dt=0.0)
    with pytest.raises(ValueError, match="max_velocity"):
        RuckigSmoother(n_dof=3, dt=DT, max_velocity=[1.0] * 7, max_acceleration=1.0, max_jerk=1.0)
    with pytest.raises(RuntimeError, match="reset"):
        make().step(np.zeros(7))
    with pytest.raises(ValueError, match="q"):
        make().reset([0.0, np.nan, 0, 0, 0, 0, 0])
