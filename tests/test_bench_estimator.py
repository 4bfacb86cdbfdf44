"""Smoke test of ``align-ctrl bench estimator --quick`` on a tiny configuration.

One run of the command (4 trials at 200 Hz) feeds every test; the assertions are physical
relations between the methods, never timings.
"""

import argparse
import contextlib
import csv
import io
import itertools
import json
import math

import numpy as np
import pytest

from align_ctrl.cli.common import UsageError
from align_ctrl.config import AlignConfig
from align_ctrl.configure import valve_contact
from sim.bench import estimator as be
from sim.bench import reference_methods as rm
from sim.commands import bench
from sim.turning import simulate_turn

TINY = be.BenchConfig(
    seeds=1,
    directions=4,
    fractions=(0.05, 0.25, 1.0),
    rate_hz=200.0,
    z_noise_sweep_deg=(1e-3,),
    z_noise_sweep_trials=1,
    timing_samples=1000,
    refit_repeats=10,
    circle_fit_repeats=5,
)
PAPER = valve_contact(AlignConfig().contact)  # the paper's Fig. 3 values: the [contact] defaults
K = 2.0 * PAPER.k * PAPER.r_gripper * PAPER.r_valve
MAGNITUDE = math.tan(math.radians(TINY.tilt_deg))


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="align-ctrl")
    bench.add_parser(parser.add_subparsers(dest="command"))
    return parser


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """``bench estimator --quick --json --out-dir`` with the quick configuration made tiny."""
    out_dir = tmp_path_factory.mktemp("bench")
    args = _parser().parse_args(
        ["bench", "estimator", "--quick", "--json", "--out-dir", str(out_dir)]
    )
    stdout, stderr = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(be, "quick_config", lambda seeds=None: TINY)
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            code = args.handler(args)
    return {
        "code": code,
        "stdout": stdout.getvalue(),
        "stderr": stderr.getvalue(),
        "out_dir": out_dir,
        "result": json.loads(stdout.getvalue()),
    }


def _rows(run):
    return {row["fraction_of_turn"]: row for row in run["result"]["summary"]}


def _per_trial(run, method, key):
    """(trials, fractions) array of one per-trial quantity."""
    return np.array([t[method][key] for t in run["result"]["per_trial"]], dtype=float)


