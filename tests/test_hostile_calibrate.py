"""Hostile inputs to `calibrate kinematics`, `calibrate ft`, `synth-poses` and to the loading of
a kinematic calibration: every one a clean, named error (exit 2), no traceback, nothing
written, nothing pre-existing changed (cases run in process, tests/hostile_cli.py). Then unit
tests of the checks.

The four classic bad pose files are made from `align-ctrl synth-poses` output: positions
×1000 (mm), one row repeated 60 times, quaternion columns in w-x-y-z order, 3 rows.
"""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
from hostile_cli import assert_clean_error, run_cli, snapshot
from test_ft_calibration import known_load_samples, random_truth, write_csv

from align_ctrl.cli import main
from align_ctrl.cli.common import EXIT_INTERRUPTED, EXIT_USAGE
from align_ctrl.ft_calibration import FTCalibrationError, FTSamples, fit_ft_calibration
from align_ctrl.kinematic_calibration import (
    CalibrationRejected,
    PoseData,
    check_calibration_result,
    check_pose_data,
    identify_calibration,
    write_pose_csv,
)
from align_ctrl.kinematics import (
    MAX_ABS_DL_M,
    MAX_ABS_DQ_RAD,
    PAPER_TABLE2,
    Gen3Kinematics,
    KinematicCalibration,
    calibration_bound_problem,
)
from sim.poses import random_configurations, simulate_pose_measurements

TABLE2_DQ = PAPER_TABLE2.dq.tolist()
TABLE2_DL = PAPER_TABLE2.dl.tolist()


# --------------------------------------------------------------------------------------------
# Input files


@pytest.fixture(scope="module")
def synth_poses(tmp_path_factory) -> list[list[str]]:
    """Header and rows of one `align-ctrl synth-poses` run (60 poses, Table II truth)."""
    folder = tmp_path_factory.mktemp("synth")
    done = run_cli("synth-poses", "--out", "poses.csv", cwd=folder)
    assert done.returncode == 0, str(done)
    with open(folder / "poses.csv", newline="", encoding="utf-8") as handle:
        return list(csv.reader(handle))


def write_rows(path: Path, rows: list[list[str]]) -> Path:
    with open(path, "w", newline="", encoding="utf-8") as handle:
        csv.writer(handle).writerows(rows)
    return path


def poses_mm(rows):
    return [rows[0]] + [
        r[:7] + [repr(float(v) * 1000.0) for v in r[7:10]] + r[10:] for r in rows[1:]
    ]


def poses_identical(rows):
    return [rows[0]] + [rows[1]] * 60


def poses_wxyz(rows):
    return [rows[0]] + [[*r[:10], r[13], r[10], r[11], r[12]] for r in rows[1:]]


def poses_three(rows):
    return rows[:4]


def poses_degrees(rows):
    return [rows[0]] + [[repr(math.degrees(float(v))) for v in r[:7]] + r[7:] for r in rows[1:]]


def set_pose_cell(row: int, column: str, value: str):
    def edit(rows):
        rows = [list(r) for r in rows]
        rows[row][rows[0].index(column)] = value
        return rows

    return edit


def extra_cell(rows):
    rows = [list(r) for r in rows]
    rows[2].append("0.5")
    return rows


def drop_qw(rows):
    k = rows[0].index("qw")
    return [r[:k] + r[k + 1 :] for r in rows]


def pose_data_file(path: Path, data: PoseData) -> Path:
    write_pose_csv(path, data)
    return path


def only_joint7_moves(path: Path) -> Path:
    """Consistent poses where only joint 7 moves: the Jacobian's rank drops below 24."""
    rng = np.random.default_rng(2)
    q = np.tile(random_configurations(1, rng)[0], (30, 1))
    q[:, 6] = rng.uniform(-math.pi, math.pi, 30)
    robot = Gen3Kinematics(PAPER_TABLE2)
    poses = [robot.tool_pose(qi) for qi in q]
    data = PoseData(
        q=q,
        p_base_tool=np.array([p.translation for p in poses]) + rng.normal(0, 1e-4, (30, 3)),
        R_base_tool=np.array([p.rotation for p in poses]),
    )
    return pose_data_file(path, data)


