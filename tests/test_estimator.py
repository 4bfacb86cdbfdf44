"""The online tangency estimator on simulated turns, against its acceptance figures.

Scenario (unless a test says otherwise): |n| = 5° tilt, paper contact model, SI-20-1-like
torque noise 2.5e-4 N·m, untared torque bias 0.05 N·m, 1 kHz, one turn per 10 s, starting
mid-turn at a random θ0.

Tolerances are set from what the estimator achieves in each scenario (worst case over the
examples, measured; see each test) with a margin of 2-5×, never looser than the figures in
docs/estimator.md and docs/benchmarks.md. Reference: the Cramér-Rao bound on the direction std
of benchmarks.md (1.2e-4° after half a turn, 2.2e-4° after a quarter, 7.6e-4° after 0.1 turn).
"""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from align_ctrl.config import AlignConfig
from align_ctrl.configure import estimator_settings, loop_estimator_settings, valve_contact
from align_ctrl.estimator import TangencyEstimator, WrenchSample
from align_ctrl.estimator_statistics import regressors
from align_ctrl.model import ValveContact
from sim.turning import simulate_turn

PAPER = valve_contact(AlignConfig().contact)  # the paper's Fig. 3 values: the [contact] defaults
TILT = math.radians(5.0)
DEFAULTS = estimator_settings(AlignConfig())
K_KNOWN = dataclasses.replace(DEFAULTS, torque_scale_rel_std=1e-6)
CHI2_2DOF_95 = 5.991
TRUE_K = 2 * 1e4 * 0.045 * 0.043  # K = 2 k r_G r_V of the paper's values, N·m


def scenario(beta, seed, **kwargs):
    rng = np.random.default_rng(seed)
    n = math.tan(TILT) * np.array([math.cos(beta), math.sin(beta)])
    bias_dir = rng.uniform(0, 2 * math.pi)
    options = {
        "turns": 0.5,
        "theta0": rng.uniform(-math.pi, math.pi),
        "torque_bias_Nm": (0.05 * math.cos(bias_dir), 0.05 * math.sin(bias_dir), 0.02),
        "seed": seed,
        "model": PAPER,
    }
    options.update(kwargs)
    return n, simulate_turn(tuple(n), **options)


def feed(estimator, stream, stop=None, use_z=True):
    """Stream samples; return the turn fraction at which `ready` first held (or None)."""
    ready_at = None
    last = len(stream.t) if stop is None else stop
    for i in range(last):
        z = stream.z_gripper_base[i] if use_z else None
        estimator.update(WrenchSample(stream.t[i], stream.wrench_sensor[i], stream.theta[i], z))
        if ready_at is None and i % 25 == 0 and estimator.estimate().ready:
            ready_at = abs(stream.theta[i] - stream.theta[0]) / (2 * math.pi)
    return ready_at


def direction_error_rad(estimate, n_true):
    a = math.atan2(estimate.n_valve[1], estimate.n_valve[0]) - math.atan2(n_true[1], n_true[0])
    return math.atan2(math.sin(a), math.cos(a))


@settings(max_examples=12)
@given(beta=st.floats(-math.pi, math.pi), seed=st.integers(0, 10_000))
def test_half_turn_gives_direction_and_magnitude_at_the_noise_floor(beta, seed):
    """Measured over these 12 examples and 40 more random ones: direction error ≤ 2.9e-4°
    (≤ 2.4 reported std), reported std 1.18-1.24e-4° (the CRLB), magnitude error ≤ 3.8e-6,
    bias error ≤ 1.5e-5 N·m, ready at 0.250 turn."""
    n, stream = scenario(beta, seed)
    estimator = TangencyEstimator(settings=K_KNOWN, model=PAPER)
    ready_at = feed(estimator, stream)
    e = estimator.estimate()
    assert e.ready
    assert not e.alarm
    error = abs(direction_error_rad(e, n))
    assert error < math.radians(1e-3)  # docs: ~1e-4°
    assert error < 5 * e.direction_std_rad
    # The reported std is the Cramér-Rao bound of a half turn (1.2e-4°), neither inflated
    # nor overconfident.
    assert math.radians(1.0e-4) < e.direction_std_rad < math.radians(1.5e-4)
    assert abs(e.magnitude / np.hypot(*n) - 1.0) < 1e-4  # docs: < 1e-4 relative, k known
    assert ready_at is not None
    assert 0.25 - 1e-9 <= ready_at <= 0.26  # turns needed (ready_min_turns = 0.25)
    # The untared bias is estimated, not mistaken for misalignment.
    np.testing.assert_allclose(e.bias_torque_xy_Nm, stream.torque_bias_Nm[:2], atol=4e-5)


