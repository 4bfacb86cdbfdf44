"""QP admittance controller: what the command does to the tool, at the Gen3 Home pose.

Tolerances: the OSQP tolerance is 1e-5, so velocities are compared to ~1e-5 (rad/s, or
1e-6 m/s); closed-loop rates to a few per cent (Euler integration at 2 ms).
"""

import functools
import math
from dataclasses import replace

import numpy as np
import osqp
import pinocchio as pin
import pytest

from align_ctrl import qp_backend
from align_ctrl.config import AlignConfig
from align_ctrl.configure import controller_settings
from align_ctrl.controller import ControllerInput, ControllerSettings, QPAdmittanceController
from align_ctrl.gen3 import HOME_Q
from align_ctrl.kinematics import Gen3Kinematics
from align_ctrl.qp import Tick, ToolState
from align_ctrl.tasks import TiltTask
from align_ctrl.tilt import tilt_rate, tilt_rotation_vector

KIN = Gen3Kinematics()
Q_HOME = np.array(HOME_Q)
# The configured defaults, on a rigid arm: these tests move the joints kinematically
# (q += dq dt), so the commanded shift is the tool's (the compliant law has its own test).
SETTINGS = replace(controller_settings(AlignConfig()), arm_joint_compliance_rad_per_Nm=0.0)
K_CONTACT = 1.0e4  # N/m, paper value: f_V = −2 k p_G


def _frame(q):
    pose = KIN.tool_pose(q)
    return pose.rotation, pose.translation


def _axis_off(q, angle_rad, phi_rad=0.0):
    """Unit axis at ``angle_rad`` from z_G, tilted towards cos φ x_G + sin φ y_G."""
    R, _ = _frame(q)
    d = math.cos(phi_rad) * R[:, 0] + math.sin(phi_rad) * R[:, 1]
    return math.cos(angle_rad) * R[:, 2] + math.sin(angle_rad) * d


def _tool_velocity(q, dq):
    J = KIN.tool_jacobian(q)
    return J[:3] @ dq, J[3:] @ dq


def _controller(q_start=Q_HOME, kinematics=KIN, **changes):
    return QPAdmittanceController(kinematics, replace(SETTINGS, **changes), q_start)


def test_tasks_are_realised_when_nothing_saturates():
    """Turn about z_G, tilt towards z_V, lateral shift along +P⊥ f_V, no axial motion."""
    ctrl = _controller()
    R, _ = _frame(Q_HOME)
    z = R[:, 2]
    z_valve = _axis_off(Q_HOME, math.radians(0.3), phi_rad=0.7)
    force = 10.0 * R[:, 1] - 4.0 * R[:, 0] + 25.0 * z  # N; the axial part must be ignored
    out = ctrl.update(ControllerInput(0.0, Q_HOME, z_valve, force))
    assert out.ok, out.status
    v, w = _tool_velocity(Q_HOME, out.dq)

    assert z @ w == pytest.approx(SETTINGS.turn_rate_rad_s, abs=1e-5)
    omega_tilt = SETTINGS.tilt_gain_per_s * tilt_rotation_vector(z, z_valve)
    assert np.linalg.norm(omega_tilt) < SETTINGS.max_tilt_rate_rad_s  # not saturated
    np.testing.assert_allclose(w - (z @ w) * z, omega_tilt, atol=1e-5)
    np.testing.assert_allclose(out.diagnostics.omega_tilt_base, omega_tilt, atol=1e-12)
    v_lateral = SETTINGS.force_gain_m_per_Ns * (force - (force @ z) * z)
    assert np.linalg.norm(v_lateral) < SETTINGS.max_lateral_speed_m_s
    np.testing.assert_allclose(v, v_lateral, atol=1e-6)
    assert abs(z @ v) < 1e-6
    assert out.diagnostics.tilt_error_rad == pytest.approx(math.radians(0.3), rel=1e-9)


def test_turn_direction_and_turn_off():
    """The sign of turn_rate is the direction about z_G; turn=False holds the rotation."""
    z = _frame(Q_HOME)[0][:, 2]
    reverse = _controller(turn_rate_rad_s=-0.3).update(ControllerInput(0.0, Q_HOME))
    assert z @ _tool_velocity(Q_HOME, reverse.dq)[1] == pytest.approx(-0.3, abs=1e-5)
    held = _controller().update(ControllerInput(0.0, Q_HOME, turn=False))
    np.testing.assert_allclose(KIN.tool_jacobian(Q_HOME) @ held.dq, 0.0, atol=1e-6)


def test_lateral_force_decays_in_closed_loop():
    """With f_V = −2 k p_G, moving along +k_f P⊥ f_V makes the force decay at 2 k k_f."""
    ctrl = _controller()
    q = Q_HOME.copy()
    R, p = _frame(q)
    valve_centre = p + 1.0e-3 * (0.6 * R[:, 0] - 0.8 * R[:, 1])  # 1 mm lateral offset
    dt, n = 0.002, 250
    forces = []
    for k in range(n + 1):
        _, p = _frame(q)
        force = -2.0 * K_CONTACT * (p - valve_centre)  # paper convention (docs/model.md §4)
        forces.append(np.linalg.norm(force))
        out = ctrl.update(ControllerInput(k * dt, q, force_valve_base=force))
        assert out.ok, out.status
        q = q + out.dq * dt
    forces = np.array(forces)
    assert np.all(np.diff(forces) < 0)
    rate = 2.0 * K_CONTACT * SETTINGS.force_gain_m_per_Ns  # 4 1/s
    assert forces[-1] / forces[0] == pytest.approx(math.exp(-rate * n * dt), rel=0.05)