def noisy_poses(path: Path) -> Path:
    """Poses measured with 5 mm noise: the calibrated model's residual exceeds 2 mm."""
    data = simulate_pose_measurements(PAPER_TABLE2, n_poses=40, sigma_position_m=5e-3, seed=3)
    return pose_data_file(path, data)


def calibration_toml(dq=None, dl=None) -> str:
    dq = TABLE2_DQ if dq is None else dq
    dl = TABLE2_DL if dl is None else dl
    rows = ", ".join("[" + ", ".join(repr(float(v)) for v in row) + "]" for row in dl)
    return f"[robot.calibration]\ndq = [{', '.join(repr(float(v)) for v in dq)}]\ndl = [{rows}]\n"


def dq_with(joint: int, value: float) -> list[float]:
    dq = list(TABLE2_DQ)
    dq[joint - 1] = value
    return dq


def dl_with(origin: int, axis: int, value: float) -> list[list[float]]:
    dl = [list(row) for row in TABLE2_DL]
    dl[origin][axis] = value
    return dl


def ft_file(path: Path, edit=None) -> Path:
    rng = np.random.default_rng(5)
    bias, gain = random_truth(rng)
    write_csv(path, known_load_samples(rng, bias, gain), t=False)
    if edit is not None:
        with open(path, newline="", encoding="utf-8") as handle:
            rows = list(csv.reader(handle))
        edit(rows)
        write_rows(path, rows)
    return path


def set_ft_cell(row: int, column: str, value: str):
    def edit(rows):
        rows[row][rows[0].index(column)] = value

    return edit


# --------------------------------------------------------------------------------------------
# Hostile CLI cases: (builder(tmp, synth_rows) -> (argv, names))


def kin(data: str, *extra: str) -> list[str]:
    return ["calibrate", "kinematics", "--data", data, "--out", "calib.toml", *extra]


def pose_case(transform, *names):
    def build(tmp, rows):
        write_rows(tmp / "poses.csv", transform(rows))
        return kin("poses.csv"), ("poses.csv", *names)

    return build


def raw_pose_case(content: bytes, *names):
    def build(tmp, rows):
        (tmp / "poses.csv").write_bytes(content)
        return kin("poses.csv"), ("poses.csv", *names)

    return build


def generated_pose_case(make, *names):
    def build(tmp, rows):
        make(tmp / "poses.csv")
        return kin("poses.csv"), ("poses.csv", *names)

    return build


def out_case(setup, out: str, *names, extra=()):
    def build(tmp, rows):
        write_rows(tmp / "poses.csv", rows)
        setup(tmp)
        argv = ["calibrate", "kinematics", "--data", "poses.csv", "--out", out, *extra]
        return argv, names

    return build


def lab_config(tmp):
    (tmp / "lab.toml").write_text("[robot]\ntool_offset = [0.0, 0.0, 0.12]\n", encoding="utf-8")


def lab_with_calibration_file(tmp):
    (tmp / "calib_in.toml").write_text(calibration_toml(), encoding="utf-8")
    (tmp / "lab.toml").write_text('[robot]\ncalibration_file = "calib_in.toml"\n', encoding="utf-8")


def existing_output(tmp):
    (tmp / "calib.toml").write_text("# a calibration from last week\n", encoding="utf-8")


def symlinked_output(tmp):
    (tmp / "precious.toml").write_text("# someone else's file\n", encoding="utf-8")
    os.symlink("precious.toml", tmp / "calib.toml")


def symlink_to_data(tmp):
    os.symlink("poses.csv", tmp / "calib.toml")