@pytest.mark.parametrize("k_factor", [0.6, 1.4])
def test_k_off_by_40_percent_keeps_direction_and_reports_the_magnitude_as_uncertain(k_factor):
    """The estimator believes k = k_true · k_factor (its model's k is off by 40 %).

    Measured: direction error 0.388° (k_factor 0.6) and 0.105° (1.4), 0.63 and 0.96 of the
    reported std; magnitude off by 0.681 and -0.287 (1/k_factor - 1 = 0.667, -0.286);
    reported relative magnitude std 0.514 and 0.502 (the ±50 % prior)."""
    n, stream = scenario(0.7, 3)
    wrong = dataclasses.replace(PAPER, k=PAPER.k * k_factor)
    estimator = TangencyEstimator(DEFAULTS, model=wrong)  # default prior: k known to ±50 %
    feed(estimator, stream, use_z=False)
    e = estimator.estimate()
    error = abs(direction_error_rad(e, n))
    assert error < math.radians({0.6: 0.8, 1.4: 0.25}[k_factor])
    assert error < 2 * e.direction_std_rad  # the θ-reference effect of K is in the std
    relative_error = e.magnitude / np.hypot(*n) - 1.0
    relative_std = e.magnitude_std / e.magnitude
    # The magnitude is wrong by exactly the k error (|n| ∝ 1/K) ...
    assert abs(relative_error - (1.0 / k_factor - 1.0)) < 0.03
    # ... and the estimate says it is that uncertain: the prior's ±50 %.
    assert relative_std == pytest.approx(0.5, abs=0.03)
    assert abs(relative_error) < 2.0 * relative_std
    assert e.torque_scale_Nm == pytest.approx(2 * wrong.k * wrong.r_gripper * wrong.r_valve)
    assert not e.k_observable  # no tilt motion: K cannot be learnt


def test_reported_uncertainty_is_honest_over_200_runs():
    """The true n lies inside the reported 95 % ellipse in 90–99 % of 200 seeded runs, and the
    mean of the squared Mahalanobis error is 2 (its expectation for 2 dof) within ±3 standard
    errors (2/√200 = 0.14). Measured: coverage 0.930, mean 2.11."""
    inside = 0
    squared = []
    rng = np.random.default_rng(2026)
    for seed in range(200):
        beta = rng.uniform(-math.pi, math.pi)
        n, stream = scenario(beta, seed, rate_hz=200.0)
        estimator = TangencyEstimator(
            settings=dataclasses.replace(K_KNOWN, solve_interval=200), model=PAPER
        )
        feed(estimator, stream, use_z=False)
        e = estimator.estimate()
        d = e.n_valve - n
        squared.append(float(d @ np.linalg.solve(e.n_cov, d)))
        inside += squared[-1] < CHI2_2DOF_95
    assert 0.90 <= inside / 200 <= 0.99, f"coverage {inside / 200:.3f}"
    assert 1.6 < np.mean(squared) < 2.4, f"mean squared Mahalanobis error {np.mean(squared):.3f}"


def test_tilt_motion_makes_k_observable():
    """While the gripper tilts (as the controller does), K is learnt from the known Δn.

    The K, magnitude and axis limits are the documented 5 % and 0.3° (docs/estimator.md)."""
    _n, stream = scenario(1.2, 5, turns=1.0, tilt_rate_per_s=(-0.004, 0.003))
    wrong = dataclasses.replace(PAPER, k=PAPER.k * 1.4)
    estimator = TangencyEstimator(DEFAULTS, model=wrong)
    feed(estimator, stream)
    e = estimator.estimate()
    assert not e.alarm, e.alarm_reason
    assert e.k_observable
    assert abs(e.torque_scale_Nm / TRUE_K - 1.0) < 0.05  # the believed K was 40 % high
    assert abs(e.magnitude / np.hypot(*stream.n_true[-1]) - 1.0) < 0.05
    assert abs(direction_error_rad(e, stream.n_true[-1])) < math.radians(1e-3)
    # The valve axis in the base frame is the constant the estimator really tracks.
    truth_axis = np.array([0.0, 0.0, 1.0])
    assert math.degrees(math.acos(min(1.0, e.valve_axis_base @ truth_axis))) < 0.3