def test_lateral_force_decays_at_the_same_rate_on_a_compliant_arm():
    """Series springs: the arm's joints (K_j) and the grasp (K_c = 2k). The tool sits at
    p = p_cmd + C_arm f with C_arm = J_v K_j⁻¹ J_vᵀ, and f = K_c (c − p); without the
    compliance term in the law the force would decay ~(1 + K_c C_arm) times slower."""
    compliance = controller_settings(AlignConfig()).arm_joint_compliance_rad_per_Nm
    assert compliance == pytest.approx(math.radians(1.0) / 0.5)  # the paper's 0.5 N·m/deg
    rates = {}
    for law_compliance in (compliance, 0.0):
        ctrl = _controller(arm_joint_compliance_rad_per_Nm=law_compliance)
        q = Q_HOME.copy()
        R, p = _frame(q)
        valve_centre = p + 1.0e-3 * (0.6 * R[:, 0] - 0.8 * R[:, 1])
        dt, n = 0.002, 250
        forces = []
        for k in range(n + 1):
            _, p_cmd = _frame(q)
            Jv = KIN.tool_jacobian(q)[:3]
            C = compliance * Jv @ Jv.T
            # f = K_c (c − p_cmd − C f)  ⇒  (I + K_c C) f = K_c (c − p_cmd)
            force = np.linalg.solve(
                np.eye(3) + 2.0 * K_CONTACT * C, 2.0 * K_CONTACT * (valve_centre - p_cmd)
            )
            forces.append(np.linalg.norm(force - (force @ R[:, 2]) * R[:, 2]))
            out = ctrl.update(ControllerInput(k * dt, q, force_valve_base=force))
            assert out.ok, out.status
            q = q + out.dq * dt
        rates[law_compliance] = -math.log(forces[-1] / forces[0]) / (n * dt)
    expected = 2.0 * K_CONTACT * SETTINGS.force_gain_m_per_Ns  # 4 1/s
    assert rates[compliance] == pytest.approx(expected, rel=0.05)
    assert rates[0.0] < 0.1 * expected  # the rigid-arm law on this arm: an order slower


def _six_axis_series_turn(cancel_rotation):
    """The lateral law on series springs in six axes: the arm's joints (C6 = J K_j⁻¹ Jᵀ) and
    the grasp (K6: K_c in translation, 2 k r_G r_V about the tilt axes, 0 about z_G), whose
    pose error relative to the valve is e = (I + C6 K6)⁻¹ e_cmd (e_cmd: the commanded pose's).
    Per tick: |P⊥ f| (N), the gripper's tilt |P⊥ e_ω| (rad), and the rotation the commanded
    twist gives the grasp over the one its shift alone would give."""
    settings = controller_settings(AlignConfig())
    compliance = settings.arm_joint_compliance_rad_per_Nm
    ctrl = _controller(arm_joint_compliance_rad_per_Nm=compliance)
    if not cancel_rotation:  # the law as it was: the shift without its rotation

        class NoRotation:
            def at(self, tick):
                return None, (0.0, 0.0, 0.0)

        next(t for t in ctrl.tasks if isinstance(t, TiltTask)).lateral = NoRotation()
    k_c = settings.contact_lateral_stiffness_N_per_m
    k_rot = 2.0 * K_CONTACT * 0.045 * 0.043  # N·m/rad, paper radii
    q = Q_HOME.copy()
    R, p = _frame(q)
    z_valve = R[:, 2].copy()  # aligned, no valve axis given: only the lateral law acts
    valve_centre = p + 1.0e-3 * (0.6 * R[:, 0] - 0.8 * R[:, 1])
    dt, n = 0.002, 250
    forces, tilts, ratios = [], [], []
    for k in range(n + 1):
        R, p_cmd = _frame(q)
        z = R[:, 2]
        J = KIN.tool_jacobian(q)
        P = np.eye(3) - np.outer(z, z)
        K6 = np.zeros((6, 6))
        K6[:3, :3] = k_c * np.eye(3)
        K6[3:, 3:] = k_rot * P
        series = np.linalg.inv(np.eye(6) + compliance * J @ J.T @ K6)
        e = series @ np.concatenate([p_cmd - valve_centre, tilt_rotation_vector(z_valve, z)])
        force = -k_c * e[:3]  # the paper's sign: towards the valve centre
        forces.append(np.linalg.norm(P @ force))
        tilts.append(np.linalg.norm(P @ e[3:]))
        out = ctrl.update(ControllerInput(k * dt, q, force_valve_base=force, turn=False))
        assert out.ok, out.status
        u = J @ out.dq
        shift_only = series @ np.concatenate([u[:3], np.zeros(3)])
        ratios.append(np.linalg.norm(P @ (series @ u)[3:]) / np.linalg.norm(P @ shift_only[3:]))
        q = q + out.dq * dt
    return np.array(forces), np.array(tilts), np.array(ratios)