def config_case(toml: str, command: tuple[str, ...], *names, calibration_file: str | None = None):
    def build(tmp, rows):
        if calibration_file is None:
            (tmp / "x.toml").write_text(toml, encoding="utf-8")
        else:
            (tmp / calibration_file).write_text(toml, encoding="utf-8")
            (tmp / "x.toml").write_text(
                f'[robot]\ncalibration_file = "{calibration_file}"\n', encoding="utf-8"
            )
        return [*command, "--config", "x.toml"], names

    return build


def ft(*extra: str, data: str = "ft.csv") -> list[str]:
    return ["calibrate", "ft", "--data", data, "--out", "ft_calib.toml", *extra]


def ft_case(edit, *names, extra=()):
    def build(tmp, rows):
        ft_file(tmp / "ft.csv", edit)
        return ft(*extra), ("ft.csv", *names)

    return build


def ft_huge(tmp, rows):
    with open(tmp / "ft.csv", "wb") as handle:  # sparse: no disk used, 65 MiB long
        handle.write(b"fx,fy,fz,tx,ty,tz,load\n")
        handle.truncate(65 * 2**20)
    return ft(), ("ft.csv", "MiB")


def ft_bytes(content: bytes, *names):
    def build(tmp, rows):
        (tmp / "ft.csv").write_bytes(content)
        return ft(), ("ft.csv", *names)

    return build


def ft_other(argv_extra, setup, *names, data="ft.csv"):
    def build(tmp, rows):
        ft_file(tmp / "ft.csv")
        setup(tmp)
        return ft(*argv_extra, data=data), names

    return build


def existing_ft_output(tmp):
    (tmp / "ft_calib.toml").write_text("# last week's sensor calibration\n", encoding="utf-8")


def nothing(tmp):
    return None


def ft_out_is_config(tmp, rows):
    ft_file(tmp / "ft.csv")
    lab_config(tmp)
    argv = ["calibrate", "ft", "--data", "ft.csv", "--config", "lab.toml", "--out", "lab.toml"]
    return argv, ("--out", "--config", "lab.toml")


def synth(*argv: str, names: tuple[str, ...]):
    def build(tmp, rows):
        return ["synth-poses", "--out", "new.csv", *argv], names

    return build


def synth_truth(tmp, rows):
    (tmp / "truth.toml").write_text(calibration_toml(dq=dq_with(2, 0.2)), encoding="utf-8")
    return ["synth-poses", "--out", "new.csv", "--truth", "truth.toml"], ("truth.toml", "dq[2]")


def pose_directory(tmp, rows):
    (tmp / "poses.csv").mkdir()
    return kin("poses.csv"), ("poses.csv", "directory")


def ft_directory(tmp, rows):
    (tmp / "ft.csv").mkdir()
    return ft(), ("ft.csv", "directory")


DQ_6DEG = calibration_toml(dq=dq_with(4, math.radians(6.0)))
DL_37MM = calibration_toml(dl=dl_with(5, 1, -0.037))
DL_IN_MM = calibration_toml(dl=[[v * 1000.0 for v in row] for row in TABLE2_DL])