@pytest.mark.parametrize("speed_sign", [1.0, -1.0])
def test_friction_in_the_bearing_biases_the_direction_by_the_lag(speed_sign):
    """The gripper leads the valve by φ = τ_f / K; the direction comes out rotated by φ in the
    sense of rotation. Measured over 4 directions × 2 senses × 0.02/0.05 N·m: 0.988-1.011 φ
    (φ = 0.0296° here; the reported std is 0.004 φ). docs/estimator.md says ≈ 2φ: it is φ."""
    n, stream = scenario(0.3, 8, friction_Nm=0.02, speed_rad_s=speed_sign * 2 * math.pi / 10)
    estimator = TangencyEstimator(settings=K_KNOWN, model=PAPER)
    feed(estimator, stream)
    e = estimator.estimate()
    assert not e.alarm
    lag = 0.02 / TRUE_K
    assert speed_sign * direction_error_rad(e, n) / lag == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize(("turns", "crlb_deg"), [(0.1, 7.6e-4), (0.25, 2.2e-4)])
def test_partial_turns_are_uncertain_but_not_wrong(turns, crlb_deg):
    """Measured: error 0.33 and 0.40 of the reported std, which is 7.6e-4° and 2.19e-4°: the
    CRLB of benchmarks.md for that fraction of a turn. Ready only from 0.25 turn on."""
    n, stream = scenario(2.0, 11, turns=turns)
    estimator = TangencyEstimator(settings=K_KNOWN, model=PAPER)
    feed(estimator, stream)
    e = estimator.estimate()
    assert math.degrees(e.direction_std_rad) == pytest.approx(crlb_deg, rel=0.25)
    assert abs(direction_error_rad(e, n)) < 3 * e.direction_std_rad
    assert abs(e.magnitude / np.hypot(*n) - 1.0) < 5 * e.magnitude_std / e.magnitude
    assert e.ready == (turns >= 0.25)  # ready_min_turns
    assert not e.alarm


LOOP_K_KNOWN = dataclasses.replace(
    loop_estimator_settings(AlignConfig()), torque_scale_rel_std=1e-6, refit_worker=False
)


@pytest.mark.parametrize("settings", [K_KNOWN, LOOP_K_KNOWN], ids=["estimator", "closed-loop"])
@pytest.mark.parametrize("slip_rad", [0.05, 0.01])
def test_slip_raises_the_alarm_within_10_ms_and_says_finger_slip(settings, slip_rad):
    """A slip, with the open-loop and the closed-loop settings (whose limit grows with
    the loop): the springs then hold K × the slip about the valve axis (0.39 N·m for 0.01 rad)
    while τ_xy moves by ~3 % of the loop; the τ_z step trips the alarm, and its reason says so."""
    _n, stream = scenario(0.4, 21, turns=0.6, slip_at_s=4.0, slip_rad=slip_rad)
    estimator = TangencyEstimator(settings=settings, model=PAPER)
    slip_index = int(np.searchsorted(stream.t, 4.0))
    feed(estimator, stream, stop=slip_index)
    assert estimator.estimate().ready
    assert not estimator.estimate().alarm
    for i in range(slip_index, len(stream.t)):
        estimator.update(WrenchSample(stream.t[i], stream.wrench_sensor[i], stream.theta[i]))
        if estimator.estimate().alarm:
            break
    e = estimator.estimate()
    assert e.alarm
    assert "model mismatch" in e.alarm_reason
    assert "finger slip" in e.alarm_reason
    assert stream.t[i] - 4.0 <= 0.010
    # The time counts from the first sample (here at t = 0): the slip's, not 0.000 s.
    assert f"{stream.t[i] - stream.t[0]:.3f} s after the estimator's first sample" in e.alarm_reason
    assert not e.ready
    estimator.close()


def test_a_bias_jump_is_named_a_steady_offset():
    """A 0.3 N·m step of the sensor's τ_x bias (no τ_z step): a steady offset, named."""
    _n, stream = scenario(0.4, 21, turns=0.6)
    wrench = stream.wrench_sensor.copy()
    jump = int(np.searchsorted(stream.t, 4.0))
    wrench[jump:, 3] += 0.3
    estimator = TangencyEstimator(settings=K_KNOWN, model=PAPER)
    for i in range(len(stream.t)):
        estimator.update(WrenchSample(stream.t[i], wrench[i], stream.theta[i]))
        if estimator.estimate().alarm:
            break
    e = estimator.estimate()
    assert e.alarm
    assert stream.t[i] - 4.0 <= 0.010
    assert "a steady offset (+0.29" in e.alarm_reason  # τ_x: +0.3 N·m, to the noise


