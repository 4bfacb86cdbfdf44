"""The paper's three observations (Sec. II-C), stated exactly and tested with tolerances.

(i)   One closed loop in τ_x-τ_y per half rotation, two per full rotation. Exact relation:
      τ_V(α + π) = τ_V(α) (and θ*(α + π) = θ*(α) + π), so the second half turn retraces the
      first loop point by point; the torque's fundamental frequency is twice the rotation's.
(ii)  Loop size ∝ |n|. Exactly, the far point of the loop is at 2 k r_G r_V |n| / sqrt(1 + |n|²)
      = 2 k r_G r_V sin(tilt): proportional to |n| within 1 % for |n| <= 0.14 (8°), within
      5 % for |n| <= 0.32; beyond that it saturates (sublinear) towards 2 k r_G r_V.
(iii) (n1, n2) is tangent to the loop at the origin, which the loop passes through when the
      contact diameter is perpendicular to n (α = β ± π/2, β the direction of n): there the
      torque vanishes. By the loop's mirror symmetry n is also tangent at the antipodal far
      point (α = β, contact diameter along n). The loop lies on the side of n's line given by
      n rotated by −90°, so the loop also tells the sign of n.
"""

import numpy as np
from hypothesis import given
from loop_metrics import (
    PAPER,
    alphas,
    angle_between,
    enclosed_area,
    is_convex,
    loop_size,
    misalignments,
    torque_scale,
    winding_number,
)

SCALE = torque_scale(PAPER)


def _tau_xy(alpha, n1, n2, model=PAPER):
    return model.wrench(alpha, n1, n2)[1][..., :2]


# -- (i) one loop per half turn, two per turn --------------------------------------------------


@given(misalignments(), alphas)
def test_torque_has_period_pi_in_alpha(mis, start):
    """τ_V(α + π) = τ_V(α) to 1e-12 of the loop scale, from any starting angle."""
    n1, n2, _, _ = mis
    alpha = start + np.linspace(0.0, np.pi, 257)
    tau = PAPER.wrench(alpha, n1, n2)[1]
    tau_next = PAPER.wrench(alpha + np.pi, n1, n2)[1]
    # Round-off: τ is a difference of spring moments of order k r_V |p_G|, hence the atol.
    assert np.max(np.abs(tau_next - tau)) <= 1e-12 * SCALE
    assert np.max(np.abs(tau[-1] - tau[0])) <= 1e-12 * SCALE  # each half turn closes


@given(misalignments(), alphas)
def test_half_turn_winds_once_and_full_turn_twice(mis, start):
    """Winding about the loop's centroid: +1 per half turn, +2 per turn (counter-clockwise)."""
    n1, n2, _, _ = mis
    half = _tau_xy(start + np.linspace(0.0, np.pi, 721), n1, n2)
    full = _tau_xy(start + np.linspace(0.0, 2 * np.pi, 1441), n1, n2)
    centre = half[:-1].mean(axis=0)
    assert abs(winding_number(half, centre) - 1.0) < 1e-9
    assert abs(winding_number(full, centre) - 2.0) < 1e-9
    assert is_convex(half[:-1])  # a simple, convex loop: an "ellipse" in the paper's words


@given(misalignments())
def test_fundamental_torque_frequency_is_twice_the_rotation(mis):
    """Over one turn only even harmonics exist; the 2nd carries > 99 % of the AC power."""
    n1, n2, _norm, _ = mis
    alpha = np.linspace(-np.pi, np.pi, 512, endpoint=False)
    tau = _tau_xy(alpha, n1, n2)
    spectrum = np.abs(np.fft.rfft(tau, axis=0)) ** 2
    power = spectrum.sum(axis=1)  # τ_x and τ_y together, per harmonic of the rotation
    ac = power[1:].sum()
    assert power[1::2].sum() <= 1e-20 * ac  # odd harmonics vanish: the period is π
    assert power[2] >= 0.99 * ac
    assert np.argmax(power[1:]) + 1 == 2


# -- (ii) loop size proportional to |n| ----------------------------------------------------------


@given(misalignments(max_norm=0.3 * np.sqrt(2)))
def test_loop_size_is_2k_rG_rV_sin_tilt(mis):
    """Exact law over the whole range (sampling error of the far point < 1e-6)."""
    n1, n2, norm, _ = mis
    size = loop_size(_tau_xy(np.linspace(-np.pi / 2, np.pi / 2, 2001), n1, n2))
    sin_tilt = norm / np.sqrt(1.0 + norm**2)
    assert abs(size / (SCALE * sin_tilt) - 1.0) < 1e-6


@given(misalignments(max_norm=0.14))
def test_loop_size_is_proportional_to_n_within_one_percent_up_to_8_degrees(mis):
    n1, n2, norm, _ = mis
    size = loop_size(_tau_xy(np.linspace(-np.pi / 2, np.pi / 2, 2001), n1, n2))
    assert abs(size / (SCALE * norm) - 1.0) <= 0.01