CASES = {
    # the four classic bad pose files, from synth-poses output
    "kin-positions-in-mm": pose_case(poses_mm, "look like mm"),
    "kin-60-identical-poses": pose_case(poses_identical, "degenerate poses", "same joint"),
    "kin-quaternion-wxyz": pose_case(poses_wxyz, "w, x, y, z"),
    "kin-3-poses": pose_case(poses_three, "too few poses", "24 identifiable"),
    # more that no fit can make sense of
    "kin-joints-in-degrees": pose_case(poses_degrees, "degrees", "column q"),
    "kin-rank-deficient": generated_pose_case(only_joint7_moves, "rank", "identification Jacobian"),
    "kin-residual-beyond-bound": generated_pose_case(noisy_poses, "residual rms", "2 mm"),
    # malformed pose files
    "kin-empty-file": raw_pose_case(b"", "is empty"),
    "kin-header-only": raw_pose_case(
        b"q1,q2,q3,q4,q5,q6,q7,px,py,pz,qx,qy,qz,qw\n", "no data rows"
    ),
    "kin-nan-cell": pose_case(set_pose_cell(5, "py", "nan"), "data row 5", "column py"),
    "kin-inf-cell": pose_case(set_pose_cell(7, "q3", "-inf"), "data row 7", "column q3"),
    "kin-1e308-position": pose_case(set_pose_cell(4, "px", "1e308"), "data row 4", "px"),
    "kin-1e308-joint": pose_case(set_pose_cell(9, "q2", "1e308"), "data row 9", "column q2"),
    "kin-extra-cell": pose_case(extra_cell, "data row 2", "15 cells"),
    "kin-missing-column": pose_case(drop_qw, "missing column", "qw"),
    "kin-non-utf8": raw_pose_case(b"q1,q2\n\xff\xfe\xfa\n", "not UTF-8"),
    "kin-directory-as-data": pose_directory,
    "kin-sigma-nan": out_case(
        nothing, "calib.toml", "--sigma-position-mm", extra=("--sigma-position-mm", "nan")
    ),
    # outputs
    "kin-out-is-config": out_case(
        lab_config, "lab.toml", "--out", "--config", "lab.toml", extra=("--config", "lab.toml")
    ),
    "kin-out-is-config-calibration-file": out_case(
        lab_with_calibration_file,
        "calib_in.toml",
        "--out",
        "robot.calibration_file",
        extra=("--config", "lab.toml"),
    ),
    "kin-out-symlink-to-data": out_case(symlink_to_data, "calib.toml", "--out", "--data"),
    "kin-out-exists-without-force": out_case(
        existing_output, "calib.toml", "calib.toml", "--force"
    ),
    "kin-out-symlinked": out_case(symlinked_output, "calib.toml", "calib.toml", "--force"),
    "kin-out-under-proc": out_case(nothing, "/proc/calib.toml", "--out", "/proc"),
    "kin-out-under-proc-subfolder": out_case(nothing, "/proc/none/calib.toml", "--out", "/proc"),
    # implausible calibration files, loaded by other commands
    "load-config-show-dq-6deg": config_case(DQ_6DEG, ("config", "show"), "x.toml", "dq[4]", "5°"),
    "load-config-show-dl-37mm-file": config_case(
        DL_37MM, ("config", "show"), "big.toml", "dl[6].y", "20 mm", calibration_file="big.toml"
    ),
    "load-config-show-dl-in-mm": config_case(DL_IN_MM, ("config", "show"), "x.toml", "dl[1].x"),
    "load-sim-dq-6deg": config_case(DQ_6DEG, ("sim",), "x.toml", "dq[4]"),
    "load-sim-dl-in-mm-file": config_case(
        DL_IN_MM, ("sim",), "mm.toml", "dl[1].x", calibration_file="mm.toml"
    ),
    "load-synth-poses-truth": synth_truth,
    # calibrate ft
    "ft-1e308-reading": ft_case(set_ft_cell(5, "fy", "1e308"), "row 5", "column fy", "range"),
    "ft-nan-reading": ft_case(set_ft_cell(3, "tz", "nan"), "row 3", "column tz", "not finite"),
    "ft-inf-reading": ft_case(set_ft_cell(8, "fx", "inf"), "row 8", "column fx"),
    "ft-1e308-reference": ft_case(set_ft_cell(50, "fz_ref", "1e308"), "row 50", "fz_ref"),
    "ft-reading-in-mN": ft_case(set_ft_cell(2, "fz", "20000"), "row 2", "column fz", "10×"),
    "ft-beyond-configured-range": ft_case(
        set_ft_cell(60, "tx", "1.5"),
        "row 60",
        "column tx",
        "world.sensor",
        extra=("--set", "world.sensor.range=[20, 20, 60, 0.1, 0.1, 0.1]"),
    ),
    "ft-huge-file": ft_huge,
    "ft-non-utf8": ft_bytes(b"fx,fy,fz,tx,ty,tz,load\n\xff\xfe,1,2,3,4,5,none\n", "not UTF-8"),
    "ft-empty-file": ft_bytes(b"", "is empty"),
    "ft-directory-as-data": ft_directory,
    "ft-dev-zero": ft_other((), nothing, "/dev/zero", "regular file", data="/dev/zero"),
    "ft-out-exists-without-force": ft_other((), existing_ft_output, "ft_calib.toml", "--force"),
    "ft-out-is-config": ft_out_is_config,
    # synth-poses
    "synth-poses-1e9": synth("--poses", "1000000000", names=("--poses",)),
    "synth-poses-seed-negative": synth("--seed", "-1", names=("--seed",)),
    "synth-poses-sigma-nan": synth("--sigma-rotation-deg", "nan", names=("--sigma-rotation-deg",)),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_hostile_calibrate_input_is_a_clean_named_error(tmp_path, synth_poses, case):
    argv, names = CASES[case](tmp_path, synth_poses)
    before = snapshot(tmp_path)
    entries = sorted(os.listdir(tmp_path))
    result = run_cli(*argv, cwd=tmp_path)
    assert_clean_error(result, code=EXIT_USAGE, names=list(names), unchanged=before)
    assert sorted(os.listdir(tmp_path)) == entries, f"files written or left behind\n{result}"
    assert len(result.stderr.strip().splitlines()) <= 2, f"not a short message\n{result}"


# --------------------------------------------------------------------------------------------
# What still works, and the checks in process


def test_good_poses_calibrate_and_a_second_run_needs_force(tmp_path, synth_poses):
    write_rows(tmp_path / "poses.csv", synth_poses)
    data, out = str(tmp_path / "poses.csv"), str(tmp_path / "c.toml")
    assert main(["calibrate", "kinematics", "--data", data, "--out", out]) == 0
    first = (tmp_path / "c.toml").read_bytes()
    assert main(["calibrate", "kinematics", "--data", data, "--out", out]) == EXIT_USAGE
    assert (tmp_path / "c.toml").read_bytes() == first
    assert main(["calibrate", "kinematics", "--data", data, "--out", out, "--force"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml", "poses.csv"]


def test_force_replaces_a_symlink_not_its_target(tmp_path, synth_poses):
    write_rows(tmp_path / "poses.csv", synth_poses)
    (tmp_path / "precious.toml").write_text("# keep me\n", encoding="utf-8")
    os.symlink("precious.toml", tmp_path / "calib.toml")
    data, out = str(tmp_path / "poses.csv"), str(tmp_path / "calib.toml")
    assert main(["calibrate", "kinematics", "--data", data, "--out", out, "--force"]) == 0
    assert (tmp_path / "precious.toml").read_text(encoding="utf-8") == "# keep me\n"
    assert not (tmp_path / "calib.toml").is_symlink()
    assert "[robot.calibration]" in (tmp_path / "calib.toml").read_text(encoding="utf-8")


def test_ctrl_c_during_the_fit_exits_130_and_writes_nothing(
    tmp_path, synth_poses, monkeypatch, capsys
):
    import align_ctrl.kinematic_calibration as kc

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(kc, "identify_calibration", interrupted)
    write_rows(tmp_path / "poses.csv", synth_poses)
    data, out = str(tmp_path / "poses.csv"), str(tmp_path / "calib.toml")
    assert main(["calibrate", "kinematics", "--data", data, "--out", out]) == EXIT_INTERRUPTED
    assert "interrupted" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poses.csv"]


def test_ctrl_c_during_the_ft_fit_exits_130_and_writes_nothing(tmp_path, monkeypatch, capsys):
    import align_ctrl.ft_calibration as fc

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(fc, "fit_ft_calibration", interrupted)
    ft_file(tmp_path / "ft.csv")
    argv = [
        "calibrate",
        "ft",
        "--data",
        str(tmp_path / "ft.csv"),
        "--out",
        str(tmp_path / "o.toml"),
    ]
    assert main(argv) == EXIT_INTERRUPTED
    assert "interrupted" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ft.csv"]


@pytest.mark.parametrize(
    ("dq", "dl", "needle"),
    [
        (dq_with(1, MAX_ABS_DQ_RAD * 0.99), None, None),
        (None, dl_with(7, 0, -MAX_ABS_DL_M * 0.99), None),
        (dq_with(1, MAX_ABS_DQ_RAD * 1.01), None, "dq[1] (joint 1)"),
        (dq_with(7, -0.2), None, "dq[7]"),
        (None, dl_with(7, 0, MAX_ABS_DL_M * 1.01), "dl[ee].x"),
        (None, dl_with(2, 2, -0.5), "dl[3].z"),
        (dq_with(3, math.nan), None, "dq[3]"),
    ],
    ids=["dq-inside", "dl-inside", "dq-just-beyond", "dq7-negative", "dl-ee", "dl3-z", "dq-nan"],
)
def test_calibration_bounds(dq, dl, needle):
    problem = calibration_bound_problem(
        TABLE2_DQ if dq is None else dq, TABLE2_DL if dl is None else dl
    )
    if needle is None:
        assert problem is None
    else:
        assert problem is not None
        assert needle in problem


def test_table2_and_the_shipped_files_are_plausible():
    assert calibration_bound_problem(PAPER_TABLE2.dq, PAPER_TABLE2.dl) is None


def test_a_fit_that_did_not_converge_is_refused():
    data = simulate_pose_measurements(PAPER_TABLE2, n_poses=30, seed=4)
    check_pose_data(data)
    result = identify_calibration(data, max_iterations=1)
    assert not result.converged
    with pytest.raises(CalibrationRejected, match="did not converge in 1 iterations"):
        check_calibration_result(result, data)


def test_an_implausible_estimate_is_refused():
    """A robot whose joint 2 is 8° off: the data are consistent, the estimate is not a Gen3's."""
    truth = KinematicCalibration(dq=dq_with(2, math.radians(8.0)), dl=TABLE2_DL)
    data = simulate_pose_measurements(truth, n_poses=30, seed=6)
    check_pose_data(data)  # 8° is within what seven 5° offsets could turn
    result = identify_calibration(data)
    with pytest.raises(CalibrationRejected, match=r"implausible estimate: dq\[2\]"):
        check_calibration_result(result, data)


def test_good_data_pass_both_checks():
    data = simulate_pose_measurements(PAPER_TABLE2, n_poses=30, seed=8)
    check_pose_data(data)
    check_calibration_result(identify_calibration(data), data)


def test_a_1e308_reading_fails_fast_in_the_library_too():
    """No range given: the fit itself refuses numbers whose squares overflow (it used to hang
    in LAPACK for over 10 minutes, where Ctrl-C cannot reach)."""
    rng = np.random.default_rng(5)
    bias, gain = random_truth(rng)
    samples = known_load_samples(rng, bias, gain)
    for row, column in ((3, 0), (50, 2)):
        raw = np.array(samples.wrench_raw)
        raw[row, column] = 1e308
        start = time.monotonic()
        with pytest.raises(FTCalibrationError, match=f"row {row + 1}, column"):
            fit_ft_calibration(FTSamples(raw, samples.load, wrench_ref=samples.wrench_ref))
        assert time.monotonic() - start < 5.0


def test_every_fit_is_bounded_in_time(monkeypatch):
    import align_ctrl.ft_least_squares as lsq

    monkeypatch.setattr(lsq, "MAX_FIT_SECONDS", -1.0)
    rng = np.random.default_rng(5)
    bias, gain = random_truth(rng)
    with pytest.raises(FTCalibrationError, match="did not finish"):
        fit_ft_calibration(known_load_samples(rng, bias, gain))