def test_the_compliant_lateral_law_shifts_the_grasp_without_rotating_it():
    """The law's commanded twist (I + C6 K6) [k_f P⊥ f; 0] moves the grasp as the pure shift
    on the six-axis series springs: the force decays at 4/s and the gripper keeps its tilt;
    the shift command alone (the law before its ω_lateral) rotates the gripper as the force
    decays, the rotation that fought the tilt law on the arm with inertia."""
    rate = 2.0 * K_CONTACT * SETTINGS.force_gain_m_per_Ns  # 4 1/s
    dt_total = 0.002 * 250
    forces, tilts, ratios = _six_axis_series_turn(cancel_rotation=True)
    assert -math.log(forces[-1] / forces[0]) / dt_total == pytest.approx(rate, rel=0.05)
    # The rotation the shift alone would give, cancelled but for ~1 %: the law leaves out the
    # axial part of the compensation (the grasp is held along its axis).
    assert np.all(ratios < 0.02)
    _, old_tilts, old_ratios = _six_axis_series_turn(cancel_rotation=False)
    assert np.all(old_ratios > 0.999)
    drift, old_drift = np.ptp(tilts), np.ptp(old_tilts)
    assert old_drift > math.radians(0.02)  # the shift alone: ~0.5° per N of force removed
    assert drift < 0.05 * old_drift


def test_tilt_rate_bound_when_gain_demands_more():
    ctrl = _controller()
    z = _frame(Q_HOME)[0][:, 2]
    z_valve = _axis_off(Q_HOME, math.radians(5.0), phi_rad=2.0)  # gain × 5° ≫ the rate bound
    assert SETTINGS.tilt_gain_per_s * math.radians(5.0) > 2 * SETTINGS.max_tilt_rate_rad_s
    out = ctrl.update(ControllerInput(0.0, Q_HOME, z_valve))
    assert out.ok, out.status
    _, w = _tool_velocity(Q_HOME, out.dq)
    w_perp = w - (z @ w) * z
    bound = SETTINGS.max_tilt_rate_rad_s
    assert np.linalg.norm(w_perp) <= bound * (1 + 1e-4)
    assert np.linalg.norm(w_perp) == pytest.approx(bound, rel=1e-3)
    axis = np.cross(z, z_valve)
    assert w_perp @ axis / np.linalg.norm(w_perp) / np.linalg.norm(axis) > 1 - 1e-6
    assert z @ w == pytest.approx(SETTINGS.turn_rate_rad_s, abs=1e-5)
    assert "tilt_rate upper" in out.diagnostics.active_constraints


@pytest.mark.parametrize("joint", [1, 3, 5])  # joints 2, 4, 6 (0-based index)
@pytest.mark.parametrize("side", ["lower", "upper"])
def test_position_limits_hold_over_the_horizon(joint, side):
    """Near a limit of joint 2/4/6 the command never goes past it within the horizon T."""
    limit = KIN.lower_limits[joint] if side == "lower" else KIN.upper_limits[joint]
    inward = 1.0 if side == "lower" else -1.0
    q = Q_HOME.copy()
    q[joint] = limit + inward * 1e-4
    ctrl = _controller(q_start=q)
    T = SETTINGS.position_limit_horizon_s
    active = 0
    for phi in np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False):
        for turn_rate in (SETTINGS.turn_rate_rad_s, -SETTINGS.turn_rate_rad_s):
            ctrl_t = _controller(q_start=q, turn_rate_rad_s=turn_rate)
            out = ctrl_t.update(ControllerInput(0.0, q, _axis_off(q, math.radians(4.0), phi)))
            assert out.ok, out.status
            assert inward * (q[joint] + T * out.dq[joint] - limit) >= -1e-12
            active += f"joint_{joint + 1} {side}" in out.diagnostics.active_constraints
    assert active > 0, "no case pushed against the limit: the test does not test it"
    # Closed loop: integrating the command never crosses the limit.
    dt = 0.002
    for k in range(300):
        out = ctrl.update(ControllerInput(k * dt, q, _axis_off(q, math.radians(4.0), 0.0)))
        q = q + out.dq * dt
        assert inward * (q[joint] - limit) >= -1e-9


def test_joint_reading_past_a_limit_stays_feasible_and_does_not_go_further():
    q = Q_HOME.copy()
    q[3] = KIN.lower_limits[3] - 0.01  # 0.01 rad past the limit of joint 4
    out = _controller(q_start=q).update(ControllerInput(0.0, q, _axis_off(q, 0.05)))
    assert out.ok, out.status
    assert out.dq[3] >= -1e-12


def _closed_loop(ctrl, q, z_valve, seconds, dt=0.002):
    """Integrate q += dq dt with a fixed valve axis; per-tick (t, tilt error, q, dq)."""
    log = []
    for k in range(round(seconds / dt)):
        out = ctrl.update(ControllerInput(k * dt, q, z_valve))
        assert out.ok, out.status
        log.append((k * dt, out.diagnostics.tilt_error_rad, q, out))
        q = q + out.dq * dt
    return log, q


def test_total_tilt_limit_stops_tilting_away():
    limit = math.radians(1.0)
    ctrl = _controller(max_total_tilt_rad=limit)
    z_valve = _axis_off(Q_HOME, math.radians(3.0))
    log, _ = _closed_loop(ctrl, Q_HOME.copy(), z_valve, 1.5)
    total = np.array([entry[3].diagnostics.total_tilt_rad for entry in log])
    assert total.max() <= limit + 1e-5
    assert total[-1] == pytest.approx(limit, abs=1e-4)
    assert "total_tilt upper" in log[-1][3].diagnostics.active_constraints
    # Starting *beyond* the limit (tilted 2° by an unlimited run): no further tilting away.
    log, q_far = _closed_loop(_controller(), Q_HOME.copy(), z_valve, 1.0)
    far = ToolState.at(KIN, q_far)
    z0 = _frame(Q_HOME)[0][:, 2]
    assert math.degrees(math.acos(far.z_gripper_base @ z0)) > 1.5
    out = ctrl.update(ControllerInput(0.0, q_far, _axis_off(Q_HOME, math.radians(6.0))))
    assert out.ok, out.status
    axis = np.cross(z0, far.z_gripper_base)
    axis /= np.linalg.norm(axis)
    assert axis @ (far.J_omega @ out.dq) <= 1e-6  # d/dt ∠(z_G, z_G,start) ≤ 0


