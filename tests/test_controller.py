"""QP admittance controller: what the command does to the tool, at the Gen3 Home pose.

Tolerances: the OSQP tolerance is 1e-5, so velocities are compared to ~1e-5 (rad/s, or
1e-6 m/s); closed-loop rates to a few per cent (Euler integration at 2 ms).
"""

import math

import numpy as np
import pytest

from align_ctrl.controller import (
    ControllerInput,
    ControllerSettings,
    QPAdmittanceController,
    ToolState,
    tilt_rotation_vector,
    time_controller,
)
from align_ctrl.gen3 import HOME_Q
from align_ctrl.kinematics import Gen3Kinematics

KIN = Gen3Kinematics()
Q_HOME = np.array(HOME_Q)
SETTINGS = ControllerSettings()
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


def _controller(q_start=Q_HOME, **changes):
    return QPAdmittanceController(KIN, ControllerSettings(**changes), q_start)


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


def test_tilt_rate_bound_when_gain_demands_more():
    ctrl = _controller()
    z = _frame(Q_HOME)[0][:, 2]
    z_valve = _axis_off(Q_HOME, math.radians(5.0), phi_rad=2.0)  # gain × 5° = 10°/s > 2°/s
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
    """Valve axis fixed 3° from z_G: rate-limited at 2°/s, then exponential at the gain."""
    ctrl = _controller()
    q0 = Q_HOME.copy()
    R0 = _frame(q0)[0]
    z_valve = _axis_off(q0, math.radians(3.0))
    log, q_end = _closed_loop(ctrl, q0, z_valve, 2.0)
    t = np.array([e[0] for e in log])
    err = np.array([e[1] for e in log])
    gain, rate = SETTINGS.tilt_gain_per_s, SETTINGS.max_tilt_rate_rad_s
    saturated = err > 1.1 * rate / gain
    slope = np.polyfit(t[saturated], err[saturated], 1)[0]
    assert slope == pytest.approx(-rate, rel=0.02)
    late = (err < 0.9 * rate / gain) & (t > t[saturated][-1] + 0.05)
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


def test_task_pieces_add_up_to_the_qp():
    """Each task's (H, g) piece (Pink style) sums to the QP the controller solves."""
    ctrl = _controller()
    q = Q_HOME + 0.01
    state = ToolState.at(KIN, q)
    R, _ = _frame(q)
    refs = ctrl._references(state, _axis_off(q, 0.02), 8.0 * R[:, 0], True)
    H, g, *_ = ctrl._assemble(state, refs)
    pieces = [task.qp_objective(state, refs) for task in ctrl.tasks]
    np.testing.assert_allclose(H, sum(p[0] for p in pieces), atol=1e-12)
    np.testing.assert_allclose(g, sum(p[1] for p in pieces), atol=1e-12)


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"q": np.r_[np.nan, Q_HOME[1:]]}, "q"),
        ({"valve_axis_base": [0.0, np.nan, 1.0]}, "valve_axis_base"),
        ({"force_valve_base": [np.inf, 0.0, 0.0]}, "force_valve_base"),
        ({"t": math.nan}, "t"),
        ({"valve_axis_base": [0.0, 0.0, 0.0]}, "valve_axis_base"),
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

    monkeypatch.setattr(ctrl._osqp, "solve", boom)
    if ctrl._osqp_ext is not None:
        monkeypatch.setattr(ctrl, "_osqp_ext", CrashingExtension(ctrl._osqp_ext))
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


def test_settings_are_validated():
    with pytest.raises(ValueError, match="tilt_gain_per_s"):
        ControllerSettings(tilt_gain_per_s=-1.0)
    with pytest.raises(ValueError, match="velocity_scale"):
        ControllerSettings(velocity_scale=1.5)
    with pytest.raises(ValueError, match="max_total_tilt_rad"):
        ControllerSettings(max_total_tilt_rad=math.nan)
    with pytest.raises(ValueError, match="backend"):
        ControllerSettings(backend="cvxpy")
    with pytest.raises(ValueError, match="posture_joints"):
        ControllerSettings(posture_joints=(True, False))
    with pytest.raises(ValueError, match="not installed"):
        _controller(backend="qpsolvers:no_such_solver")
    with pytest.raises(ValueError, match="shape"):
        ControllerInput(0.0, np.zeros(6))


def test_time_controller_reports_percentiles():
    result = time_controller(n_ticks=20, warmup=2)
    assert result["failures"] == 0
    assert 0 < result["median_us"] <= result["p99_us"] <= result["max_us"]


def _random_inputs(rng, n, q_start):
    """Varied ticks: at q_start (no total tilt/shift direction), axis none/aligned/flipped/
    saturating, force none/clipped, q near and past limits, continuous joints a turn or more
    away from the start (posture wrap), turn off."""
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
        kind = k % 6
        if kind == 0:
            axis = None
        elif kind == 1:
            axis = R[:, 2].copy()  # aligned: no tilt direction
        else:
            angle = math.radians(rng.uniform(0.0, 12.0))
            axis = _axis_off(q, angle, rng.uniform(0.0, 2.0 * math.pi)) * rng.uniform(0.5, 3.0)
            if kind == 3:
                axis = -axis  # against z_G: the same line
        force = None if k % 4 == 0 else rng.normal(0.0, 30.0, 3) * rng.choice([0.1, 1.0, 10.0])
        yield ControllerInput(k * 1e-3, q, axis, force, turn=bool(k % 3))


