"""The reduced (vectorised, valve-frame) closed loop of sim/study/reduced.py.

1. Physics of the reduced model against the full contact model (ValveContact) and basic
   closed-loop properties; 2. results independent of batching; 3. acceptance: seeded points of
   the default study agree with the full stack (evaluate_full) on the final misalignment
   within 20 % or 0.005°, whichever is larger; 4. a random batch gives complete metrics;
5. the base configuration: what it sets reaches the reduced loop, and a world the compliance
   was not calibrated for (or physics the path leaves out) is refused.
"""

from __future__ import annotations

import functools
import math
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from align_ctrl.config import load_config
from align_ctrl.configure import valve_contact
from sim.study.compliance import (
    CALIBRATED_FOR,
    check_reduced_config,
    compliance_fingerprint,
    compliance_matrix,
)
from sim.study.reduced import (
    _alpha_star,
    _contact_torque,
    loop_model_torque,
    loop_stiffness_Nm,
    reduced_records,
    simulate_reduced,
    turn_angle,
)
from sim.study.runner import evaluate_full

TIMING_KEYS = {"wall_s", "real_time_factor"}
# The acceptance points on both paths: four of a seeded sample of ten of the default study,
# which cover 2° and 8° each with bias and without, rate-limited or not and the slowest gain
# (0.5 /s).
ACCEPTANCE_PICKS = (0, 1, 7, 8)
# The gain study's base (config/study_base.toml): the embedded world, the controller keys the
# reduced loop models (rigid-arm lateral law, governor and saturation out of reach).
BASE = load_config(Path(__file__).resolve().parents[1] / "config" / "study_base.toml")
CONTACT = valve_contact(BASE.world.contact, BASE.world.offset)  # the world's contact springs
K_TORQUE_NM = loop_stiffness_Nm(BASE.world.contact)  # K = 2 k r_G r_V, N·m


def _turns(turns: float):
    """The embedded defaults for ``turns`` valve turns per episode."""
    return BASE.overlay({"runner.turns": turns})


def _harmonics(theta, values):
    """Least-squares coefficients of values(θ) on [1, cos2θ, sin2θ, cos4θ, sin4θ]."""
    B = np.stack(
        [np.ones_like(theta)] + [f(2 * h * theta) for h in (1, 2) for f in (np.cos, np.sin)],
        axis=1,
    )
    return np.linalg.lstsq(B, values, rcond=None)[0]


# -- 1. physics -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("tilt_deg", "direction_deg"), [(1.0, 0.0), (3.0, 45.0), (5.0, 120.0), (8.0, 250.0)]
)
def test_contact_torque_matches_valve_contact(tilt_deg, direction_deg):
    """The closed-form α*(θ) and τ = 2k u × v equal ValveContact's (all three axes)."""
    n = math.tan(math.radians(tilt_deg)) * np.array(
        [math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg))]
    )
    theta = np.linspace(-math.pi, math.pi, 73)
    alpha_ref = CONTACT.alpha_star(theta, n[0], n[1])
    alpha = _alpha_star(theta, np.full_like(theta, n[0]), np.full_like(theta, n[1]))
    np.testing.assert_allclose(alpha, alpha_ref, atol=1e-12)
    _, tau_ref = CONTACT.wrench_at(alpha_ref, theta, n[0], n[1])
    tau = np.stack(_contact_torque(theta, alpha, n[0], n[1], K_TORQUE_NM), axis=1)
    np.testing.assert_allclose(tau, tau_ref, atol=1e-10)
    assert math.isclose(
        K_TORQUE_NM, 2 * CONTACT.k * CONTACT.r_gripper * CONTACT.r_valve, rel_tol=1e-15
    )


