"""Hostile inputs found after the first hostile suites: limits that were switches, an empty
output name, a Ctrl-C that only stopped one of three runs, calibrations sized beyond reason, a
damaged tuning journal. CLI cases run in process (tests/hostile_cli.py)."""

from __future__ import annotations

import csv
import json

import pytest
from hostile_cli import assert_clean_error, run_cli, snapshot

from align_ctrl.cli.common import EXIT_USAGE
from align_ctrl.kinematic_calibration import MAX_POSES
from sim.study.runner import StudyInputError
from sim.study.tune import check_journal, check_outputs

# (key, value): a value that would make a limit meaningless or the loop impossible
SWITCHES = {
    "solver-iterations-beyond-int64": ("controller.solver_max_iter", "99999999999999999999"),
    "solver-iterations-1e9": ("controller.solver_max_iter", "1000000000"),
    "rate-1e-300": ("runner.rate_hz", "1e-300"),
    "rate-0.5-hz": ("runner.rate_hz", "0.5"),
    "acceleration-1e300": ("smoothing.max_acceleration_rad_s2", "1e300"),
    "jerk-1e300": ("smoothing.max_jerk_rad_s3", "1e300"),
    "tilt-gain-1e300": ("controller.tilt_gain_per_s", "1e300"),
    "admittance-gain-1e300": ("controller.admittance_gain", "1e300"),
    "joint-margin-1e300": ("supervisor.joint_limit_margin_deg", "1e300"),
    "belief-stiffness-1e300": ("robot.joint_stiffness_Nm_per_deg", "1e300"),
    "world-stiffness-1e300": ("world.joint_stiffness_Nm_per_deg", "1e300"),
}


@pytest.mark.parametrize(("key", "value"), SWITCHES.values(), ids=SWITCHES)
def test_a_limit_beyond_its_physical_bound_is_refused_naming_the_key(tmp_path, key, value):
    before = snapshot(tmp_path)
    result = run_cli("config", "show", "--set", f"{key}={value}", cwd=tmp_path)
    assert_clean_error(result, code=EXIT_USAGE, names=[key], unchanged=before)


@pytest.mark.parametrize("flag", ["--plot", "--log"])
def test_an_empty_output_name_is_refused_before_the_run(tmp_path, flag):
    before = snapshot(tmp_path)
    result = run_cli("sim", "--turns", "0.01", flag, "", cwd=tmp_path)
    assert_clean_error(result, code=EXIT_USAGE, names=[flag], unchanged=before)
    assert "closed-loop turn" not in result.stdout  # refused before simulating


def test_calibrate_kinematics_refuses_more_poses_than_a_calibration_can_mean(tmp_path):
    header = ["q1", "q2", "q3", "q4", "q5", "q6", "q7", "px", "py", "pz", "qx", "qy", "qz", "qw"]
    path = tmp_path / "many.csv"
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for i in range(MAX_POSES + 1):  # distinct rows; the count alone refuses them
            writer.writerow([0.001 * i, 0.3, 0.0, 1.0, 0.0, 0.5, 0.0, 0.4, 0.0, 0.3, 0, 0, 0, 1])
    before = snapshot(tmp_path)
    result = run_cli(
        "calibrate", "kinematics", "--data", "many.csv", "--out", "c.toml", cwd=tmp_path
    )
    assert_clean_error(result, code=EXIT_USAGE, names=["too many poses", "many.csv"])
    assert snapshot(tmp_path) == before  # nothing written


def test_synth_poses_refuses_what_calibrate_would_refuse(tmp_path):
    before = snapshot(tmp_path)
    result = run_cli("synth-poses", "--poses", str(MAX_POSES + 1), "--out", "p.csv", cwd=tmp_path)
    assert_clean_error(result, code=EXIT_USAGE, names=["--poses"], unchanged=before)


@pytest.mark.parametrize(
    "damage",
    ["garbage{\n", '{"op_code": 0, "worker_id": "x"\n', "[1, 2, 3]\n", "\xff\xfe\n"],
    ids=["garbage", "cut-short", "not-a-record", "binary"],
)
def test_a_damaged_tuning_journal_is_refused_and_left_as_it_is(tmp_path, damage):
    journal = tmp_path / "optuna.journal"
    good = json.dumps({"op_code": 0, "worker_id": "w", "study_name": "s"}) + "\n"
    journal.write_bytes(good.encode() + damage.encode("utf-8", "surrogateescape"))
    before = journal.read_bytes()
    with pytest.raises(StudyInputError, match=r"optuna.journal, line 2: not a journal record"):
        check_journal(journal)
    assert journal.read_bytes() == before


def test_a_valid_journal_passes(tmp_path):
    journal = tmp_path / "optuna.journal"
    records = [{"op_code": 0, "worker_id": "w"}, {"op_code": 4, "worker_id": "w", "trial_id": 0}]
    journal.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    assert check_journal(journal) is None


@pytest.mark.parametrize("name", ["trials.csv", "best.json"])
def test_a_folder_where_tune_writes_a_file_is_refused_before_the_trials(tmp_path, name):
    (tmp_path / name).mkdir()
    with pytest.raises(StudyInputError, match=rf"{name} is not a regular file"):
        check_outputs(tmp_path)


BENCH_LISTS = {
    "duplicate-direction": (("envelope", "--directions-deg", "1,1,2"), "--directions-deg"),
    "empty-item": (("envelope", "--directions-deg", "1,,2"), "--directions-deg"),
    "too-many-values": (
        ("envelope", "--misalignments-deg", ",".join(str(v) for v in range(65))),
        "--misalignments-deg",
    ),
    "a-billion-seeds": (("estimator", "--quick", "--seeds", "1000000000"), "--seeds"),
}


@pytest.mark.parametrize(("argv", "flag"), BENCH_LISTS.values(), ids=BENCH_LISTS)
def test_a_benchmark_grid_that_cannot_be_meant_is_refused_before_it_runs(tmp_path, argv, flag):
    before = snapshot(tmp_path)
    result = run_cli("bench", *argv, cwd=tmp_path, timeout=60)
    assert_clean_error(result, code=EXIT_USAGE, names=[flag], unchanged=before)
