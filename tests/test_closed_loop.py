"""The closed loop on the spring-model world (issue 5): convergence, baselines, robustness.

Each run simulates one valve turn (10 s, 10 000 ticks of estimator + QP + Ruckig + plant), so
these are the slowest tests of the suite (≈ 5 s per run).
"""

import math

import numpy as np
import pytest

from align_ctrl.config import AlignConfig
from align_ctrl.metrics import closed_loop_metrics
from sim.closed_loop import run_closed_loop, to_record

DEFAULT = AlignConfig()
LIMITS = DEFAULT.robot.kinematics()


def world(direction_deg: float, **keys) -> AlignConfig:
    """The default configuration, the world's misalignment in ``direction_deg``, and ``keys``
    (dotted configuration keys) changed."""
    return DEFAULT.overlay({"world.misalignment_direction_deg": direction_deg, **keys})


def metrics(config: AlignConfig, controller: str = "estimator", **keys):
    run = run_closed_loop(config.overlay({"controller.mode": controller, **keys}), record_every=10)
    record = to_record(run, LIMITS.lower_limits, LIMITS.upper_limits)
    return closed_loop_metrics(record, controller, wall_s=run.wall_s), run


@pytest.mark.parametrize("direction_deg", range(0, 360, 45))
def test_one_turn_removes_a_5_degree_misalignment_in_every_direction(direction_deg):
    """5° geometric misalignment (the compliant arm settles to 3.7–5.0° on contact) and a
    5 mm lateral offset: after one turn the tilt is below 0.05° and the lateral force below
    0.1 N, with no limit violation."""
    m, run = metrics(world(direction_deg))
    assert m["misalignment_initial_deg"] > 3.0
    assert m["misalignment_final_deg"] < 0.05
    assert m["joint_limit_violations"] == 0
    assert m["qp_failures"] == 0
    assert not run.events  # no estimator alarm, no QP fallback
    assert m["lateral_force_final_N"] < 0.1  # from ≈ 5 N at the grasp


def test_estimator_beats_the_baselines_with_an_untared_bias():
    """Same scenario, same code: open loop (the paper's experiment), the torque-admittance
    baseline at its best gain of a small grid, and the estimator controller."""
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
    assert estimator["misalignment_final_deg"] < 0.05
    assert estimator["misalignment_final_deg"] * 20 < admittance["misalignment_final_deg"]
    assert estimator["misalignment_final_deg"] * 100 < open_loop["misalignment_final_deg"]
    assert estimator["peak_torque_Nm"] <= open_loop["peak_torque_Nm"] + 1e-9


@pytest.mark.parametrize(
    "variation",
    [
        {"world.sensor.latency_s": 0.002},
        {"world.sensor.bias": [0.0, 0.0, 0.0, 0.05, 0.0, 0.0]},
        {"contact.k": 1.4e4},  # the controller's belief, the world keeps 1e4 N/m
        {"contact.k": 0.6e4},
        {"world.sensor.mount_rpy_deg": [0.0, 0.0, -10.0]},  # believed at 0°
        {"world.valve.coulomb_Nm": 0.02},
        {"world.sensor.gain": [1.03, 0.97, 1.0, 1.02, 0.98, 1.0]},
    ],
    ids=[
        "latency-2ms",
        "bias-0.05Nm",
        "k+40%",
        "k-40%",
        "sensor-yaw-10deg",
        "bearing-friction",
        "ft-gain-error",
    ],
)
def test_robust_to_sensor_and_model_errors(variation):
    m, run = metrics(world(200.0, **variation))
    assert m["misalignment_final_deg"] < 0.05
    assert not run.events


def test_kinematic_model_error_still_converges_toward_alignment():
    """Controller on the nominal model while the arm is Table II: slower, still 40× better."""
    nominal = {"dq": [0.0] * 7, "dl": [[0.0] * 3] * 8}
    m, _ = metrics(world(30.0, **{"robot.calibration": nominal}))
    assert m["misalignment_final_deg"] < m["misalignment_initial_deg"] / 40
    assert math.isfinite(m["lateral_force_final_N"])
    assert np.isfinite(m["torque_rms_last_half_turn_Nm"])