@pytest.mark.parametrize("k_factor", [0.7, 1.0, 1.3])
@pytest.mark.parametrize(
    ("tilt_deg", "direction_deg"), [(0.5, 10.0), (2.0, 90.0), (5.0, 200.0), (8.0, 315.0)]
)
def test_harmonic_to_n_mapping_against_valve_contact(tilt_deg, direction_deg, k_factor):
    """The estimator's mapping: the 2θ harmonic of the exact loop (ValveContact) gives n
    through the first-order model, with K = 2 k r_G r_V scaled by the belief k_factor.

    Exact torque → Fourier coefficients (x_c, x_s, y_c, y_s) of τ_x, τ_y at 2θ; the model
    says x_s − y_c = K n1, −x_c − y_s = K n2 (and x_s + y_c = 0 = x_c − y_s, to O(K|n|³)).
    The magnitude
    read with the true K is within 0.38 |n|² of |n| (0.7 % at 8°) and the direction within
    |n|²/2 rad (0.56° at 8°; θ is measured from x_G of eq. (3), which depends on n): both
    second order, and the closed loop drives n → 0. With a believed K = k_factor × K the
    magnitude scales by 1/k_factor and the direction is unchanged.
    """
    beta = math.radians(direction_deg)
    n_abs = math.tan(math.radians(tilt_deg))
    n = n_abs * np.array([math.cos(beta), math.sin(beta)])
    theta = np.linspace(0.0, math.pi, 256, endpoint=False)
    alpha = CONTACT.alpha_star(theta, n[0], n[1])
    _, tau = CONTACT.wrench_at(alpha, theta, n[0], n[1])
    cx = _harmonics(theta, tau[:, 0])
    cy = _harmonics(theta, tau[:, 1])
    xc, xs, yc, ys = cx[1], cx[2], cy[1], cy[2]
    K_belief = k_factor * K_TORQUE_NM
    n_read = np.array([xs - yc, -xc - ys]) / K_belief
    assert abs(xs + yc) < 0.15 * K_TORQUE_NM * n_abs**3  # second order: 0.1 K|n|³ here
    assert abs(xc - ys) < 0.15 * K_TORQUE_NM * n_abs**3
    magnitude = float(np.hypot(*n_read)) * k_factor
    assert abs(magnitude / n_abs - 1.0) <= 0.38 * n_abs**2 + 1e-9
    direction_error = math.remainder(math.atan2(n_read[1], n_read[0]) - beta, 2 * math.pi)
    assert abs(direction_error) <= 0.5 * n_abs**2 + 1e-9
    # The constant term: (K/2)(n2, −n1), the loop centred on n rotated by −90° (docs/model.md).
    np.testing.assert_allclose(
        [cx[0], cy[0]],
        0.5 * K_TORQUE_NM * np.array([n[1], -n[0]]),
        atol=0.5 * K_TORQUE_NM * n_abs**3,
    )
    # The reduced model's first-order loop has exactly these coefficients.
    mx, my = loop_model_torque(theta, n[0], n[1], K_TORQUE_NM)
    np.testing.assert_allclose(
        _harmonics(theta, mx)[:3],
        [0.5 * K_TORQUE_NM * n[1], -0.5 * K_TORQUE_NM * n[1], 0.5 * K_TORQUE_NM * n[0]],
        atol=1e-9,
    )
    np.testing.assert_allclose(
        _harmonics(theta, my)[:3],
        [-0.5 * K_TORQUE_NM * n[0], -0.5 * K_TORQUE_NM * n[0], -0.5 * K_TORQUE_NM * n[1]],
        atol=1e-9,
    )


def test_first_order_loop_model_is_the_derivative_of_the_exact_torque():
    """Finite differences of ValveContact's torque in n at n = 0 give loop_model_torque."""
    theta = np.linspace(0.0, 2 * math.pi, 37)
    h = 1e-6
    for e in (np.array([1.0, 0.0]), np.array([0.0, 1.0])):
        n_p, n_m = h * e, -h * e
        tau_p = CONTACT.wrench_at(CONTACT.alpha_star(theta, *n_p), theta, *n_p)[1]
        tau_m = CONTACT.wrench_at(CONTACT.alpha_star(theta, *n_m), theta, *n_m)[1]
        derivative = (tau_p - tau_m)[:, :2] / (2 * h)
        mx, my = loop_model_torque(theta, e[0], e[1], K_TORQUE_NM)
        np.testing.assert_allclose(derivative, np.stack([mx, my], axis=1), atol=1e-6)


