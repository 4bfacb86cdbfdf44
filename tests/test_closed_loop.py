"""The closed loop on the spring-model world: convergence in every direction, the grasp shift,
the estimator against the baselines (each run is one valve turn, 10 000 ticks of estimator +
QP + Ruckig + plant).

Limits: the figures docs/closed_loop.md and the README state, each held within 2×: final tilt,
lateral force, convergence (tilt below 0.1°), the torque over the last half turn (from ≈ 1 N·m
over the first), a completed turn, no alarm or stop.
"""

import pytest
from closed_loop_runs import metrics, world


@pytest.mark.parametrize("direction_deg", range(0, 360, 45))
def test_one_turn_removes_a_5_degree_misalignment_in_every_direction(direction_deg):
    """5° geometric misalignment (the compliant arm settles to 3.7–5.0° on contact) and a
    5 mm lateral offset: after one turn the tilt is below 0.0008° and the lateral force below
    0.002 N (2× docs/closed_loop.md's worst: 0.0004°, 0.001 N), converged within 3 s, the
    torque over the last half turn below 0.0003 N·m, with no limit violation."""
    m, run = metrics(world(direction_deg))
    assert m["misalignment_initial_deg"] > 3.0
    assert m["misalignment_final_deg"] < 0.0008
    assert m["convergence_time_s"] is not None
    assert m["convergence_time_s"] < 3.0
    assert m["lateral_force_final_N"] < 0.002  # from ≈ 5 N at the grasp
    assert m["torque_rms_last_half_turn_Nm"] < 0.0003
    assert m["turns"] > 0.99
    assert m["joint_limit_violations"] == 0
    assert m["qp_failures"] == 0
    assert run.stop_reason is None
    assert not run.events  # no estimator alarm, no QP fallback


def test_the_grasp_shift_removes_the_lateral_force():
    """The same turn with the grasp shift switched off (force gain ≈ 0) for comparison: the
    0.1 N limit alone cannot tell, since the tilt alone leaves 0.06–0.12 N. Measured
    (code of 10:50): 0.005 N with the shift against 0.118 N without; with the tilt gain
    halved, 0.0046 N against 0.013 N."""
    with_shift, _ = metrics(world(0.0))
    without, _ = metrics(world(0.0, **{"controller.force_gain_m_per_Ns": 1e-9}))
    assert with_shift["lateral_force_final_N"] < 0.5 * without["lateral_force_final_N"]


def test_estimator_beats_the_baselines_with_an_untared_bias():
    """Same scenario, same code: open loop (the paper's experiment), the torque-admittance
    baseline at its best gain of a small grid, and the estimator controller.

    Measured: estimator 0.0046° (lateral 0.050 N, converged at 4.15 s), best admittance
    (0.02) 0.1546° (33.6×), open loop 3.83° (831×); with the code of 10:50: estimator
    0.0024° (2.08 s, 0.005 N), best admittance 0.0521° (21.7×: 8 % above the limit of 20×),
    open loop 3.83° (1590×)."""
    scenario = world(30.0, **{"world.sensor.bias": [0.0, 0.0, 0.0, 0.05, -0.03, 0.0]})
    estimator, _ = metrics(scenario, "estimator")
    open_loop, _ = metrics(scenario, "open-loop")
    admittance = min(
        (
            metrics(scenario, "admittance", **{"controller.admittance_gain": g})[0]
            for g in (0.01, 0.02, 0.05)
        ),
        key=lambda m: m["misalignment_final_deg"],
    )
    assert estimator["misalignment_final_deg"] < 0.01
    assert estimator["lateral_force_final_N"] < 0.1
    assert estimator["convergence_time_s"] is not None
    assert estimator["convergence_time_s"] < 6.0
    assert estimator["misalignment_final_deg"] * 20 < admittance["misalignment_final_deg"]
    assert estimator["misalignment_final_deg"] * 400 < open_loop["misalignment_final_deg"]
    assert estimator["peak_torque_Nm"] <= open_loop["peak_torque_Nm"] + 1e-9
    assert open_loop["misalignment_final_deg"] > 0.9 * open_loop["misalignment_initial_deg"]
