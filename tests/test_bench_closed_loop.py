"""Smoke tests of ``align-ctrl bench controller`` and ``bench sim`` on tiny runs.

Structure and sanity only (keys, shapes, sums, the loop matching ``run_closed_loop``, both
worlds' rows side by side), never timings: the numbers depend on the machine.
"""

import argparse
import contextlib
import csv
import io
import json
import math

import numpy as np
import pytest

from align_ctrl import cli
from align_ctrl.cli.common import EXIT_USAGE, UsageError
from align_ctrl.config import AlignConfig
from sim.bench import closed_loop as bc
from sim.bench import sim_speed as bs
from sim.closed_loop import run_closed_loop
from sim.commands import bench

TICKS = 50


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="align-ctrl")
    bench.add_parser(parser.add_subparsers(dest="command"))
    return parser


def _run(argv):
    args = _parser().parse_args(argv)
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = args.handler(args)
    return code, stdout.getvalue(), stderr.getvalue()


@pytest.fixture(scope="module")
def controller_run(tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("bench_controller")
    code, stdout, stderr = _run(
        ["bench", "controller", "--ticks", str(TICKS), "--json", "--out-dir", str(out_dir)]
    )
    return {"code": code, "result": json.loads(stdout), "stderr": stderr, "out_dir": out_dir}


@pytest.fixture(scope="module")
def sim_run():
    # No --worlds: the default measures both worlds.
    code, stdout, stderr = _run(["bench", "sim", "--turns", "0.01", "--repeats", "2", "--json"])
    return {"code": code, "result": json.loads(stdout), "stderr": stderr}


@pytest.fixture(scope="module")
def sim_report():
    """The printed report (no --json) of the smallest run on both worlds, named explicitly."""
    argv = ["bench", "sim", "--worlds", "paper,mujoco", "--turns", "0.01", "--repeats", "1"]
    code, stdout, stderr = _run(argv)
    return {"code": code, "stdout": stdout, "stderr": stderr}


VARIANTS = [
    "shipped (align-ctrl sim)",
    "refit in process",
    "record every 10th tick",
    "+ MCAP log",
]


def test_controller_runs_osqp_and_every_qpsolvers_backend_side_by_side(controller_run):
    assert controller_run["code"] == 0
    result = controller_run["result"]
    backends = list(result["backends"])
    assert backends == bc.available_backends()
    assert backends[0] == "osqp"
    assert "qpsolvers:osqp" in backends
    assert "samples" not in result  # the per-tick samples go to the CSV only
    for backend, b in result["backends"].items():
        assert b["qp_failures"] == 0, backend
        for piece in ("estimator", "controller", "smoother", "tick", "glue", "plant"):
            s = b["stats"][piece]
            assert s["calls"] == TICKS
            assert 0 < s["median_us"] <= s["p90_us"] <= s["p99_us"] <= s["max_us"]
        tick, parts = b["stats"]["tick"], [b["stats"][p] for p in bc.PIECES[:3]]
        assert tick["mean_us"] == pytest.approx(sum(p["mean_us"] for p in parts), rel=1e-9)
        assert b["meets_tick_target"] == (tick["median_us"] < bc.TARGET_TICK_MEDIAN_US)
        assert math.isfinite(b["tilt_end_deg"])
    assert result["backends"]["osqp"]["qp_iterations_median"] >= 1


def test_controller_report_names_machine_versions_pieces_and_verdicts(controller_run):
    text = controller_run["stderr"]  # with --json the report goes to stderr
    assert "machine: " in text
    for dist in ("osqp", "qpsolvers", "ruckig", "pin", "mcap"):
        assert f"{dist} " in text.split("versions: ", 1)[1].split("\n", 1)[0]
    for label in ("sense: FK+J", "decide: QP", "smooth: Ruckig", "plant tick"):
        assert label in text
    for backend in controller_run["result"]["backends"]:
        assert f"backend {backend}:" in text
        assert f"target tick median < 150 µs, {backend}:" in text


def test_controller_csv_has_one_row_per_tick_and_backend_whose_tick_is_the_sum(controller_run):
    out = controller_run["out_dir"]
    saved = json.loads((out / "controller_benchmark.json").read_text(encoding="utf-8"))
    assert saved["backends"] == controller_run["result"]["backends"]
    with open(out / "controller_benchmark.csv", newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == TICKS * len(saved["backends"])
    for row in rows:
        parts = sum(float(row[f"{p}_us"]) for p in ("estimator", "controller", "smoother"))
        assert float(row["tick_us"]) == pytest.approx(parts, rel=1e-9, abs=1e-9)


def test_the_benchmarked_loop_is_the_closed_loop_of_run_closed_loop():
    # Same construction, same seed: after N ticks the plant is where run_closed_loop's is.
    config = AlignConfig().overlay({"runner.turns": 0.01})  # 100 ticks + 1
    reference = run_closed_loop(config)
    loop = bc.TimedLoop(config, "osqp")
    for _ in range(len(reference.t) - 1):
        loop.step()
    np.testing.assert_allclose(loop.plant.q, reference.q[-1], rtol=0, atol=1e-12)


def test_the_floor_times_the_tick_s_own_compiled_calls_on_its_own_data():
    """The floor's Jacobian is the controller's, its QP solution the controller's (same QP,
    same warm start, the same joint box), and a tick costs more than its floor; the report
    keeps the ratios it is judged by."""
    loop = bc.TimedLoop(AlignConfig(), "osqp")
    try:
        for _ in range(60):
            loop.step()
            floor, controller = loop.floor, loop.pipeline.controller
            lower, upper = controller.composer.box_bounds
            np.testing.assert_array_equal(np.clip(floor.x, lower, upper), controller.last_output.dq)
            J = loop.pipeline.kinematics.tool_jacobian(floor.q)
            np.testing.assert_array_equal(floor.jacobian, J)
    finally:
        loop.close()


def test_controller_reports_the_tick_against_its_library_floor(controller_run):
    for backend, b in controller_run["result"]["backends"].items():
        floor, tick = b["stats"]["floor"], b["stats"]["tick"]
        parts = [b["stats"][p]["mean_us"] for p in ("floor_fk", "floor_qp", "floor_ruckig")]
        assert floor["mean_us"] == pytest.approx(sum(parts), rel=1e-9)
        assert b["tick_over_floor"] == pytest.approx(tick["median_us"] / floor["median_us"])
        assert b["tick_over_floor"] > 1.0, backend  # the tick makes these calls and more
        assert b["meets_floor_target"] == (b["tick_over_floor"] <= bc.TARGET_OVER_FLOOR)
        assert b["tick_p99_over_median"] == pytest.approx(tick["p99_us"] / tick["median_us"])
        assert f"target tick median ≤ 3 × floor, {backend}:" in controller_run["stderr"]


def test_sim_reports_the_shipped_run_and_one_change_at_a_time(sim_run):
    assert sim_run["code"] == 0
    result = sim_run["result"]
    assert list(result["worlds"]) == ["paper", "mujoco"]
    assert result["config"]["worlds"] == ["paper", "mujoco"]
    for world, w in result["worlds"].items():
        assert w["engine"] == world
        rows = w["variants"]
        assert [r["variant"] for r in rows] == VARIANTS
        assert [r["refit_worker"] for r in rows] == [True, False, True, True]
        for r in rows:
            assert r["ticks"] == 101
            assert r["repeats"] == 2
            assert r["simulated_s"] == pytest.approx(0.101)
            assert 0 < r["loop_wall_s"] <= r["total_wall_s"]
            assert r["rtf_loop"] == pytest.approx(r["simulated_s"] / r["loop_wall_s"])
            assert r["rtf_total"] == pytest.approx(r["simulated_s"] / r["total_wall_s"])
            assert r["rtf_total_min"] <= r["rtf_total"] <= r["rtf_total_max"]
            assert r["rtf_cpu"] == pytest.approx(r["simulated_s"] / r["total_cpu_s"])
            assert r["total_cpu_s"] > 0
            assert r["meets_rtf_target"] == (r["rtf_total"] >= bs.TARGET_SIM_REAL_TIME_FACTOR)
            assert r["qp_failures"] == 0
            assert 0 < r["compute_median_us"] <= r["compute_p99_us"]
            if not r["refit_worker"] or not result["refit_worker_available"]:
                assert r["refits_in_worker"] == 0
        # The worker changes the speed, never the run.
        assert rows[0]["tilt_end_deg"] == rows[1]["tilt_end_deg"], world
        assert [r["log_bytes"] is not None and r["log_bytes"] > 0 for r in rows] == [
            False,
            False,
            False,
            True,
        ]
    text = sim_run["stderr"]
    versions = text.split("versions: ", 1)[1].split("\n", 1)[0]
    assert "mcap " in versions
    assert "mujoco " in versions
    assert result["machine"]["versions"]["mujoco"]
    assert text.count("target full-stack sim ≥ 5× real time") == 8
    assert "machine load: load average" in text


def test_sim_times_the_world_step_and_the_controller_tick_per_world(sim_run):
    result = sim_run["result"]
    for world, w in result["worlds"].items():
        t = w["timing"]
        assert (t["ticks_per_round"], t["rounds"], t["warmup_ticks"]) == (101, 2, 200), world
        for piece in ("world_step", "controller_tick"):
            s = t[piece]
            assert s["calls"] == 101 * 2
            assert 0 < s["median_us"] <= s["p99_us"] <= s["max_us"]
            assert len(t[f"{piece}_round_medians_us"]) == 2
    ratio = result["world_step_ratio"]
    steps = [result["worlds"][w]["timing"]["world_step"] for w in ("mujoco", "paper")]
    assert ratio["median"] == pytest.approx(steps[0]["median_us"] / steps[1]["median_us"])
    assert ratio["p99"] == pytest.approx(steps[0]["p99_us"] / steps[1]["p99_us"])
    assert ratio["target"] == bs.TARGET_WORLD_STEP_RATIO
    assert ratio["meets_target"] == (ratio["median"] <= bs.TARGET_WORLD_STEP_RATIO)
    for before_after in ("load_average_before", "load_average_after"):
        assert result[before_after] is None or len(result[before_after]) == 3


def test_sim_worlds_option_prints_both_worlds_rows_side_by_side(sim_report):
    assert sim_report["code"] == 0
    text = sim_report["stdout"]  # without --json the report is on stdout
    assert "worlds paper, mujoco" in text
    assert "mujoco " in text.split("versions: ", 1)[1].split("\n", 1)[0]
    table = text.split("  variant ", 1)[1].split("\n\n", 1)[0].splitlines()[1:]
    assert len(table) == 2 * len(VARIANTS)
    # Each variant's row on paper, then the row of the same variant on mujoco.
    assert [line.split()[-10] for line in table] == ["paper", "mujoco"] * len(VARIANTS)
    for variant, line in zip(VARIANTS, table[::2], strict=True):
        assert line.strip().startswith(variant)
    costs = text.split("per control tick, µs", 1)[1]
    assert any(line.split()[:1] == ["paper"] for line in costs.splitlines())
    assert any(line.split()[:1] == ["mujoco"] for line in costs.splitlines())
    assert "world step mujoco / paper (quasi-static plant tick): median " in costs
    for world in ("paper", "mujoco"):
        assert text.count(f"target full-stack sim ≥ 5× real time, {world},") == len(VARIANTS)
    assert text.count("target MuJoCo world step ≤ 0.25 × quasi-static plant tick") == 1


def test_an_unknown_world_is_refused_naming_the_valid_ones():
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = cli.main(["bench", "sim", "--worlds", "paper,bullet", "--turns", "0.01"])
    assert code == EXIT_USAGE == 2
    message = stderr.getvalue()
    assert "Traceback" not in message
    assert message.startswith("align-ctrl bench: error: --worlds 'paper,bullet'")
    assert "'bullet'" in message
    assert "the worlds are mujoco, paper" in message
    assert stdout.getvalue() == ""
    assert "bench sim:" not in message  # refused before anything ran


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["bench", "controller", "--ticks", "0"], "--ticks"),
        (["bench", "sim", "--turns", "0"], "--turns"),
        (["bench", "sim", "--turns", "nan"], "--turns"),
        (["bench", "sim", "--repeats", "0"], "--repeats"),
        (["bench", "sim", "--worlds", "paper,paper"], "--worlds"),
        (["bench", "sim", "--worlds", "paper,"], "--worlds"),
        (["bench", "sim", "--worlds", "PAPER"], "--worlds"),
    ],
)
def test_bad_arguments_are_usage_errors(argv, flag):
    args = _parser().parse_args(argv)
    with pytest.raises(UsageError, match=flag):
        args.handler(args)


def test_bench_needs_a_benchmark_name_and_estimator_still_parses():
    with contextlib.redirect_stderr(io.StringIO()), pytest.raises(SystemExit):
        _parser().parse_args(["bench"])
    args = _parser().parse_args(["bench", "estimator", "--quick", "--seeds", "2"])
    assert args.handler is bench.run
    assert (args.quick, args.seeds) == (True, 2)
