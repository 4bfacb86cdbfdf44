"""What else the model implies: energy consistency, invariances, limits and scalings.

Derived by hand from eqs. (1)-(11), independently of the code:
* E = k (|u − v|² + |p_G|²) with u the gripper radial vector and v = c_V+: the offset p_G only
  adds a constant, so θ* and τ_V do not depend on it, and the net force is f_V = −2 k p_G,
  constant over the turn and independent of the misalignment.
* τ_V = 2 k u × v is perpendicular to z_G at the equilibrium ∂E/∂θ = 0 (the gripper carries no
  moment about its own axis), so τ_z = −(n1 τ_x + n2 τ_y) = O(|n|²): the paper's "τ_z ≈ 0".
* τ_V and f_V are the generalised forces of E for rigid motions of the valve.
"""

from dataclasses import replace

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from loop_metrics import (
    PAPER,
    alphas,
    box,
    misalignments,
    offsets,
    radii,
    stiffnesses,
    torque_scale,
)

from align_ctrl.model import ValveContact, gripper_frame

SCALE = torque_scale(PAPER)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula, written here so the test does not lean on the code under test."""
    axis = axis / np.linalg.norm(axis)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


def _energy_with_valve_moved(model, alpha, n1, n2, rotation, translation):
    """E with the gripper contacts at equilibrium and the valve displaced rigidly."""
    theta = model.theta_star(alpha, n1, n2)
    cg_plus, cg_minus = model.gripper_contacts(theta, n1, n2)
    cv_plus, cv_minus = model.valve_contacts(alpha)
    cv_plus = rotation @ cv_plus + translation
    cv_minus = rotation @ cv_minus + translation
    return 0.5 * model.k * (np.sum((cg_plus - cv_plus) ** 2) + np.sum((cg_minus - cv_minus) ** 2))


@given(alpha=alphas, n1=box, n2=box, offset=offsets)
def test_wrench_is_the_generalised_force_of_the_strain_energy(alpha, n1, n2, offset):
    """∂E/∂(valve rotation about e_i) = τ_i and ∂E/∂(valve translation along e_i) = f_i."""
    model = replace(PAPER, offset=offset)
    force, tau = model.wrench(alpha, n1, n2)
    h = 1e-6
    for i, axis in enumerate(np.eye(3)):
        d_rot = (
            _energy_with_valve_moved(model, alpha, n1, n2, _rotation(axis, h), np.zeros(3))
            - _energy_with_valve_moved(model, alpha, n1, n2, _rotation(axis, -h), np.zeros(3))
        ) / (2 * h)
        d_shift = (
            _energy_with_valve_moved(model, alpha, n1, n2, np.eye(3), h * axis)
            - _energy_with_valve_moved(model, alpha, n1, n2, np.eye(3), -h * axis)
        ) / (2 * h)
        assert abs(d_rot - tau[i]) <= 1e-6 * SCALE
        assert abs(d_shift - force[i]) <= 1e-6 * model.k * 0.05


@given(alpha=alphas, n1=box, n2=box)
def test_energy_is_stationary_and_minimal_in_theta_at_theta_star(alpha, n1, n2):
    theta = float(PAPER.theta_star(alpha, n1, n2))
    h = 1e-4
    e0, e_minus, e_plus = PAPER.energy(alpha, np.array([theta, theta - h, theta + h]), n1, n2)
    curvature = (e_plus - 2 * e0 + e_minus) / h**2
    assert curvature > 0
    assert abs((e_plus - e_minus) / (2 * h)) <= 1e-8 * curvature


@given(alpha=st.lists(alphas, min_size=1, max_size=8), mis=misalignments(), offset=offsets)
def test_net_force_is_minus_2k_offset_whatever_the_turn_or_misalignment(alpha, mis, offset):
    model = replace(PAPER, offset=offset)
    force, _ = model.wrench(np.array(alpha), mis[0], mis[1])
    expected = -2.0 * model.k * np.array(offset)
    np.testing.assert_allclose(force, np.broadcast_to(expected, force.shape), atol=1e-9)


@given(mis=misalignments(), offset=offsets)
def test_offset_changes_neither_the_torque_nor_the_equilibrium(mis, offset):
    alpha = np.linspace(-np.pi, np.pi, 97)
    centred = replace(PAPER, offset=(0.0, 0.0, 0.0))
    shifted = replace(PAPER, offset=offset)
    np.testing.assert_array_equal(
        centred.theta_star(alpha, mis[0], mis[1]), shifted.theta_star(alpha, mis[0], mis[1])
    )
    np.testing.assert_allclose(
        centred.wrench(alpha, mis[0], mis[1])[1],
        shifted.wrench(alpha, mis[0], mis[1])[1],
        atol=1e-12 * SCALE,
    )


@given(mis=misalignments(), k=stiffnesses, r_g=radii, r_v=radii)
def test_torque_scales_with_k_rG_rV_and_theta_star_does_not(mis, k, r_g, r_v):
    """τ_V/(k r_G r_V) is a function of α and n only (offset zero isolates the pure torque)."""
    alpha = np.linspace(-np.pi, np.pi, 61)
    unit = ValveContact(k=1.0, r_gripper=1.0, r_valve=1.0, offset=(0.0, 0.0, 0.0))
    model = ValveContact(k=k, r_gripper=r_g, r_valve=r_v, offset=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(
        model.theta_star(alpha, mis[0], mis[1]), unit.theta_star(alpha, mis[0], mis[1]), atol=0
    )
    np.testing.assert_allclose(
        model.wrench(alpha, mis[0], mis[1])[1] / (k * r_g * r_v),
        unit.wrench(alpha, mis[0], mis[1])[1],
        atol=1e-12,
    )


def test_no_misalignment_means_no_torque():
    alpha = np.linspace(-np.pi, np.pi, 73)
    force, tau = PAPER.wrench(alpha, 0.0, 0.0)
    assert np.max(np.abs(tau)) <= 1e-12 * SCALE
    np.testing.assert_allclose(force, np.broadcast_to(-2e4 * 0.005, force.shape), atol=1e-9)


@given(alpha=alphas, mis=misalignments(max_norm=0.3 * np.sqrt(2)))
def test_torque_is_perpendicular_to_the_gripper_axis(alpha, mis):
    """z_G·τ_V = 0, hence τ_z = −(n1 τ_x + n2 τ_y) and |τ_z| <= |n| |τ_xy|."""
    n1, n2, norm, _ = mis
    _, tau = PAPER.wrench(alpha, n1, n2)
    z_g = gripper_frame(n1, n2)[:, 2]
    assert abs(z_g @ tau) <= 1e-12 * SCALE
    assert abs(tau[2] + n1 * tau[0] + n2 * tau[1]) <= 1e-12 * SCALE
    assert abs(tau[2]) <= norm * np.hypot(tau[0], tau[1]) + 1e-12 * SCALE


@given(alpha=alphas, mis=misalignments(max_norm=0.3 * np.sqrt(2)))
def test_torque_magnitude_is_set_by_the_tilt_of_the_contact_diameter(alpha, mis):
    """|τ_V| = 2 k r_G r_V |z_G · ĉ_V|, ĉ_V the valve contact direction: zero when ĉ_V ⟂ z_G."""
    n1, n2, _, _ = mis
    _, tau = PAPER.wrench(alpha, n1, n2)
    z_g = gripper_frame(n1, n2)[:, 2]
    c_hat = np.array([np.cos(alpha), np.sin(alpha), 0.0])
    assert abs(np.linalg.norm(tau) - SCALE * abs(z_g @ c_hat)) <= 1e-12 * SCALE


@given(alpha=alphas, mis=misalignments(max_norm=0.3 * np.sqrt(2)))
def test_reversing_the_misalignment_reflects_the_loop_through_the_origin(alpha, mis):
    n1, n2, _, _ = mis
    _, tau = PAPER.wrench(alpha, n1, n2)
    _, tau_rev = PAPER.wrench(alpha, -n1, -n2)
    np.testing.assert_allclose(tau_rev[:2], -tau[:2], atol=1e-12 * SCALE)
    np.testing.assert_allclose(tau_rev[2], tau[2], atol=1e-12 * SCALE)


@given(alpha=alphas, mis=misalignments(max_norm=0.3 * np.sqrt(2)), phi=alphas)
def test_rotating_the_misalignment_rotates_the_loop(alpha, mis, phi):
    """Isotropy of a circular valve: τ(α + φ; R_φ n) = R_φ τ(α; n)."""
    n1, n2, _, _ = mis
    c, s = np.cos(phi), np.sin(phi)
    _, tau = PAPER.wrench(alpha, n1, n2)
    _, tau_rot = PAPER.wrench(alpha + phi, c * n1 - s * n2, s * n1 + c * n2)
    expected = np.array([c * tau[0] - s * tau[1], s * tau[0] + c * tau[1], tau[2]])
    np.testing.assert_allclose(tau_rot, expected, atol=1e-12 * SCALE)


@given(alpha=alphas, mis=misalignments(max_norm=0.3 * np.sqrt(2)))
def test_mirror_image_gives_the_mirrored_pseudovector(alpha, mis):
    """Reflecting y → −y (α → −α, n2 → −n2) maps a torque (pseudovector) to (−τx, τy, −τz)."""
    n1, n2, _, _ = mis
    _, tau = PAPER.wrench(alpha, n1, n2)
    _, tau_mirror = PAPER.wrench(-alpha, n1, -n2)
    np.testing.assert_allclose(tau_mirror, tau * np.array([-1, 1, -1]), atol=1e-12 * SCALE)


@given(theta=alphas, mis=misalignments(max_norm=0.3))
def test_valve_free_reading_has_no_axial_torque_and_the_same_loop_to_first_order(theta, mis):
    """With α*(θ) (valve free) τ_z = 0 exactly; τ_xy differs from the θ*(α) reading by O(|n|²)."""
    n1, n2, norm, _ = mis
    alpha = PAPER.alpha_star(theta, n1, n2)
    _, tau_free = PAPER.wrench_at(alpha, theta, n1, n2)
    _, tau_paper = PAPER.wrench(alpha, n1, n2)
    assert abs(tau_free[2]) <= 1e-12 * SCALE
    assert np.linalg.norm(tau_free[:2] - tau_paper[:2]) <= SCALE * norm**3 + 1e-12 * SCALE