def test_contact_loss_and_bad_samples_raise_the_alarm_without_raising():
    """Measured: the alarm comes with the first sample after the contact is lost."""
    _n, stream = scenario(0.4, 22, turns=0.5, contact_lost_at_s=4.0)
    estimator = TangencyEstimator(settings=K_KNOWN, model=PAPER)
    lost = int(np.searchsorted(stream.t, 4.0))
    feed(estimator, stream, stop=lost)
    assert estimator.estimate().ready
    assert not estimator.estimate().alarm
    for i in range(lost, len(stream.t)):
        estimator.update(WrenchSample(stream.t[i], stream.wrench_sensor[i], stream.theta[i]))
        if estimator.estimate().alarm:
            break
    assert estimator.estimate().alarm
    assert stream.t[i] - 4.0 <= 0.010
    fresh = TangencyEstimator(DEFAULTS, model=PAPER)
    fresh.update(WrenchSample(0.0, [0, 0, 0, math.nan, 0, 0], 0.0))
    fresh.update(WrenchSample(0.001, [0, 0, 0], 0.0))  # malformed: ignored after the alarm
    assert fresh.estimate().alarm
    assert "invalid sample" in fresh.estimate().alarm_reason
    fresh.reset()
    assert not fresh.estimate().alarm


def test_no_false_alarm_over_a_clean_turn_and_a_half():
    n, stream = scenario(-2.5, 30, turns=1.5)
    estimator = TangencyEstimator(settings=K_KNOWN, model=PAPER)
    feed(estimator, stream)
    e = estimator.estimate()
    assert not e.alarm, e.alarm_reason
    assert e.ready
    assert abs(direction_error_rad(e, n)) < math.radians(1e-3)


def test_internal_loop_model_matches_the_contact_model():
    """The estimator's fast Fourier model of the loop equals ValveContact over a period."""
    estimator = TangencyEstimator(DEFAULTS, model=PAPER)
    n = (0.06, -0.11)
    coeffs = estimator.loop_fit.shape_coeffs(np.array([n]))[0]
    model = ValveContact(k=0.5, r_gripper=1.0, r_valve=1.0, offset=(0.0, 0.0, 0.0))
    alpha = np.linspace(0, math.pi, 200)
    theta = model.theta_star(alpha, *n)
    tau = model.wrench(alpha, *n)[1][:, :2]
    H = estimator.loop_fit.H
    h = np.stack([regressors(t, 0.0, 0.0, H, False)[: 2 * H + 1] for t in theta])
    # Measured: 3.9e-12 (the H = 4 truncation) on torques of up to 0.12.
    np.testing.assert_allclose(h @ coeffs, tau, rtol=0, atol=1e-11)


@pytest.mark.parametrize(
    ("z_noise_deg", "max_error_deg"), [(1e-4, 3e-4), (1e-3, 2e-3), (0.05, 0.25)]
)
def test_noise_on_the_reported_gripper_axis_does_not_fake_tilt_motion(z_noise_deg, max_error_deg):
    """A still arm with a jittery z_G must neither learn K ≈ 0 nor raise the alarm.

    Measured direction errors 6.2e-5°, 6.8e-4°, 0.041° (benchmarks.md, z_G sweep medians:
    8.6e-5°, 4.3e-4°, 0.084°); the limits are 3× the larger; K stays at its prior exactly."""
    n, stream = scenario(0.9, 40, z_noise_rad=math.radians(z_noise_deg))
    noise = math.radians(max(z_noise_deg, 1e-3))
    estimator = TangencyEstimator(
        settings=dataclasses.replace(DEFAULTS, tilt_noise_rad=noise), model=PAPER
    )
    feed(estimator, stream)
    e = estimator.estimate()
    assert not e.alarm, e.alarm_reason
    assert not e.k_observable
    assert e.torque_scale_Nm == pytest.approx(TRUE_K, rel=1e-9)
    assert abs(direction_error_rad(e, n)) < math.radians(max_error_deg)
