"""The closed loop on the spring-model world: robustness to sensor and model errors, a wrong k
belief right after readiness, kinematic model errors. (Apart from test_closed_loop.py so that
the two halves run on both workers; the limits' rule is that file's docstring.)"""

import pytest
from closed_loop_runs import DEFAULT, metrics, world

# variation, then limits, each about 2× what docs/closed_loop.md gives: final tilt (deg),
# convergence (s), |τ_xy| RMS over the last half turn (N·m).
ROBUSTNESS = {
    "latency-2ms": ({"world.sensor.latency_s": 0.002}, 0.0006, 3.0, 0.0003),
    "bias-0.05Nm": ({"world.sensor.bias": [0.0, 0.0, 0.0, 0.05, 0.0, 0.0]}, 0.0006, 3.0, 0.0003),
    # the controller's belief, the world keeps 1e4 N/m
    "k+40%": ({"contact.k": 1.4e4}, 0.0006, 3.0, 0.0003),
    "k-40%": ({"contact.k": 0.6e4}, 0.0006, 3.0, 0.0003),
    # believed at 0°
    "sensor-yaw-10deg": ({"world.sensor.mount_rpy_deg": [0.0, 0.0, -10.0]}, 0.009, 9.0, 0.08),
    "bearing-friction": ({"world.valve.coulomb_Nm": 0.02}, 0.0006, 3.0, 0.0003),
    "ft-gain-error": (
        {"world.sensor.gain": [1.03, 0.97, 1.0, 1.02, 0.98, 1.0]},
        0.0007,
        5.0,
        0.002,
    ),
}


@pytest.mark.parametrize("case", list(ROBUSTNESS))
def test_robust_to_sensor_and_model_errors(case):
    variation, max_final_deg, max_convergence_s, max_torque_Nm = ROBUSTNESS[case]
    m, run = metrics(world(200.0, **variation))
    assert m["misalignment_final_deg"] < max_final_deg
    assert m["convergence_time_s"] is not None
    assert m["convergence_time_s"] < max_convergence_s
    assert m["lateral_force_final_N"] < 0.003
    assert m["torque_rms_last_half_turn_Nm"] < max_torque_Nm
    assert m["turns"] > 0.99
    assert m["joint_limit_violations"] == 0
    assert m["qp_failures"] == 0
    assert run.stop_reason is None
    assert not run.events
    assert run.estimate_ready[-1]


def test_a_wrong_k_belief_right_after_readiness_raises_no_false_alarm():
    """The k ± 40 % envelope's row that once stopped: 0.3° at 280°, grasp offset (5, 0, 0) mm,
    k believed at 0.6×. The controller starts to tilt at readiness; the wrong K mispredicts
    the torque of that tilt by a steady 0.1 N·m, which an alarm whose K allowance is sized on
    the tilt spread of the fit's data (near zero then) takes for a model mismatch. The
    allowance measures the tilt's distance from the fit's data: no alarm, and the turn ends
    within 2× of what it gives (docs/benchmarks.md)."""
    config = world(280.0, **{"world.misalignment_deg": 0.3, "world.offset": [0.005, 0.0, 0.0]})
    m, run = metrics(config, **{"contact.k": 0.6 * DEFAULT.world.contact.k})
    assert run.stop_reason is None
    assert not run.events
    assert m["misalignment_final_deg"] < 0.0008
    assert m["lateral_force_final_N"] < 0.001
    assert m["turns"] > 0.99


def test_kinematic_model_error_still_converges_toward_alignment():
    """Controller on the nominal model while the arm is Table II: a steady fixed point of the
    kinematic error, within 2× of the README's 0.012°, the convergence, lateral force and last
    half turn's torque within 2× of docs/closed_loop.md's."""
    nominal = {"dq": [0.0] * 7, "dl": [[0.0] * 3] * 8}
    m, run = metrics(world(30.0, **{"robot.calibration": nominal}))
    assert m["misalignment_final_deg"] < 0.024
    assert m["misalignment_final_deg"] < m["misalignment_initial_deg"] / 40
    assert m["convergence_time_s"] is not None
    assert m["convergence_time_s"] < 4.8
    assert m["lateral_force_final_N"] < 0.035
    assert m["torque_rms_last_half_turn_Nm"] < 0.004
    assert m["turns"] > 0.99
    assert m["joint_limit_violations"] == 0
    assert m["qp_failures"] == 0
    assert run.stop_reason is None
    assert not run.events
