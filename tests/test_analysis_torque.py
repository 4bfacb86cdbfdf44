"""`analyze` reports the torque-based estimate next to the kinematic one."""

import json
import math

import numpy as np

from align_ctrl.analysis import analyze_run
from align_ctrl.cli import main
from align_ctrl.config import AlignConfig
from sim.runfile import simulate_run

CONFIG = AlignConfig()
PAPER = CONFIG.contact.to_model()  # the paper's Fig. 3 values: the [contact] defaults
SETTINGS = CONFIG.estimator.to_settings()


def test_torque_estimate_agrees_with_the_truth_despite_an_untared_bias():
    n = (0.04, -0.07)
    record = simulate_run(
        *n, turns=1.0, seed=4, model=PAPER, theta0=0.8, torque_bias=(0.05, -0.02, 0.01)
    )
    result = analyze_run(record, PAPER, SETTINGS)
    estimate = np.array(result["n_hat_torque"])
    direction_error = math.atan2(estimate[1], estimate[0]) - math.atan2(n[1], n[0])
    assert abs(math.degrees(direction_error)) < 0.5
    assert (
        abs(math.degrees(direction_error))
        < 4 * math.radians(result["misalignment_torque_deg"]["direction_std"]) * 180 / math.pi
        + 1e-3
    )
    np.testing.assert_allclose(result["torque_bias_Nm"], [0.05, -0.02], atol=1e-3)
    assert result["torque_estimate_ready"]
    assert 0.25 <= result["turns_to_ready"] <= 0.5
    assert result["k_observable"] is False  # a constant z_G: K only from its prior
    assert result["residual_alarm"] is False


def test_analyze_json_carries_the_torque_keys(tmp_path, capsys):
    run = tmp_path / "run.csv"
    assert (
        main(["synth-run", "--out", str(run), "--misalignment", "0.0", "0.05", "--turns", "1"]) == 0
    )
    capsys.readouterr()
    assert main(["analyze", str(run), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for key in ("n_hat_torque", "n_hat_torque_std", "torque_bias_Nm", "turns_to_ready"):
        assert key in result
    # k is known only to ±50 % by default, and the reported std says so.
    assert abs(result["n_hat_torque"][1] - 0.05) < 2 * result["n_hat_torque_std"][1]
    assert result["n_hat_torque_std"][1] > 0.2 * 0.05
