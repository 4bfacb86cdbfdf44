"""``align-ctrl bench envelope`` on a tiny grid: the table's rows and columns, the files, and
that a refused, failing or stopped run is a row, never a crash (the figures of 0.2-turn runs
say nothing about the controller); and the hardest rows of the documented table, in full, held
to the figures docs/benchmarks.md gives."""

import argparse
import contextlib
import csv
import io
import json
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from types import SimpleNamespace

import numpy as np
import pytest

from align_ctrl.cli.common import UsageError
from align_ctrl.config import AlignConfig
from align_ctrl.errors import DriverError
from sim.bench import envelope, envelope_report
from sim.commands import bench

TINY = [
    "bench",
    "envelope",
    "--misalignments-deg",
    "5",
    "--directions-deg",
    "0",
    "--offsets-mm",
    "config",
    "--admittance-gains",
    "0.02",
    "--set",
    "runner.turns=0.2",
    "--workers",
    "0",
]


def _run(argv):
    parser = argparse.ArgumentParser(prog="align-ctrl")
    bench.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = args.handler(args)
    return code, stdout.getvalue(), stderr.getvalue()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("bench_envelope")
    code, stdout, stderr = _run([*TINY, "--json", "--out-dir", str(out_dir)])
    return {"code": code, "result": json.loads(stdout), "stderr": stderr, "out_dir": out_dir}


def test_tiny_grid_gives_one_row_per_point_with_both_controllers(tiny):
    assert tiny["code"] == 0
    result = tiny["result"]
    assert result["runs"] == 2  # the tuning run is the admittance row: reused, not rerun
    (row,) = result["rows"]
    assert row["misalignment_deg"] == 5.0
    assert row["direction_deg"] == 0.0
    assert row["offset_mm"] == [5.0, 0.0, 0.0]
    assert row["k_factor"] == 1.0
    assert row["admittance"]["gain"] == 0.02
    assert result["tuning"][0]["chosen_gain"] == 0.02
    for o in (row["estimator"], row["admittance"]):
        assert o["status"] == "completed"
        assert o["reason"] is None
        m = o["metrics"]
        for key in ("misalignment_final_deg", "lateral_force_final_N", "convergence_time_s"):
            assert key in m
        assert 0.15 < m["turns"] < 0.21
    assert set(row["verdicts"]) == set(envelope.VERDICTS)
    assert row["verdicts"]["completed"] is True
    assert result["summary"]["rows"] == 1
    assert result["config"]["base_changes"] == {"runner.turns": 0.2}
    assert result["machine"]["versions"]["align-ctrl"]


def test_tiny_grid_prints_the_table_the_summary_and_the_machine(tiny):
    text = tiny["stderr"]  # --json: the report goes to stderr
    for heading in ("final°", "lat N", "t0.1 s", "stopped", "≤0.005°", "≤0.05N", "2×fast"):
        assert heading in text
    table = [line for line in text.splitlines() if line.startswith("    5     0 (5, 0, 0)")]
    assert len(table) == 1
    assert "machine:" in text
    assert "versions:" in text
    assert "summary: 1 estimator rows" in text
    assert "worst estimator final misalignment" in text