def test_total_shift_limit():
    limit = 2.0e-3
    ctrl = _controller(max_total_shift_m=limit)
    q = Q_HOME.copy()
    R, p0 = _frame(q)
    dt = 0.002
    for k in range(400):  # 0.8 s at 5 mm/s would be 4 mm
        out = ctrl.update(ControllerInput(k * dt, q, force_valve_base=1000.0 * R[:, 0]))
        assert out.ok, out.status
        q = q + out.dq * dt
        assert np.linalg.norm(_frame(q)[1] - p0) <= limit + 1e-5
    assert np.linalg.norm(_frame(q)[1] - p0) == pytest.approx(limit, abs=2e-5)
    assert "total_shift upper" in out.diagnostics.active_constraints


def test_tilt_error_decays_while_turning():
    """Valve axis fixed 3° from z_G: rate-limited at max_tilt_rate, then exponential at the
    gain. (At 4°/s: at the default 8°/s the turn plus the tilt need more than joint 7's
    velocity bound at HOME_Q, and the QP tilts at ~7°/s — a limit, not the tilt law.)"""
    rate = math.radians(4.0)
    ctrl = _controller(max_tilt_rate_rad_s=rate)
    q0 = Q_HOME.copy()
    R0 = _frame(q0)[0]
    z_valve = _axis_off(q0, math.radians(3.0))
    log, q_end = _closed_loop(ctrl, q0, z_valve, 2.0)
    t = np.array([e[0] for e in log])
    err = np.array([e[1] for e in log])
    gain = SETTINGS.tilt_gain_per_s
    saturated = err > 1.1 * rate / gain
    slope = np.polyfit(t[saturated], err[saturated], 1)[0]
    assert slope == pytest.approx(-rate, rel=0.02)
    # (above the solver's floor, ~1e-7 rad: at 12/s the error gets there within 1.5 s)
    late = (err < 0.9 * rate / gain) & (t > t[saturated][-1] + 0.05) & (err > 1e-6)
    log_slope = np.polyfit(t[late], np.log(err[late]), 1)[0]
    assert log_slope == pytest.approx(-gain, rel=0.05)
    # ... while turning at the commanded rate the whole time.
    for _, _, q, out in log[::50]:
        state = ToolState.at(KIN, q)
        turn = state.z_gripper_base @ (state.J_omega @ out.dq)
        assert turn == pytest.approx(SETTINGS.turn_rate_rad_s, abs=1e-5)
    R_end = _frame(q_end)[0]
    x_end = R_end[:, 0] - (R_end[:, 0] @ R0[:, 2]) * R0[:, 2]
    turned = math.atan2(x_end @ R0[:, 1], x_end @ R0[:, 0])
    assert turned == pytest.approx(SETTINGS.turn_rate_rad_s * 2.0, rel=0.01)


def test_posture_acts_in_the_null_space_only():
    q_start = Q_HOME.copy()
    q = q_start + np.array([0.05, -0.04, 0.03, 0.05, -0.05, 0.04, 0.0])
    with_posture = _controller(q_start=q_start).update(ControllerInput(0.0, q, turn=False))
    without = _controller(q_start=q_start, weight_posture=0.0).update(
        ControllerInput(0.0, q, turn=False)
    )
    J = KIN.tool_jacobian(q)
    np.testing.assert_allclose(J @ with_posture.dq, 0.0, atol=1e-6)  # tasks still hold
    np.testing.assert_allclose(without.dq, 0.0, atol=1e-6)
    assert np.linalg.norm(with_posture.dq) > 1e-4
    assert with_posture.dq @ (q_start - q) > 0  # towards the start posture


def test_task_and_limit_pieces_add_up_to_the_composed_qp():
    """Each task's (H, g) piece (Pink style) sums to the composed H, g; each limit's rows are
    A's rows, in order after the joint box."""
    ctrl = _controller()
    q = Q_HOME + 0.01
    state = ToolState.at(KIN, q)
    R, _ = _frame(q)
    tick = Tick.at(state, valve_axis=_axis_off(q, 0.02), force=8.0 * R[:, 0])
    qp = ctrl.composer.compose(tick)
    pieces = [task.qp_objective(tick) for task in ctrl.tasks]
    np.testing.assert_allclose(qp.H, sum(p[0] for p in pieces), rtol=0, atol=1e-12)
    np.testing.assert_allclose(qp.g, sum(p[1] for p in pieces), rtol=0, atol=1e-12)
    rows = [lim.rows(tick) for lim in ctrl.limits]  # the joint box first
    np.testing.assert_allclose(qp.A, np.vstack([r[0] for r in rows]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(qp.lower, np.concatenate([r[1] for r in rows]))
    np.testing.assert_array_equal(qp.upper, np.concatenate([r[2] for r in rows]))


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"q": np.r_[np.nan, Q_HOME[1:]]}, "q"),
        ({"valve_axis_base": [0.0, np.nan, 1.0]}, "valve_axis_base"),
        ({"force_valve_base": [np.inf, 0.0, 0.0]}, "force_valve_base"),
        ({"t": math.nan}, "t"),
        ({"valve_axis_base": [0.0, 0.0, 0.0]}, "valve_axis_base"),
        ({"tilt_rate_base": [0.0, np.nan, 0.0]}, "tilt_rate_base"),
    ],
)
def test_bad_input_gives_a_safe_zero_command(changes, reason):
    ctrl = _controller()
    kwargs = {"t": 0.0, "q": Q_HOME, **changes}
    out = ctrl.update(ControllerInput(**kwargs))
    assert not out.ok
    assert reason in out.status
    np.testing.assert_array_equal(out.dq, np.zeros(7))
    assert ctrl.last_output is out
    assert ctrl.update(ControllerInput(0.001, Q_HOME)).ok  # and it recovers