def test_contact_torque_is_isotropic():
    """Rotating n and the valve angle α by φ rotates τ_xy by φ and keeps τ_z (the contact
    has no preferred direction; θ, measured from x_G of eq. (3), is not rotation-covariant,
    so the equilibrium is taken in α; the arm's compliance, calibrated separately, does have
    preferred directions)."""
    n = np.array([0.07, 0.03])
    alpha = np.linspace(0.0, 2 * math.pi, 50)
    for phi in (0.3, 1.0, 2.5):
        c, s = math.cos(phi), math.sin(phi)
        R = np.array([[c, -s], [s, c]])
        n_rot = R @ n
        th0 = CONTACT.theta_star(alpha, n[0], n[1])
        th1 = CONTACT.theta_star(alpha + phi, n_rot[0], n_rot[1])
        t0 = np.stack(_contact_torque(th0, alpha, n[0], n[1], K_TORQUE_NM), axis=1)
        t1 = np.stack(_contact_torque(th1, alpha + phi, n_rot[0], n_rot[1], K_TORQUE_NM), axis=1)
        np.testing.assert_allclose(t1[:, :2], t0[:, :2] @ R.T, atol=1e-10)
        np.testing.assert_allclose(t1[:, 2], t0[:, 2], atol=1e-10)


def test_compliance_matrix_is_physical():
    """The contact springs resist the tilt across the finger line, not along it; a commanded
    offset goes mostly into the arm (the joints are much softer than 2 k)."""
    M0 = compliance_matrix(0.0)
    M90 = compliance_matrix(math.pi / 2)
    assert 0.75 < M0[0, 0] < 0.9  # n1 across the fingers (along x_V) at θ = 0: resisted
    assert M0[1, 1] == pytest.approx(1.0, abs=0.03)  # n2 about the finger line: free
    assert M90[0, 0] == pytest.approx(1.0, abs=0.03)
    assert 0.7 < M90[1, 1] < 0.9
    theta = np.linspace(0, 2 * math.pi, 64)
    M = compliance_matrix(theta)
    assert np.all((M[:, 2, 2] > 0) & (M[:, 2, 2] < 0.02) & (M[:, 3, 3] > 0) & (M[:, 3, 3] < 0.02))
    eig = np.linalg.eigvals(M[:, :2, :2]).real
    assert np.all((eig > 0.7) & (eig < 1.05))


def test_turn_ramp():
    """θ(t) is the jerk-limited ramp: continuous, monotone, then the constant rate."""
    t = np.linspace(0.0, 3.0, 3001)
    th = turn_angle(t, 0.6, 2.0, 20.0)
    rate = np.gradient(th, t)
    assert th[0] == 0.0
    assert np.all(np.diff(th) >= 0)
    assert np.all(rate <= 0.6 + 1e-6)
    np.testing.assert_allclose(rate[t > 1.0], 0.6, rtol=1e-6)
    accel = np.gradient(rate, t)
    assert np.max(accel) <= 2.0 + 0.05


# The single-point claims below share one batch of one-turn points (a point's results do not
# depend on its batch: test_results_do_not_depend_on_the_batch), so the loop runs once.
ZERO = {"misalignment_deg": 0.0, "offset_x_mm": 0.0}
BIAS = {"torque_bias_x_Nm": 0.05, "direction_deg": 30.0}
BIAS_ADMITTANCE = {**BIAS, "controller": "admittance"}
SEEDS = ({"seed": 1}, {"seed": 2})


def random_points(count: int = 100, seed: int = 3) -> list[dict]:
    """``count`` seeded points over gains 0.5-5 /s × rate bounds 1-6 °/s × 2-8°."""
    rng = np.random.default_rng(seed)
    return [
        {
            "tilt_gain_per_s": float(rng.uniform(0.5, 5.0)),
            "max_tilt_rate_deg_s": float(rng.uniform(1.0, 6.0)),
            "misalignment_deg": float(rng.uniform(2.0, 8.0)),
            "direction_deg": float(rng.uniform(0.0, 360.0)),
            "seed": i,
        }
        for i in range(count)
    ]


@pytest.fixture(scope="module")
def one_turn():
    """Metrics of simulate_reduced on BASE (one turn), in one batch: those of ZERO, BIAS,
    BIAS_ADMITTANCE and SEEDS by name, and the lists "random" and "acceptance"."""
    named = {"zero": ZERO, "bias": BIAS, "bias_admittance": BIAS_ADMITTANCE}
    named.update({f"seed{p['seed']}": p for p in SEEDS})
    lists = {"random": random_points(), "acceptance": acceptance_points()}
    points = [*named.values(), *(p for values in lists.values() for p in values)]
    start = time.perf_counter()
    metrics = iter(simulate_reduced(points, BASE))
    print(f"\n{len(points)} one-turn points in one batch: {time.perf_counter() - start:.1f} s")
    out = {name: next(metrics) for name in named}
    out.update({name: [next(metrics) for _ in values] for name, values in lists.items()})
    return out