def test_tiny_grid_writes_json_and_csv_and_never_overwrites(tiny):
    out = tiny["out_dir"]
    saved = json.loads((out / "envelope_benchmark.json").read_text(encoding="utf-8"))
    assert saved["rows"] == tiny["result"]["rows"]
    with open(out / "envelope_benchmark.csv", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 1
    for column in (
        "misalignment_deg",
        "offset_x_mm",
        "est_misalignment_final_deg",
        "adm_convergence_time_s",
        "est_status",
        "ok_final",
        "ok_faster",
    ):
        assert column in rows[0]
    with pytest.raises(UsageError, match="--force"):
        _run([*TINY, "--out-dir", str(out)])


def _fake_run(config):
    if config.controller.mode == "estimator":
        raise ValueError("sensor range: 11.2 N·m expected at the start, range 10 N·m")
    raise RuntimeError("the plant diverged")


def test_refused_and_failing_runs_are_rows_not_crashes(monkeypatch):
    monkeypatch.setattr(envelope, "run_closed_loop", _fake_run)
    config = envelope.EnvelopeConfig(
        base=AlignConfig(),
        misalignments_deg=(15.0,),
        directions_deg=(0.0,),
        offsets_m=((0.005, 0.0, 0.0),),
        admittance_gains=(0.02, 0.04),
        workers=0,
    )
    result = envelope.run_envelope(config)
    (row,) = result["rows"]
    est, adm = row["estimator"], row["admittance"]
    assert est["status"] == "refused"
    assert est["reason"].startswith("sensor range")
    assert adm["status"] == "error"
    assert "RuntimeError: the plant diverged" in adm["reason"]
    # No gain ran at the tuning point: the configuration's gain runs there instead.
    assert adm["gain"] == AlignConfig().controller.admittance_gain
    assert result["runs"] == 4
    assert row["verdicts"]["completed"] is True  # refused before servoing is allowed
    assert row["verdicts"]["final"] is None  # nothing to judge
    text = envelope_report.format_report(result)
    assert "refused: sensor range" in text
    assert "error: RuntimeError" in text
    assert "(1 n/a)" in text


def test_a_stop_at_the_start_is_a_stopped_row_without_metrics(monkeypatch):
    reason = "torque 8.61 N·m above the limit 8.0 N·m"
    stopped = SimpleNamespace(t=np.empty(0), stop_reason=reason, events=[f"stop: {reason}"])
    monkeypatch.setattr(envelope, "run_closed_loop", lambda config: stopped)
    outcome = envelope.run_point(AlignConfig(), {"world.misalignment_deg": 15.0})
    assert outcome["status"] == "stopped"
    assert outcome["reason"] == reason
    assert outcome["metrics"] is None
    verdicts = envelope._verdicts(outcome, {**outcome, "gain": 0.02})
    assert verdicts["completed"] is False
    assert verdicts["final"] is False


def test_refusals_are_value_errors_and_align_ctrl_errors():
    assert envelope._is_refusal(ValueError("out of range"))
    assert envelope._is_refusal(DriverError("no sensor"))
    assert not envelope._is_refusal(RuntimeError("bug"))


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--offsets-mm", "1,2", "X,Y,Z"),
        ("--misalignments-deg", "20", "0 to 15"),
        ("--k-factors", "0", "> 0"),
        ("--directions-deg", "north", "comma-separated"),
    ],
)
def test_bad_grid_values_are_usage_errors(flag, value, message):
    with pytest.raises(UsageError, match=message):
        _run(["bench", "envelope", f"{flag}={value}", "--workers", "0"])


# The envelope's claim (docs/benchmarks.md, the envelope with k believed at 1×, 0.6× and
# 1.4×): every row that servoed ends within these two figures. The rows held here are the
# hardest of that table: where the worst final misalignment and the worst lateral force were
# measured.
DOCUMENTED_WORST_FINAL_DEG = 0.00068
DOCUMENTED_WORST_LATERAL_N = 0.0039
HARDEST_ROWS = [
    envelope.Point(15.0, 280.0, envelope.SECOND_OFFSET_M, 1.4),
    envelope.Point(15.0, 100.0, envelope.SECOND_OFFSET_M, 1.4),
]


def test_the_hardest_envelope_rows_end_within_twice_the_documented_figures():
    base = AlignConfig()
    runs = [(base, envelope.point_overrides(p, base, "estimator")) for p in HARDEST_ROWS]
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=len(runs), mp_context=context) as pool:
        outcomes = list(pool.map(envelope.run_point, *zip(*runs, strict=True)))
    for point, outcome in zip(HARDEST_ROWS, outcomes, strict=True):
        assert outcome["status"] == "completed", (point.label(), outcome["reason"])
        m = outcome["metrics"]
        assert m["turns"] > 0.99, point.label()
        assert m["misalignment_final_deg"] <= 2 * DOCUMENTED_WORST_FINAL_DEG, point.label()
        assert m["lateral_force_final_N"] <= 2 * DOCUMENTED_WORST_LATERAL_N, point.label()