def test_solver_failure_and_exception_give_a_safe_zero_command(monkeypatch):
    out = _controller(solver_max_iter=1).update(
        ControllerInput(0.0, Q_HOME, _axis_off(Q_HOME, 0.05))
    )
    assert not out.ok
    assert "QP" in out.status
    np.testing.assert_array_equal(out.dq, np.zeros(7))

    ctrl = _controller()

    def boom(**_):
        raise RuntimeError("solver crashed")

    class CrashingExtension:  # the private fast path calls the extension's solve()
        def __init__(self, ext):
            self._ext = ext

        def __getattr__(self, name):
            return boom if name == "solve" else getattr(self._ext, name)

    monkeypatch.setattr(ctrl.backend._osqp, "solve", boom)
    if ctrl.backend.fast_path:
        monkeypatch.setattr(ctrl.backend, "_ext", CrashingExtension(ctrl.backend._ext))
    out = ctrl.update(ControllerInput(0.0, Q_HOME))
    assert not out.ok
    assert "solver crashed" in out.status
    np.testing.assert_array_equal(out.dq, np.zeros(7))
    # ... and the next tick, with the solver healthy again, solves.
    monkeypatch.undo()
    assert ctrl.update(ControllerInput(0.001, Q_HOME)).ok


def _qpsolvers_backends():
    import qpsolvers

    return [f"qpsolvers:{name}" for name in sorted(qpsolvers.available_solvers)]


@pytest.mark.parametrize("backend", _qpsolvers_backends())
def test_osqp_persistent_and_qpsolvers_agree(backend):
    persistent, other = _controller(), _controller(backend=backend)
    q = Q_HOME.copy()
    R, _ = _frame(q)
    for k, angle_deg in enumerate([0.3, 5.0, 0.0, 1.0]):  # incl. a saturated tilt rate
        inp = ControllerInput(k * 1e-3, q, _axis_off(q, math.radians(angle_deg), k), 10 * R[:, 1])
        a, b = persistent.update(inp), other.update(inp)
        assert a.ok, a.status
        assert b.ok, b.status
        np.testing.assert_allclose(a.dq, b.dq, atol=1e-4)
        q = q + a.dq * 0.01


def test_settings_and_inputs_are_validated():
    # (the settings' bounds are the schema's: tests/test_hostile_config.py)
    with pytest.raises(ValueError, match="not installed"):
        _controller(backend="qpsolvers:no_such_solver")
    with pytest.raises(ValueError, match="shape"):
        ControllerInput(0.0, np.zeros(6))
    with pytest.raises(TypeError, match="missing"):  # no defaults: the configuration has them
        ControllerSettings()
    with pytest.raises(ValueError, match="not both"):
        ControllerInput(0.0, Q_HOME, valve_axis_base=[0, 0, 1], tilt_rate_base=[0.01, 0, 0])


