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
    tilt alone leaves ~0.12 N of lateral force, the shift takes out all but a hundredth of it
    (docs/closed_loop.md: 0.0008 N against 0.119 N, ≈ 150×, held within 2×: 75×)."""
    with_shift, _ = metrics(world(0.0))
    without, _ = metrics(world(0.0, **{"controller.force_gain_m_per_Ns": 1e-9}))
    assert without["lateral_force_final_N"] > 0.06
    assert with_shift["lateral_force_final_N"] * 75 < without["lateral_force_final_N"]


def test_estimator_beats_the_baselines_with_an_untared_bias():
    """Same scenario, same code: open loop (the paper's experiment), the torque-admittance
    baseline at its best gain of a small grid, and the estimator controller. The ratios
    docs/closed_loop.md states (≈ 530× the best admittance's final tilt, ≈ 10 000× the open
    loop's) held within 2×."""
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
    assert estimator["misalignment_final_deg"] < 0.0008
    assert estimator["lateral_force_final_N"] < 0.002
    assert estimator["convergence_time_s"] is not None
    assert estimator["convergence_time_s"] < 3.0
    assert estimator["misalignment_final_deg"] * 250 < admittance["misalignment_final_deg"]
    assert estimator["misalignment_final_deg"] * 5000 < open_loop["misalignment_final_deg"]
    assert estimator["peak_torque_Nm"] <= open_loop["peak_torque_Nm"] + 1e-9
    assert open_loop["misalignment_final_deg"] > 0.9 * open_loop["misalignment_initial_deg"]