def test_fused_osqp_assembly_equals_the_task_classes():
    """The fused OSQP path builds the same P, q, A, l, u as the task and constraint classes."""
    rng = np.random.default_rng(7)
    q_start = Q_HOME + rng.uniform(-0.05, 0.05, 7)
    fused = _controller(q_start=q_start)
    reference = _controller(q_start=q_start)
    assert fused._fused
    for inp in _random_inputs(rng, 300, q_start):
        assert fused.update(inp).ok
        state = ToolState.at(KIN, inp.q)
        z_valve = inp.valve_axis_base
        if z_valve is not None:
            z_valve = z_valve / np.linalg.norm(z_valve)
            z_valve = z_valve if z_valve @ state.z_gripper_base >= 0 else -z_valve
        refs = reference._references(state, z_valve, inp.force_valve_base, inp.turn)
        H, g, A, lower, upper = reference._assemble(state, refs)
        big = 1e30  # OSQP_INFTY: OSQP clips infinite bounds to it
        np.testing.assert_allclose(fused._Px, H[fused._P_rows, fused._P_cols], rtol=0, atol=1e-12)
        np.testing.assert_allclose(fused._g, g, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fused._Ax, A[fused._A_rows, fused._A_cols], rtol=0, atol=1e-12)
        np.testing.assert_allclose(fused._lower_f, np.maximum(lower, -big), rtol=1e-12, atol=0)
        np.testing.assert_allclose(fused._upper_f, np.minimum(upper, big), rtol=1e-12, atol=0)


def test_fused_osqp_path_gives_the_reference_command():
    """Fused path vs the task classes on the same OSQP workspace settings: same dq (1e-9)."""
    rng = np.random.default_rng(11)
    q_start = Q_HOME + rng.uniform(-0.05, 0.05, 7)
    fused = _controller(q_start=q_start)
    reference = _controller(q_start=q_start)
    reference._fused = False  # _references + _assemble + _solve_osqp
    for inp in _random_inputs(rng, 300, q_start):
        a, b = fused.update(inp), reference.update(inp)
        assert a.ok, a.status
        assert b.ok, b.status
        np.testing.assert_allclose(a.dq, b.dq, rtol=0, atol=1e-9)
        da, db = a.diagnostics, b.diagnostics
        assert da.active_constraints == db.active_constraints
        assert da.iterations == db.iterations
        np.testing.assert_allclose(
            [da.tilt_error_rad, da.total_tilt_rad, da.total_shift_m],
            [db.tilt_error_rad, db.total_tilt_rad, db.total_shift_m],
            rtol=1e-12,
            atol=1e-15,
        )
        np.testing.assert_allclose(da.omega_tilt_base, db.omega_tilt_base, rtol=0, atol=1e-15)
        np.testing.assert_allclose(da.v_lateral_base, db.v_lateral_base, rtol=0, atol=1e-15)


def test_fused_path_falls_back_to_the_public_kinematics_and_osqp_update():
    """A kinematics model whose tool_pose_and_jacobian differs from the Pinocchio calls the
    fused path would make (here: scaled J) is used as is; so is the public OSQP.update."""

    class Scaled(Gen3Kinematics):
        def tool_pose_and_jacobian(self, q):
            pose, J = super().tool_pose_and_jacobian(q)
            return pose, 1.1 * J

    kin = Scaled()
    fused = QPAdmittanceController(kin, SETTINGS, Q_HOME)
    fused._osqp_ext = None
    reference = QPAdmittanceController(kin, SETTINGS, Q_HOME)
    reference._fused = False
    rng = np.random.default_rng(3)
    for inp in _random_inputs(rng, 30, Q_HOME):
        a, b = fused.update(inp), reference.update(inp)
        assert a.ok, a.status
        np.testing.assert_allclose(a.dq, b.dq, rtol=0, atol=1e-9)


def test_private_osqp_update_with_another_signature_falls_back_to_the_public_one():
    """A future osqp whose private extension takes other arguments must not stop the arm."""
    from align_ctrl.controller import ControllerInput, QPAdmittanceController
    from align_ctrl.gen3 import HOME_Q
    from align_ctrl.kinematics import Gen3Kinematics

    ctrl = QPAdmittanceController(Gen3Kinematics(), q_start=np.array(HOME_Q))
    if ctrl._osqp_ext is None:
        pytest.skip("this osqp has no private extension path")

    class Renamed:
        def update_data_vec(self, **_):
            raise TypeError("unexpected keyword argument")

        update_data_mat = update_data_vec

    ctrl._osqp_ext = Renamed()
    out = ctrl.update(ControllerInput(t=0.0, q=np.array(HOME_Q)))
    assert out.ok, out.status
    assert ctrl._osqp_ext is None