def test_zero_misalignment_stays_zero(one_turn):
    """No misalignment, offset or bias: the tilt stays at the noise level and the lateral
    force at zero (the only input is the sensor noise)."""
    m = one_turn["zero"]
    assert m["misalignment_initial_deg"] == 0.0
    assert m["misalignment_final_deg"] < 0.005
    assert m["lateral_force_peak_N"] < 0.05
    assert m["joint_limit_violations"] == 0
    assert m["qp_failures"] == 0


GAINS = (0.5, 1.0)


@pytest.fixture(scope="module")
def records():
    """reduced_records on BASE in one batch: the gains of GAINS not rate-limited (2°, 6°/s,
    no offset), then one rate-limited point (8°, gain 5 /s, 1°/s)."""
    slow = {"max_tilt_rate_deg_s": 6.0, "misalignment_deg": 2.0, "offset_x_mm": 0.0}
    points = [{**slow, "tilt_gain_per_s": g, "direction_deg": 90.0} for g in GAINS]
    points.append({"tilt_gain_per_s": 5.0, "max_tilt_rate_deg_s": 1.0, "misalignment_deg": 8.0})
    return reduced_records(points, BASE)


@pytest.mark.parametrize("index", range(len(GAINS)))
def test_convergence_rate_follows_the_tilt_gain(records, index):
    """Not rate-limited (2°, 6°/s), no offset: the true tilt decays exponentially at a rate
    of tilt_gain × (true/commanded tilt ratio, 0.8-1.0) × (estimator lag), i.e. 0.55-1.0 g."""
    gain, rec = GAINS[index], records[index]
    sel = (rec.t > 2.0) & (rec.t < 5.0)
    rate = -np.polyfit(rec.t[sel], np.log(rec.tilt_true_rad[sel]), 1)[0]
    assert 0.55 * gain < rate < 1.0 * gain


def test_rate_limited_phase_moves_at_the_tilt_rate_limit(records):
    """Rate-limited (8°, gain 5 /s, 1°/s): the commanded tilt moves at 1°/s, so the true tilt
    falls at about 1°/s × (true/commanded ratio, 0.8-1.0) once the estimate is ready, give
    or take the compliance's wobble with the turn (M(θ) changes while the valve turns)."""
    rec = records[-1]
    deg = np.degrees(rec.tilt_true_rad)
    sel = (rec.t > 2.0) & (rec.t < 4.0)
    slope = -np.polyfit(rec.t[sel], deg[sel], 1)[0]
    assert 0.7 < slope < 1.2


def test_estimator_direction_with_bias_admittance_does_not_cancel_it(one_turn):
    """An untared bias: the estimator controller still converges (the constant term absorbs
    the bias), the torque admittance settles at ≈ bias / (K/2) (docs/closed_loop.md)."""
    est, adm = one_turn["bias"], one_turn["bias_admittance"]
    assert est["misalignment_final_deg"] < 0.01
    fixed_point_deg = math.degrees(0.05 / (0.5 * K_TORQUE_NM))
    assert adm["misalignment_final_deg"] > 0.3 * fixed_point_deg


# -- 2. batching ------------------------------------------------------------------------------


def test_results_do_not_depend_on_the_batch():
    rng = np.random.default_rng(7)
    batch = [
        {
            "tilt_gain_per_s": float(rng.uniform(0.5, 5.0)),
            "misalignment_deg": float(rng.uniform(2.0, 8.0)),
            "direction_deg": float(rng.uniform(0.0, 360.0)),
            "controller": "admittance" if i % 5 == 0 else "estimator",
            "seed": i,
        }
        for i in range(50)
    ]
    index = 17
    alone = simulate_reduced([batch[index]], _turns(0.15))[0]
    together = simulate_reduced(batch, _turns(0.15))[index]
    for key in alone:
        if key not in TIMING_KEYS:
            assert alone[key] == together[key], key
    assert alone["path"] == "reduced"
    assert alone["stop_reason"] is None


def test_seed_changes_the_noise_only(one_turn):
    a, b = one_turn["seed1"], one_turn["seed2"]
    assert a["misalignment_final_deg"] != b["misalignment_final_deg"]
    assert a["misalignment_initial_deg"] == b["misalignment_initial_deg"]