def _reference_qp(ctrl, inp):
    """The QP of docs/controller.md derived again with plain NumPy (np.cross, np.linalg) from
    the public kinematics: ``(H, g, A, lower, upper)`` and the references."""
    s = ctrl.settings
    q = inp.q
    J = KIN.tool_jacobian(q)
    J_v, J_w = J[:3], J[3:]
    R, p = _frame(q)
    z = R[:, 2]

    def clip(v, limit):
        n = np.linalg.norm(v)
        return v * (limit / n) if n > limit else v

    tilt_error = math.nan
    if inp.tilt_rate_base is not None:
        w = np.asarray(inp.tilt_rate_base)
        omega = clip(w - (w @ z) * z, s.max_tilt_rate_rad_s)
    elif inp.valve_axis_base is not None:
        z_v = inp.valve_axis_base / np.linalg.norm(inp.valve_axis_base)
        z_v = z_v if z_v @ z >= 0 else -z_v
        axis = np.cross(z, z_v)
        sin = np.linalg.norm(axis)
        rotation = axis / sin * math.atan2(sin, z @ z_v) if sin > 1e-12 else np.zeros(3)
        tilt_error = np.linalg.norm(rotation)
        omega = clip(s.tilt_gain_per_s * rotation, s.max_tilt_rate_rad_s)
    else:
        omega = np.zeros(3)
    e1 = omega / np.linalg.norm(omega) if np.linalg.norm(omega) > 1e-12 else R[:, 0]
    e2 = np.cross(z, e1)
    E_w = np.stack([e1 @ J_w, e2 @ J_w])
    f = inp.force_valve_base
    v_lat, w_lat = np.zeros(3), np.zeros(3)
    if f is not None:  # k (I + C6 K6) [P⊥ f; 0], ⊥ z_G, k = k_f clipped on |v|
        P = np.eye(3) - np.outer(z, z)
        C6 = s.arm_joint_compliance_rad_per_Nm * J @ J.T
        u = np.concatenate([P @ f, np.zeros(3)])
        u += C6[:, :3] @ (s.contact_lateral_stiffness_N_per_m * (P @ f))
        v_lat, w_lat = P @ u[:3], P @ u[3:]
        k = s.force_gain_m_per_Ns
        if k * np.linalg.norm(v_lat) > s.max_lateral_speed_m_s:
            k = s.max_lateral_speed_m_s / np.linalg.norm(v_lat)
        v_lat, w_lat = k * v_lat, k * w_lat
    error = ctrl.q_start - q
    error = np.where(KIN.continuous, np.mod(error + np.pi, 2 * np.pi) - np.pi, error)
    dq_posture = s.posture_gain_per_s * np.array(s.posture_joints, dtype=float) * error
    N = np.eye(7) - J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), J)
    turn = s.turn_rate_rad_s if inp.turn else 0.0
    terms = [
        (s.weight_turn, (z @ J_w)[None], np.array([turn])),
        (s.weight_tilt, E_w, np.array([e1 @ (omega + w_lat), e2 @ (omega + w_lat)])),
        (s.weight_translation, J_v, v_lat),
        (s.weight_posture, N, N @ dq_posture),
        (s.damping, np.eye(7), np.zeros(7)),
    ]
    H = sum(w * C.T @ C for w, C, _ in terms)
    g = -sum(w * C.T @ v for w, C, v in terms)

    T = s.position_limit_horizon_s
    v_max = s.velocity_scale * KIN.velocity_limits
    upper_q = np.minimum(v_max, np.maximum((KIN.upper_limits - q) / T, 0.0))
    lower_q = np.maximum(-v_max, np.minimum((KIN.lower_limits - q) / T, 0.0))
    rows, lower, upper = [np.eye(7), E_w], [lower_q], [upper_q]
    lower.append(np.full(2, -s.max_tilt_rate_rad_s))
    upper.append(np.full(2, s.max_tilt_rate_rad_s))
    axis = np.cross(ctrl.z_start_base, z)
    total_tilt = math.atan2(np.linalg.norm(axis), z @ ctrl.z_start_base)
    shift = p - ctrl.p_start_base
    for direction, J_part, value, limit in (
        (axis, J_w, total_tilt, s.max_total_tilt_rad),
        (shift, J_v, np.linalg.norm(shift), s.max_total_shift_m),
    ):
        n = np.linalg.norm(direction)
        rows.append((direction / n @ J_part)[None] if n > 1e-12 else np.zeros((1, 7)))
        lower.append([-np.inf])
        upper.append([max(0.0, (limit - value) / T) if n > 1e-12 else np.inf])
    refs = {
        "tilt_error_rad": tilt_error,
        "omega_tilt_base": omega,
        "v_lateral_base": v_lat,
        "omega_lateral_base": w_lat,
        "total_tilt_rad": total_tilt,
        "total_shift_m": np.linalg.norm(shift),
    }
    return (H, g, np.vstack(rows), np.concatenate(lower), np.concatenate(upper)), refs


def _random_inputs(rng, n, q_start):
    """Varied ticks: at q_start (no total tilt/shift direction), axis none/aligned/flipped/
    saturating, a demanded tilt rate (with a part along z_G, some clipped), force none/
    clipped, q near and past limits, continuous joints a turn or more away from the start
    (posture wrap), turn off."""
    lo, hi = KIN.lower_limits, KIN.upper_limits
    yield ControllerInput(0.0, q_start, _frame(q_start)[0][:, 2], [1.0, 2.0, 3.0])
    yield ControllerInput(0.0, q_start, _axis_off(q_start, 0.01), None, turn=False)
    for k in range(n):
        q = Q_HOME + rng.uniform(-0.4, 0.4, 7)
        if k % 5 == 1:
            j = rng.choice([1, 3, 5])
            q[j] = (lo[j], hi[j])[rng.integers(2)] + rng.uniform(-0.02, 0.02)
        if k % 7 == 2:
            q[rng.choice([0, 2, 4, 6])] += rng.choice([-1, 1]) * rng.uniform(3.0, 9.0)
        R, _ = _frame(q)
        kind = k % 7
        axis = demand = None
        if kind == 1:
            axis = R[:, 2].copy()  # aligned: no tilt direction
        elif kind == 6:
            demand = rng.normal(0.0, 0.03, 3)
        elif kind != 0:
            angle = math.radians(rng.uniform(0.0, 12.0))
            axis = _axis_off(q, angle, rng.uniform(0.0, 2.0 * math.pi)) * rng.uniform(0.5, 3.0)
            if kind == 3:
                axis = -axis  # against z_G: the same line
        force = None if k % 4 == 0 else rng.normal(0.0, 30.0, 3) * rng.choice([0.1, 1.0, 10.0])
        yield ControllerInput(k * 1e-3, q, axis, force, turn=bool(k % 3), tilt_rate_base=demand)