def test_proportionality_degrades_as_n_squared_beyond():
    """Size/|n| falls monotonically; the deficit is |n|²/2 to leading order (8 % at the corner)."""
    norms = np.linspace(0.01, 0.3 * np.sqrt(2), 40)
    alpha = np.linspace(-np.pi / 2, np.pi / 2, 4001)
    ratio = np.array([loop_size(_tau_xy(alpha, 0.6 * s, -0.8 * s)) for s in norms]) / (
        SCALE * norms
    )
    assert np.all(np.diff(ratio) < 0)
    deficit = 1.0 - ratio
    np.testing.assert_allclose(deficit, norms**2 / 2, rtol=0.12)
    assert 0.07 < deficit[-1] < 0.09


@given(misalignments(max_norm=0.07))
def test_doubling_n_doubles_the_loop_and_quadruples_its_area(mis):
    n1, n2, _, _ = mis
    alpha = np.linspace(-np.pi / 2, np.pi / 2, 2001)
    small, big = _tau_xy(alpha, n1, n2), _tau_xy(alpha, 2 * n1, 2 * n2)
    assert abs(loop_size(big) / loop_size(small) - 2.0) < 0.02
    assert abs(enclosed_area(big[:-1]) / enclosed_area(small[:-1]) - 4.0) < 0.08


@given(misalignments(max_norm=0.1))
def test_loop_is_a_circle_through_the_origin_to_first_order(mis):
    """Area within 1.3 |n|² of π D²/4 with D = 2 k r_G r_V |n|: the circle of the small-n limit."""
    n1, n2, norm, _ = mis
    loop = _tau_xy(np.linspace(-np.pi / 2, np.pi / 2, 2001), n1, n2)[:-1]
    circle = np.pi / 4 * (SCALE * norm) ** 2
    assert abs(enclosed_area(loop) / circle - 1.0) <= 1.3 * norm**2 + 1e-4


@given(misalignments())
def test_loop_size_does_not_depend_on_the_direction_of_n(mis):
    n1, n2, norm, _ = mis
    alpha = np.linspace(-np.pi, np.pi, 4001)
    reference = loop_size(_tau_xy(alpha, norm, 0.0))
    assert abs(loop_size(_tau_xy(alpha, n1, n2)) / reference - 1.0) < 1e-6


# -- (iii) n is tangent to the loop ----------------------------------------------------------------


@given(misalignments(max_norm=0.3 * np.sqrt(2)))
def test_n_is_tangent_to_the_loop_at_the_origin(mis):
    """At α = β ± π/2 the torque vanishes and dτ_xy/dα is parallel to n (to 1e-7 rad)."""
    n1, n2, _norm, beta = mis
    n_vec = np.array([n1, n2])
    h = 1e-6
    for alpha0 in (beta + np.pi / 2, beta - np.pi / 2):
        at, before, after = _tau_xy(np.array([alpha0, alpha0 - h, alpha0 + h]), n1, n2)
        assert np.hypot(*at) <= 1e-12 * SCALE
        tangent = (after - before) / (2 * h)
        assert angle_between(tangent, n_vec) < 1e-7


@given(misalignments(max_norm=0.3 * np.sqrt(2)))
def test_n_is_also_tangent_at_the_far_point(mis):
    """At α = β (contact diameter along n) the torque is largest and the tangent is ∥ n."""
    n1, n2, norm, beta = mis
    h = 1e-6
    at, before, after = _tau_xy(np.array([beta, beta - h, beta + h]), n1, n2)
    assert abs(np.hypot(*at) / (SCALE * norm / np.sqrt(1 + norm**2)) - 1.0) < 1e-12
    assert angle_between((after - before) / (2 * h), np.array([n1, n2])) < 1e-7


@given(misalignments(max_norm=0.3 * np.sqrt(2)))
def test_loop_lies_on_one_side_of_n_and_touches_it_only_at_the_origin(mis):
    """cross(n̂, τ_xy) <= 0 on the whole loop (n rotated by −90° points into it)."""
    n1, n2, norm, beta = mis
    alpha = beta + np.pi / 2 + np.linspace(0.0, np.pi, 1001)[1:-1]
    tau = _tau_xy(alpha, n1, n2)
    side = (n1 * tau[:, 1] - n2 * tau[:, 0]) / norm
    assert np.all(side < 0.0)
    centroid = tau.mean(axis=0)
    into_loop = np.array([n2, -n1]) / norm
    assert np.arccos(np.clip(centroid @ into_loop / np.hypot(*centroid), -1, 1)) < norm**2


@given(misalignments(max_norm=0.3))
def test_tangent_elsewhere_is_not_parallel_to_n(mis):
    """Tangency is a property of two points only: at α = β + π/4 the tangent is ~45° off n."""
    n1, n2, _, beta = mis
    h = 1e-6
    _, before, after = _tau_xy(np.array([0.0, beta + np.pi / 4 - h, beta + np.pi / 4 + h]), n1, n2)
    assert angle_between(after - before, np.array([n1, n2])) > np.radians(40)