def test_unknown_parameter_is_an_error():
    with pytest.raises(ValueError, match="unknown study parameter"):
        simulate_reduced([{"tilt_gain": 1.0}], BASE)


# -- 3. acceptance against the full stack -----------------------------------------------------


def acceptance_points(count: int = 10, seed: int = 7) -> list[dict]:
    """:data:`ACCEPTANCE_PICKS` of a seeded sample of ``count`` points of the default
    1,000-point study (config/study.toml: tilt gain 0.5-8 /s × rate bound 1-16 °/s × force
    gain 0-8e-4 × 2-8° × two directions × bias 0 / 0.05 N·m): the study's own points."""
    from sim.study.spec import expand_points, load_spec

    spec = load_spec(Path(__file__).resolve().parents[1] / "config" / "study.toml")
    points = expand_points(spec, BASE)
    sample = np.random.default_rng(seed).choice(len(points), count, replace=False)
    picks = [sample[i] for i in ACCEPTANCE_PICKS]
    return [{k: v for k, v in points[i].items() if k != "point_id"} for i in picks]


@pytest.fixture(scope="module")
def both_paths(one_turn):
    points = acceptance_points()
    start = time.perf_counter()
    with ProcessPoolExecutor(
        max_workers=2, mp_context=multiprocessing.get_context("spawn")
    ) as pool:
        runs = pool.map(
            functools.partial(evaluate_full, turns=1.0, base=BASE), [[p] for p in points]
        )
        full = [metrics for (metrics,) in runs]
    print(f"\nfull stack: {time.perf_counter() - start:.1f} s (2 processes)")
    return points, full, one_turn["acceptance"]


def test_final_misalignment_agrees_with_the_full_stack(both_paths):
    """Within 20 % or 0.005°, whichever is larger, for the points that converge (final below
    0.05°); within 60 % for those still converging at the end of the turn. Points the full
    stack's supervisor stopped (e.g. an estimator residual alarm; the reduced path has no
    supervisor) are reported and left out, and may be at most one in ten.

    Why the second band: a run ends when the gripper has turned. The full stack measures that
    angle on the compliant arm, which lags the commanded ramp; the reduced path ends each point
    at the end of the ramp it models (no arm lag) and does not model the lateral law's force
    low-pass, so a point with a slow tilt gain that is still converging ends further apart."""
    points, full, reduced = both_paths
    stopped = [i for i, f in enumerate(full) if f["stop_reason"] is not None]
    assert len(stopped) <= len(points) // 10, [full[i]["stop_reason"] for i in stopped]
    worst_rel = worst_abs = 0.0
    failures = []
    for i, (point, f, r) in enumerate(zip(points, full, reduced, strict=True)):
        if i in stopped:
            print(f"point {i} left out: full stack stopped: {f['stop_reason']}")
            continue
        a, b = r["misalignment_final_deg"], f["misalignment_final_deg"]
        error = abs(a - b)
        worst_abs = max(worst_abs, error)
        worst_rel = max(worst_rel, error / b)
        print(f"point {i}: final {a:.4f}° reduced / {b:.4f}° full; {point}")
        band = 0.2 if b < 0.05 else 0.6
        if error > max(band * abs(b), 0.005):
            failures.append((i, a, b))
    print(f"worst relative error {worst_rel:.2f}, worst absolute {worst_abs:.4f}°")
    assert not failures


def test_convergence_time_agrees_loosely(both_paths):
    """When both converge (tilt below 0.1° to the end): within 25 % or 0.75 s."""
    _, full, reduced = both_paths
    compared = 0
    for f, r in zip(full, reduced, strict=True):
        if f["stop_reason"] is None and None not in (
            f["convergence_time_s"],
            r["convergence_time_s"],
        ):
            compared += 1
            assert abs(r["convergence_time_s"] - f["convergence_time_s"]) <= max(
                0.25 * f["convergence_time_s"], 0.75
            )
    assert compared >= len(full) // 2


def test_initial_state_agrees_with_the_full_stack(both_paths):
    """The calibrated start (the plant's first solve): initial misalignment within 1.5 %."""
    _, full, reduced = both_paths
    for f, r in zip(full, reduced, strict=True):
        assert r["misalignment_initial_deg"] == pytest.approx(
            f["misalignment_initial_deg"], rel=0.015
        )


# -- 4. a batch of random points (the 1000-point timing is sim/bench/reduced.py) -----------