@pytest.mark.parametrize(
    "compliance", [0.0, controller_settings(AlignConfig()).arm_joint_compliance_rad_per_Nm]
)
def test_composed_qp_is_the_documented_qp(compliance):
    """The QP the controller composes (and solves) equals the one derived again from the
    formulas of docs/controller.md with plain NumPy, on a few hundred varied ticks, on a
    rigid arm and with the compliant arm's lateral law (shift and its rotation)."""
    rng = np.random.default_rng(7)
    q_start = Q_HOME + rng.uniform(-0.05, 0.05, 7)
    ctrl = _controller(q_start=q_start, arm_joint_compliance_rad_per_Nm=compliance)
    for inp in _random_inputs(rng, 300, q_start):
        (H, g, A, lower, upper), refs = _reference_qp(ctrl, inp)
        state = ToolState.at(KIN, inp.q)
        tick = Tick.at(
            state, inp.t, inp.valve_axis_base, inp.force_valve_base, inp.tilt_rate_base, inp.turn
        )
        qp = ctrl.composer.compose(tick)
        np.testing.assert_allclose(np.triu(qp.H), np.triu(H), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(qp.g, g, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(qp.A, A, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(qp.lower, lower, rtol=1e-12, atol=0)
        np.testing.assert_allclose(qp.upper, upper, rtol=1e-12, atol=0)
        out = ctrl.update(inp)  # (a jump this large may exceed the iteration cap: still reported)
        for name, value in refs.items():
            np.testing.assert_allclose(
                getattr(out.diagnostics, name), value, rtol=1e-10, atol=1e-15, err_msg=name
            )


def _public_api_controller(monkeypatch, **changes):
    """A controller built while osqp reports a release the fast path was not verified on."""
    with monkeypatch.context() as patch:
        patch.setattr(osqp, "__version__", "99.0.0")
        return _controller(**changes)


def test_fast_path_and_public_osqp_api_give_the_same_command(monkeypatch):
    """The 1 kHz path (private OSQP calls) and the public OSQP.update / solve on the same
    composed QPs: the same dq (1e-9), iterations and active rows, tick after tick."""
    rng = np.random.default_rng(11)
    q_start = Q_HOME + rng.uniform(-0.05, 0.05, 7)
    fast = _controller(q_start=q_start)
    if not fast.backend.fast_path:
        pytest.skip(f"osqp {osqp.__version__}: the private fast path is not verified here")
    public = _public_api_controller(monkeypatch, q_start=q_start)
    assert not public.backend.fast_path
    for inp in _random_inputs(rng, 300, q_start):
        a, b = fast.update(inp), public.update(inp)
        assert a.ok, a.status
        assert b.ok, b.status
        np.testing.assert_allclose(a.dq, b.dq, rtol=0, atol=1e-9)
        assert a.diagnostics.iterations == b.diagnostics.iterations
        assert a.diagnostics.active_constraints == b.diagnostics.active_constraints


def test_unknown_osqp_version_falls_back_to_the_public_api(monkeypatch):
    """The private calls are used only on a verified osqp release; any other gets the public
    OSQP.update / OSQP.solve every tick, and solves."""
    calls = {"update": 0, "solve": 0}

    def counted(name):
        method = getattr(osqp.OSQP, name)

        @functools.wraps(method)  # keeps the signature the backend inspects
        def wrapper(self, *args, **kwargs):
            calls[name] += 1
            return method(self, *args, **kwargs)

        return wrapper

    monkeypatch.setattr(osqp.OSQP, "update", counted("update"))
    monkeypatch.setattr(osqp.OSQP, "solve", counted("solve"))
    assert not qp_backend.osqp_fast_path_verified("99.0.0")
    ctrl = _public_api_controller(monkeypatch)
    assert not ctrl.backend.fast_path
    assert ctrl.backend.osqp_version == "99.0.0"
    for k in range(5):
        out = ctrl.update(ControllerInput(k * 1e-3, Q_HOME, _axis_off(Q_HOME, 0.02)))
        assert out.ok, out.status
    assert calls == {"update": 5, "solve": 5}
    if qp_backend.osqp_fast_path_verified(osqp.__version__):
        calls.update(update=0, solve=0)
        fast = _controller()
        assert fast.backend.fast_path
        assert fast.update(ControllerInput(0.0, Q_HOME, _axis_off(Q_HOME, 0.02))).ok
        assert calls == {"update": 0, "solve": 0}


def test_private_osqp_update_with_another_signature_falls_back_to_the_public_one():
    """A verified release whose private extension takes other arguments after all (a patched
    build) must not stop the arm: that tick and the next use the public API."""
    ctrl = _controller()
    if not ctrl.backend.fast_path:
        pytest.skip("this osqp has no verified private extension path")

    class Renamed:
        def update_data_vec(self, **_):
            raise TypeError("unexpected keyword argument")

        update_data_mat = update_data_vec

    ctrl.backend._ext = Renamed()
    out = ctrl.update(ControllerInput(t=0.0, q=Q_HOME))
    assert out.ok, out.status
    assert not ctrl.backend.fast_path
    assert ctrl.update(ControllerInput(t=0.001, q=Q_HOME)).ok


def test_kinematics_that_differ_from_the_pinocchio_shortcut_are_used_as_they_are():
    """A kinematics model whose tool_pose_and_jacobian differs from the Pinocchio calls of the
    shortcut (here: J scaled by 1.1) is called as it is: the command equals the one from
    its own pose and Jacobian handed in as ``tool``, and differs from the unscaled one."""

    class Scaled(Gen3Kinematics):
        def tool_pose_and_jacobian(self, q):
            pose, J = super().tool_pose_and_jacobian(q)
            return pose, 1.1 * J

    kin = Scaled()
    computed, given, plain = (_controller(kinematics=k) for k in (kin, kin, KIN))
    rng = np.random.default_rng(3)
    differs = 0
    for inp in _random_inputs(rng, 30, Q_HOME):
        pose, J = kin.tool_pose_and_jacobian(inp.q)
        a = computed.update(inp)
        b = given.update(replace(inp, tool=(pose.rotation, pose.translation, J)))
        assert a.ok, a.status
        np.testing.assert_array_equal(a.dq, b.dq)
        differs += not np.allclose(a.dq, plain.update(inp).dq, atol=1e-6)
    assert differs > 10


def test_tilt_rate_is_the_gain_times_the_error_clipped_to_the_max_rate():
    error = np.array([0.01, -0.02, 0.005])  # rad
    np.testing.assert_allclose(tilt_rate(error, 2.0, 1.0), 2.0 * error, rtol=1e-15)
    clipped = tilt_rate(error, 2.0, 0.01)
    assert np.linalg.norm(clipped) == pytest.approx(0.01, rel=1e-14)
    np.testing.assert_allclose(clipped / 0.01, error / np.linalg.norm(error), rtol=1e-14)
    np.testing.assert_array_equal(tilt_rate(np.zeros(3), 2.0, 0.01), np.zeros(3))
    np.testing.assert_array_equal(tilt_rate(error, 0.0, 0.01), np.zeros(3))


@pytest.mark.parametrize("dim", [2, 3])
def test_tilt_rate_on_a_batch_is_one_call_per_point(dim):
    """Per-point gains and limits broadcast over the leading axis (the reduced loop's use);
    clipped, unclipped and zero points alike."""
    rng = np.random.default_rng(dim)
    errors = rng.normal(0.0, 0.05, (60, dim))
    errors[::7] = 0.0
    gains, limits = rng.uniform(0.0, 5.0, 60), rng.uniform(0.01, 0.1, 60)
    batch = tilt_rate(errors, gains, limits)
    each = np.array(
        [tilt_rate(e, float(k), float(m)) for e, k, m in zip(errors, gains, limits, strict=True)]
    )
    np.testing.assert_allclose(batch, each, rtol=1e-14, atol=1e-300)
    clipped = np.linalg.norm(gains[:, None] * errors, axis=1) > limits
    assert 10 < clipped.sum() < 50  # both cases exercised
    scalar = tilt_rate(errors, 2.0, 0.05)
    np.testing.assert_allclose(scalar, tilt_rate(errors, np.full(60, 2.0), 0.05), rtol=1e-15)


def test_a_demanded_tilt_rate_commands_what_the_equivalent_valve_axis_does():
    """``tilt_rate_base = ω`` (⊥ z_G) gives the command of the valve axis exp(ω/k_tilt) z_G
    the tilt law would chase at ω (how the admittance baseline used to drive the QP), below and
    above the rate clip; a component along z_G is ignored; no tilt error is reported."""
    R, _ = _frame(Q_HOME)
    z = R[:, 2]
    for omega in (0.01 * (0.6 * R[:, 0] + 0.8 * R[:, 1]), 0.2 * R[:, 1]):
        axis = pin.exp3(omega / SETTINGS.tilt_gain_per_s) @ z
        a = _controller().update(ControllerInput(0.0, Q_HOME, tilt_rate_base=omega + 0.3 * z))
        b = _controller().update(ControllerInput(0.0, Q_HOME, valve_axis_base=axis))
        assert a.ok, a.status
        assert b.ok, b.status
        np.testing.assert_allclose(a.dq, b.dq, rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            a.diagnostics.omega_tilt_base, b.diagnostics.omega_tilt_base, rtol=0, atol=1e-15
        )
        assert np.linalg.norm(a.diagnostics.omega_tilt_base) <= SETTINGS.max_tilt_rate_rad_s * (
            1 + 1e-12
        )
        assert math.isnan(a.diagnostics.tilt_error_rad)


def test_the_tilt_integral_adds_ki_times_the_error_time_integral_inside_its_zone_only():
    """PI tilt law: at a fixed error γ â (inside the zone) the demanded ω_tilt after n ticks of
    dt is (k_p + k_i (n − 1) dt) γ â (rectangle rule, the first tick starts the integral); an
    error outside the zone resets it to the proportional law; k_i = 0 is the P law."""
    ki, dt = 30.0, 0.001
    ctrl = _controller(tilt_integral_gain_per_s2=ki, tilt_integral_zone_rad=math.radians(0.1))
    z_valve = _axis_off(Q_HOME, math.radians(0.05), phi_rad=0.3)
    R, _ = _frame(Q_HOME)
    error = tilt_rotation_vector(R[:, 2], z_valve)
    for n in range(1, 101):
        out = ctrl.update(ControllerInput((n - 1) * dt, Q_HOME, z_valve, turn=False))
    expected = (SETTINGS.tilt_gain_per_s + ki * 99 * dt) * error
    np.testing.assert_allclose(out.diagnostics.omega_tilt_base, expected, rtol=1e-9, atol=1e-15)
    far = _axis_off(Q_HOME, math.radians(0.3), phi_rad=0.3)  # outside the zone: reset
    ctrl.update(ControllerInput(0.1, Q_HOME, far, turn=False))
    out = ctrl.update(ControllerInput(0.101, Q_HOME, far, turn=False))
    proportional = SETTINGS.tilt_gain_per_s * tilt_rotation_vector(R[:, 2], far)
    np.testing.assert_allclose(out.diagnostics.omega_tilt_base, proportional, rtol=1e-9)
    p_only = _controller(tilt_integral_gain_per_s2=0.0)
    for n in range(5):
        out = p_only.update(ControllerInput(n * dt, Q_HOME, z_valve, turn=False))
    np.testing.assert_allclose(
        out.diagnostics.omega_tilt_base, SETTINGS.tilt_gain_per_s * error, rtol=1e-9
    )
