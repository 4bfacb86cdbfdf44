"""`align-ctrl tune`: Optuna over the study file's ranges, reproducible, on the study executor."""

import csv
import json

import pytest

from align_ctrl.cli import main

pytest.importorskip("optuna")

SPEC = """
[study]
name = "tune-test"
path = "reduced"
turns = 0.4
seed = 3

[grid]
force_gain_m_per_Ns = [2.0e-4]

[random]
n = 1
tilt_gain_per_s = {low = 0.5, high = 8.0, log = true}
max_tilt_rate_deg_s = {low = 1.0, high = 8.0}

[scenarios]
misalignment_deg = [3.0, 6.0]
"""


def _tune(tmp_path, name):
    cfg = tmp_path / "tune.toml"
    cfg.write_text(SPEC, encoding="utf-8")
    out = tmp_path / name
    argv = ["tune", "--config", str(cfg), "--trials", "4", "--workers", "0", "--out", str(out)]
    assert main(argv) == 0
    best = json.loads((out / "best.json").read_text(encoding="utf-8"))
    with (out / "trials.csv").open(encoding="utf-8") as f:
        trials = list(csv.DictReader(f))
    return best, trials


def test_tune_finds_the_best_trial_within_the_ranges_and_is_reproducible(tmp_path, capsys):
    best, trials = _tune(tmp_path, "a")
    assert len(trials) == 4
    values = [float(t["value"]) for t in trials]
    assert best["value"] == min(values)
    assert best["objective"] == "convergence_time_s"
    params = best["params"]
    assert 0.5 <= params["tilt_gain_per_s"] <= 8.0
    assert 1.0 <= params["max_tilt_rate_deg_s"] <= 8.0
    assert params["force_gain_m_per_Ns"] == 2.0e-4  # [grid] gains stay fixed
    # A converged 0.4-turn episode is faster than the 4 s penalty of a failed one, which some
    # trials score (the median over the scenarios, a failed one at the penalty).
    assert best["value"] < 4.0
    assert any(float(t["failed"]) > 0 for t in trials)
    again, _ = _tune(tmp_path, "b")  # seeded sampler, seeded noise: the same search
    assert again == best


def test_tune_needs_ranges_and_a_known_objective(tmp_path, capsys):
    cfg = tmp_path / "no_ranges.toml"
    cfg.write_text('[study]\nname = "x"\n[grid]\ntilt_gain_per_s = [1.0]\n', encoding="utf-8")
    assert main(["tune", "--config", str(cfg), "--trials", "2", "--workers", "0"]) == 2
    assert "[random]" in capsys.readouterr().err
    cfg2 = tmp_path / "t.toml"
    cfg2.write_text(SPEC, encoding="utf-8")
    argv = ["tune", "--config", str(cfg2), "--objective", "wall_s", "--workers", "0"]
    assert main(argv) == 2
    assert "objective 'wall_s'" in capsys.readouterr().err


def test_trials_are_overlays_on_the_base_configuration(tmp_path, capsys):
    """--set reaches every trial (a noisier sensor: other values) and is recorded; a base the
    reduced path cannot simulate is refused before any trial runs."""
    cfg = tmp_path / "tune.toml"
    cfg.write_text(SPEC, encoding="utf-8")
    argv = ["tune", "--config", str(cfg), "--trials", "2", "--workers", "0"]
    argv += ["--objective", "misalignment_final_deg"]  # continuous: the noise shows in it
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    noisy = [*argv, "--out", str(tmp_path / "b"), "--set", "world.sensor.torque_noise_Nm=2.5e-3"]
    assert main(noisy) == 0
    a = json.loads((tmp_path / "a" / "best.json").read_text(encoding="utf-8"))
    b = json.loads((tmp_path / "b" / "best.json").read_text(encoding="utf-8"))
    assert a["base_config"]["changes"] == {}
    assert b["base_config"]["changes"] == {"world.sensor.torque_noise_Nm": 2.5e-3}
    assert a["base_config"]["digest"] != b["base_config"]["digest"]
    assert a["value"] != b["value"]
    capsys.readouterr()
    stiff = [*argv, "--out", str(tmp_path / "c"), "--set", "world.contact.k=5000"]
    assert main(stiff) == 2
    assert "world.contact = " in capsys.readouterr().err
    assert not (tmp_path / "c" / "trials.csv").exists()