def test_a_random_batch_gives_complete_finite_metrics(one_turn):
    metrics = one_turn["random"]
    assert len(metrics) == 100
    assert all(m["path"] == "reduced" for m in metrics)
    finals = np.array([m["misalignment_final_deg"] for m in metrics])
    assert np.all(np.isfinite(finals))
    # Every one of these gains brings 2-8° below 0.2° within one turn (the slowest, 0.5 /s
    # with 1°/s, needs ≈ 8 s of a 10 s turn); none diverges.
    assert finals.max() < 0.2


# -- 5. the base configuration -----------------------------------------------------------------


def test_the_embedded_defaults_are_the_calibrated_world():
    """_M_FOURIER / M_START were measured on the embedded defaults' world: a change of one of
    the defaults they depend on must come with a new calibration (calibrate_compliance)."""
    assert compliance_fingerprint(BASE) == CALIBRATED_FOR
    check_reduced_config(BASE)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("world.joint_stiffness_Nm_per_deg", 0.3),
        ("world.contact.k", 5000.0),
        ("world.contact.r_valve", 0.05),
        ("world.calibration.dq", [0.0] * 7),
        ("world.q_start_deg", [0.0, 20.0, 180.0, -130.0, 0.0, 55.0, 90.0]),
        ("world.tool_offset", [0.0, 0.0, 0.15]),
        ("world.newton_iterations", 3),
        ("controller.posture_gain_per_s", 0.0),
        ("controller.turn_rate_rad_s", -0.6283185307179586),
    ],
)
def test_an_uncalibrated_world_is_refused_naming_the_key_and_the_fix(key, value):
    """The compliance holds for the world it was calibrated on (and the drive: turn rate,
    posture task), not for another: the path refuses rather than answer for the wrong arm."""
    overrides = {key: value}
    if key == "world.calibration.dq":  # the controller knows the arm: its model moves too
        overrides["robot.calibration.dq"] = value
    if key == "world.tool_offset":
        overrides["robot.tool_offset"] = value
    config = BASE.overlay(overrides)
    section = key.rsplit(".", 1)[0] if key.startswith("world.c") else key
    with pytest.raises(ValueError, match=r"calibrated for another world") as caught:
        simulate_reduced([{}], config)
    assert section in str(caught.value)
    assert 'path = "full"' in str(caught.value)


@pytest.mark.parametrize(
    ("overrides", "named"),
    [
        ({"world.sensor.latency_s": 0.002}, "world.sensor.latency_s"),
        ({"world.sensor.mount_rpy_deg": [0.0, 0.0, 10.0]}, "world.sensor.mount_rpy_deg"),
        ({"world.valve.viscous_Nms": 0.1}, "world.valve.viscous_Nms"),
        ({"robot.calibration.dq": [0.0] * 7}, "robot.calibration"),
        ({"hardware.sensor_rpy_deg": [0.0, 0.0, 0.0]}, "hardware.sensor_rpy_deg"),
    ],
)
def test_physics_the_reduced_path_leaves_out_is_refused(overrides, named):
    with pytest.raises(ValueError, match="does not model") as caught:
        check_reduced_config(BASE.overlay(overrides))
    assert named in str(caught.value)


def test_the_base_configuration_reaches_the_reduced_loop():
    """Sensor noise, gain and bias, the controller's lateral speed bound and the control rate
    come from the configuration (the same point, other results); the start does not move."""
    point = [{"misalignment_deg": 4.0, "direction_deg": 60.0, "seed": 5}]
    base = _turns(0.25)
    (ref,) = simulate_reduced(point, base)
    for overrides in (
        {"world.sensor.torque_noise_Nm": 2.5e-3},
        {"world.sensor.gain": [1.0, 1.0, 1.0, 1.2, 1.2, 1.0]},
        {"world.sensor.bias": [0.2, 0.0, 0.0, 0.0, 0.0, 0.0]},
        {"controller.max_lateral_speed_m_s": 5.0e-4},
        {"runner.rate_hz": 500.0},
    ):
        (other,) = simulate_reduced(point, base.overlay(overrides))
        assert other["misalignment_initial_deg"] == ref["misalignment_initial_deg"]
        assert other["misalignment_final_deg"] != ref["misalignment_final_deg"], overrides
    assert other["ticks"] == (ref["ticks"] - 1) // 2 + 1  # the last, 500 Hz: half the ticks