def test_cli_writes_json_csv_png_and_prints_json_and_the_table(run):
    assert run["code"] == 0
    out = run["out_dir"]
    saved = json.loads((out / "estimator_benchmark.json").read_text(encoding="utf-8"))
    assert saved["summary"] == run["result"]["summary"]
    assert (out / "estimator_benchmark.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "estimator_benchmark.csv", newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert [float(r["fraction_of_turn"]) for r in rows] == list(TINY.fractions)
    # With --json the human report goes to stderr, so stdout stays parseable.
    assert "CRLB std" in run["stderr"]
    assert "update() without refit" in run["stderr"]
    assert "versions:" in run["stderr"]


def test_structure(run):
    result = run["result"]
    assert result["trials"] == len(result["per_trial"]) == TINY.seeds * TINY.directions
    assert [r["fraction_of_turn"] for r in result["summary"]] == list(TINY.fractions)
    for row in result["summary"]:
        assert all(math.isfinite(v) for v in row.values() if isinstance(v, float))
        assert row["a_alarms"] == 0
    timing = result["timing"]
    assert timing["update_all"]["calls"] == TINY.timing_samples
    assert timing["estimate_refit"]["calls"] == TINY.refit_repeats
    for key in ("median_us", "p90_us", "p99_us", "max_us"):
        assert key in timing["update_all"]
    assert {row["settings"] for row in result["z_noise_sweep"]} == {"k_known", "k_default"}
    assert result["machine"]["versions"]["numpy"] == np.__version__


def test_crlb_is_below_the_estimator_error_spread_and_the_estimator_is_efficient(run):
    err = _per_trial(run, "a_k_known", "dir_err_rad")
    crlb = np.array([t["crlb_dir_std_rad"] for t in run["result"]["per_trial"]])
    ratio = float(np.mean(err**2) / np.mean(crlb**2))  # pooled over trials and fractions
    assert 0.5 < ratio < 4.0


def test_errors_and_bound_shrink_with_more_turn(run):
    rows = _rows(run)
    first, last = rows[TINY.fractions[0]], rows[TINY.fractions[-1]]
    assert last["a_dir_err_rms_deg"] < 0.25 * first["a_dir_err_rms_deg"]
    crlb = [rows[f]["crlb_dir_std_rms_deg"] for f in TINY.fractions]
    assert all(b < a for a, b in itertools.pairwise(crlb))
    assert last["a_mag_err_median_pct"] < first["a_mag_err_median_pct"]


def test_circle_fit_is_biased_by_the_untared_bias_while_the_estimator_is_not(run):
    last = _rows(run)[TINY.fractions[-1]]
    worst = math.degrees(math.asin(TINY.torque_bias_Nm / (0.5 * K * MAGNITUDE)))
    assert 0.1 < last["b_dir_err_median_deg"] < 1.05 * worst
    assert last["a_dir_err_median_deg"] < 0.01
    assert last["a_dir_err_median_deg"] < 0.01 * last["b_dir_err_median_deg"]


def test_circle_fit_is_exact_in_direction_without_bias_and_shifted_with_it():
    theta = np.linspace(0.0, 2.0 * math.pi, 2000, endpoint=False)  # a symmetric full turn
    beta = 0.4
    n = MAGNITUDE * np.array([math.cos(beta), math.sin(beta)])
    tau = rm.tau_xy_at_theta(PAPER, theta, *n)
    clean = rm.circle_fit_misalignment(tau, K)
    assert abs(math.atan2(clean[1], clean[0]) - beta) < 1e-9
    assert abs(np.hypot(*clean) / MAGNITUDE - 1.0) < 0.01  # not exactly a circle: O(|n|²)
    # A bias along n shifts the fitted centre sideways: the direction turns by atan(b / R).
    biased = rm.circle_fit_misalignment(tau + 0.05 * np.array([math.cos(beta), math.sin(beta)]), K)
    shift = math.atan2(biased[1], biased[0]) - beta
    assert shift == pytest.approx(math.atan(0.05 / (0.5 * K * np.hypot(*clean))), rel=1e-3)


def test_kinematic_mean_is_limited_by_the_calibration_error(run):
    err_deg = np.degrees(np.abs(_per_trial(run, "c_kinematic", "dir_err_rad")))
    # A rotation by ε moves n by tan ε at most, sideways by at most that.
    bound = math.degrees(math.asin(math.tan(math.radians(TINY.calibration_error_deg)) / MAGNITUDE))
    assert err_deg.max() < 1.02 * bound
    assert _rows(run)[TINY.fractions[-1]]["c_dir_err_median_deg"] > 0.1 * bound


def test_reported_std_is_not_overconfident_when_k_is_drawn_from_its_prior(run):
    for row in run["result"]["summary"]:
        assert 0.2 < row["a_drawn_z_rms"] < 3.0
        assert row["a_z_rms"] < 3.0  # exact k: the K-prior part makes it conservative


def test_magnitude_with_k_known_is_well_within_one_percent(run):
    for row in run["result"]["summary"]:
        assert row["a_mag_err_median_pct"] < 0.1
        assert row["a_mag_std_reported_median_pct"] == pytest.approx(
            100 * TINY.k_known_rel_std, rel=0.05
        )


def test_tau_xy_at_theta_is_the_simulator_without_noise():
    n = (0.05, -0.06)
    stream = simulate_turn(
        n, turns=0.3, torque_noise_Nm=0.0, force_noise_N=0.0, model=PAPER, theta0=0.7
    )
    tau = rm.tau_xy_at_theta(PAPER, stream.theta, *n)
    assert np.max(np.abs(tau - stream.wrench_sensor[:, 3:5])) < 1e-12


def test_crlb_of_a_full_turn_matches_the_first_order_circle():
    # Loop of radius R traced twice; bias free: std ≈ σ / (R √N) for N samples.
    theta = np.linspace(0.0, 2.0 * math.pi, 4001)
    n = MAGNITUDE * np.array([math.cos(1.0), math.sin(1.0)])
    std = rm.crlb_direction_std(PAPER, theta, n, 2.5e-4, [theta.size - 1])[0]
    assert std == pytest.approx(2.5e-4 / (0.5 * K * MAGNITUDE * math.sqrt(theta.size)), rel=0.02)


def test_bad_seed_count_is_a_usage_error():
    args = _parser().parse_args(["bench", "estimator", "--seeds", "0"])
    with pytest.raises(UsageError, match="--seeds"):
        bench.run(args)
