"""Gain studies: spec validation, point ids, kill-and-resume, Dask, the report, CLI.

The infrastructure runs on the full-stack path with tiny episodes (turns = 0.02). Points are
overlays on a base configuration (the embedded defaults unless a study names another); tests
at the end check that the base reaches the points, their ids and the guard of a results
folder. The kill test runs a small driver in a subprocess whose evaluate function records
each point it starts (the documented ``evaluate`` hook around the real full-path
evaluation), so the test can tell which points each run computed.
"""

from __future__ import annotations

import io
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from align_ctrl.cli import main
from align_ctrl.config import ConfigError, load_config
from align_ctrl.configure import loop_estimator_settings
from align_ctrl.metrics import closed_loop_metrics
from sim.study import runner
from sim.study.output import (
    COLUMNS,
    METRIC_COLUMNS,
    TIMING_COLUMNS,
    StudyError,
    StudyInputError,
    read_results,
)
from sim.study.params import base_point, complete_point, point_config, point_overrides
from sim.study.report import pareto_front, write_report
from sim.study.runner import evaluate_full, run_study
from sim.study.spec import (
    PARAMETER_NAMES,
    base_config,
    config_digest,
    expand_points,
    load_spec,
    parse_spec,
    point_id,
    spec_hash,
)

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
BASE = load_config()  # the embedded defaults: the base of a study that names none

# 2 × 2 gain sets × 3 scenarios = 12 points on the full stack, 0.02 turns (0.2 s) each.
SMALL = {
    "study": {"name": "small", "path": "full", "turns": 0.02, "seed": 3, "chunk_size": 2},
    "grid": {"tilt_gain_per_s": [1.5, 4.0], "max_tilt_rate_deg_s": [2.0, 6.0]},
    "scenarios": {"misalignment_deg": [2.0, 4.0, 6.0]},
}


def _comparable(rows):
    """Rows by point_id without the timing columns (they differ between any two runs)."""
    return {r["point_id"]: {k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows}


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    """The small study computed cleanly in this process (no pool): the reference results."""
    out = tmp_path_factory.mktemp("clean")
    result = run_study(parse_spec(SMALL), out, workers=0, progress=False)
    assert (result.total, result.computed, result.failed) == (12, 12, 0)
    return _comparable(read_results(out / "results.csv"))


# --------------------------------------------------------------------------- spec


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (
            {"study": {"name": "x"}, "grid": {"tilt_gain": [1.0]}},
            ["grid.tilt_gain", "tilt_gain_per_s"],
        ),
        (
            {"study": {"name": "x"}, "grid": {"misalignment_deg": [1.0]}},
            ["grid.misalignment_deg", "[scenarios]"],
        ),
        (
            {"study": {"name": "x"}, "scenarios": {"force_gain_m_per_Ns": [0.0]}},
            ["scenarios.force_gain_m_per_Ns", "[grid]"],
        ),
        ({"study": {"name": "x", "path": "fast"}}, ["study.path", "'reduced' or 'full'"]),
        ({"study": {"name": "x", "turns": "1"}}, ["study.turns", "valid number"]),
        ({"study": {"name": "x", "turns": 0}}, ["study.turns", "greater than 0"]),
        ({"study": {"name": "x", "chunk": 3}}, ["study.chunk", "remove it"]),
        ({"study": {}}, ["study.name", "Field required", "add it"]),
        (
            {"study": {"name": "x"}, "grid": {"tilt_gain_per_s": [-1.0]}},
            ["grid.tilt_gain_per_s", "controller.tilt_gain_per_s", "physical bounds (0,"],
        ),
        (
            {"study": {"name": "x"}, "grid": {"tilt_gain_per_s": 3.0}},
            ["grid.tilt_gain_per_s", "list"],
        ),
        (
            {"study": {"name": "x"}, "grid": {"tilt_gain_per_s": [1.0, 1]}},
            ["grid.tilt_gain_per_s", "twice"],
        ),
        (
            {"study": {"name": "x"}, "grid": {"controller": ["pid"]}},
            ["grid.controller", "estimator"],
        ),
        (
            {
                "study": {"name": "x"},
                "random": {"n": 3, "tilt_gain_per_s": {"low": 3.0, "high": 1.0}},
            },
            ["random.tilt_gain_per_s", "below high"],
        ),
        (
            {
                "study": {"name": "x"},
                "random": {"n": 3, "force_gain_m_per_Ns": {"low": 0.0, "high": 1.0, "log": True}},
            },
            ["random.force_gain_m_per_Ns", "low > 0"],
        ),
        (
            {"study": {"name": "x"}, "random": {"tilt_gain_per_s": {"low": 1.0, "high": 2.0}}},
            ["random.n", "Field required"],
        ),
        (
            {
                "study": {"name": "x"},
                "random": {"n": 2, "tilt_gain_per_s": {"low": 1, "high": 2, "lg": 1}},
            },
            ["random.tilt_gain_per_s.lg"],
        ),
        (
            {
                "study": {"name": "x"},
                "grid": {"tilt_gain_per_s": [1.0]},
                "random": {"n": 2, "tilt_gain_per_s": {"low": 1.0, "high": 2.0}},
            },
            ["grid.tilt_gain_per_s", "[random]"],
        ),
        ({"study": {"name": "x"}, "scenarios": {"seed": [1.5]}}, ["scenarios.seed", "integer"]),
        ({"study": {"name": "a b"}}, ["study.name", "folder"]),
        (
            {
                "study": {"name": "x"},
                "grid": {"tilt_gain_per_s": list(range(1, 1001))},
                "scenarios": {"seed": list(range(1001))},
            },
            ["1,001,000 points"],
        ),
    ],
)
def test_spec_errors_name_the_field_and_the_fix(data, expected):
    with pytest.raises(ConfigError) as caught:
        parse_spec(data, "study.toml")
    message = str(caught.value)
    assert message.startswith("invalid study specification in study.toml")
    for text in expected:
        assert text in message


def test_load_spec_reports_missing_files_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_spec(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[study\nname = 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_spec(bad)


def test_the_default_study_is_1000_one_turn_points_on_the_reduced_path():
    spec = load_spec(REPO / "config" / "study.toml")
    points = expand_points(spec, BASE)
    assert len(points) == spec.count_points() == 1000
    assert len({p["point_id"] for p in points}) == 1000
    assert (spec.study.path, spec.study.turns) == ("reduced", 1.0)
    assert {p["seed"] for p in points} == {spec.study.seed}  # common random numbers
    assert spec.study.config is None  # on the embedded defaults


def test_point_ids_are_stable_and_depend_on_the_values_only():
    assert point_id({}, BASE) == point_id({"controller": "estimator"}, BASE)
    # A parameter at the base's value is the same simulation as leaving it out.
    assert point_id(base_point(BASE), BASE) == point_id({}, BASE)
    a = point_id({"tilt_gain_per_s": 2, "misalignment_deg": 5.0, "seed": 0}, BASE)
    b = point_id({"seed": 0, "misalignment_deg": 5, "tilt_gain_per_s": 2.0, "point_id": "x"}, BASE)
    assert a == b
    nudged = point_id({"tilt_gain_per_s": 2.0000001}, BASE)
    assert nudged != point_id({"tilt_gain_per_s": 2.0}, BASE)
    assert point_id({"direction_deg": -0.0}, BASE) == point_id({"direction_deg": 0.0}, BASE)
    with pytest.raises(ValueError, match="unknown study parameter"):
        point_id({"tilt_gain": 1.0}, BASE)
    # Not the machine's or the run's: another interpreter, another hash seed, the same id (a
    # rerun that recomputed ids differently would recompute everything).
    code = (
        "from align_ctrl.config import load_config; from sim.study.spec import point_id;"
        " print(point_id({'misalignment_deg': 5, 'tilt_gain_per_s': 2, 'seed': 0}, load_config()))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    other = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert other.stdout.strip() == a


def test_ids_and_the_spec_hash_change_with_the_base_configuration():
    """Another base is another simulation for every point: other ids, another spec hash
    (so a folder of the study on one base is never resumed on another)."""
    spec = parse_spec(SMALL)
    other = BASE.overlay({"controller.posture_gain_per_s": 0.3})
    ids = {p["point_id"] for p in expand_points(spec, BASE)}
    assert ids.isdisjoint(p["point_id"] for p in expand_points(spec, other))
    assert spec_hash(spec, other) != spec_hash(spec, BASE)
    assert config_digest(other) != config_digest(BASE)
    assert config_digest(BASE.overlay({})) == config_digest(BASE)
    never = BASE.overlay({"closed_loop.estimator.forgetting_time_s": math.inf})
    assert point_id({}, never) != point_id({"forgetting_time_s": 2.5}, never)


def test_expansion_counts_and_seeded_random_samples():
    data = {
        "study": {"name": "r", "seed": 7},
        "grid": {"controller": ["estimator", "admittance"]},
        "random": {
            "n": 5,
            "tilt_gain_per_s": {"low": 0.5, "high": 8.0, "log": True},
            "ready_min_turns": {"low": 0.0, "high": 0.3},
        },
        "scenarios": {"misalignment_deg": [2.0, 8.0], "seed": [0, 1]},
    }
    spec = parse_spec(data)
    points = expand_points(spec, BASE)
    assert len(points) == spec.count_points() == 2 * 5 * 2 * 2
    assert [p["point_id"] for p in points] == [p["point_id"] for p in expand_points(spec, BASE)]
    for p in points:
        assert 0.5 <= p["tilt_gain_per_s"] < 8.0
        assert 0.0 <= p["ready_min_turns"] < 0.3
        assert p["point_id"] == point_id(p, BASE)
    gains = [p["tilt_gain_per_s"] for p in points[:: 2 * 2]][:5]  # the 5 samples, first grid set
    assert len(set(gains)) == 5
    # Log-uniform: the samples are spread over decades, not bunched at the top.
    assert min(gains) < 4.0
    # A larger n keeps the first samples; another seed draws others.
    more = expand_points(parse_spec({**data, "random": {**data["random"], "n": 9}}), BASE)
    assert [p["tilt_gain_per_s"] for p in more[: 9 * 4 : 4]][:5] == gains
    other = expand_points(parse_spec({**data, "study": {"name": "r", "seed": 8}}), BASE)
    assert [p["tilt_gain_per_s"] for p in other[::4]][:5] != gains
    # The hash covers the points, path and turns; not the name or the chunking.
    renamed = parse_spec({**data, "study": {"name": "other", "seed": 7, "chunk_size": 3}})
    assert spec_hash(renamed, BASE) == spec_hash(spec, BASE)
    longer = parse_spec({**data, "study": {"name": "r", "seed": 7, "turns": 2}})
    assert spec_hash(longer, BASE) != spec_hash(spec, BASE)


def test_metric_columns_are_the_closed_loop_metrics(clean_run):
    """The CSV has a column for every metric the full path returns, and nothing made up."""
    import inspect

    source = inspect.getsource(closed_loop_metrics)
    for key in METRIC_COLUMNS:
        assert key == "stop_reason" or f'"{key}"' in source
    row = next(iter(clean_run.values()))
    metrics = evaluate_full([{k: row[k] for k in PARAMETER_NAMES}], 0.02, BASE)[0]
    assert set(metrics) - {"controller", "wall_s", "path"} == set(METRIC_COLUMNS)
    assert set(row) == set(COLUMNS) - set(TIMING_COLUMNS)


# --------------------------------------------------------------------------- runner


def recording_evaluate(points, turns, base):
    """Test double for the kill test: the real full path, but each point is logged as it
    starts (to $STUDY_PROBE_LOG) and takes $STUDY_PROBE_DELAY_S longer, so a kill lands
    while chunks are in flight."""
    log = Path(os.environ["STUDY_PROBE_LOG"])
    delay = float(os.environ.get("STUDY_PROBE_DELAY_S", "0"))
    out = []
    for p in points:
        with open(log, "a", encoding="utf-8") as handle:
            handle.write(point_id(p, base) + "\n")
        time.sleep(delay)
        out.extend(evaluate_full([p], turns, base))
    return out


DRIVER = """
import sys
import test_study
from sim.study.runner import run_study
from sim.study.spec import parse_spec
if __name__ == "__main__":
    run_study(parse_spec(test_study.SMALL), sys.argv[1], workers=2, progress=False,
              evaluate=test_study.recording_evaluate)
"""


def _driver(out: Path, log: Path) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(TESTS), str(REPO), env.get("PYTHONPATH", "")])
    env.update(STUDY_PROBE_LOG=str(log), STUDY_PROBE_DELAY_S="0.25")
    return subprocess.Popen(
        [sys.executable, "-c", DRIVER, str(out)],
        env=env,
        cwd=REPO,
        start_new_session=True,  # its own process group: the kill takes the workers too
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def _data_lines(path: Path) -> list[bytes]:
    return path.read_bytes().split(b"\n")[1:-1] if path.exists() else []


def test_kill_half_way_and_rerun_computes_each_missing_point_once(tmp_path, clean_run):
    out, csv_path = tmp_path / "study", tmp_path / "study" / "results.csv"
    first = _driver(out, tmp_path / "run1.log")
    deadline = time.monotonic() + 60
    while len(_data_lines(csv_path)) < 4 and first.poll() is None:
        assert time.monotonic() < deadline, "the study wrote no rows within 60 s"
        time.sleep(0.01)
    os.killpg(first.pid, signal.SIGKILL)  # the driver and its spawned workers, as a crash
    first.wait(timeout=10)
    assert first.returncode == -signal.SIGKILL, first.stderr.read().decode()
    first.stderr.close()

    recorded = {r["point_id"] for r in read_results(csv_path)}
    assert 4 <= len(recorded) < 12, "the kill should land half way"
    started_1 = (tmp_path / "run1.log").read_text().split()
    assert recorded <= set(started_1)
    # A write cut off by the kill leaves a torn last line; the rerun must drop it.
    with open(csv_path, "ab") as handle:
        handle.write(b"0123456789abcdef,estimator,1.5,")

    second = _driver(out, tmp_path / "run2.log")
    _, err = second.communicate(timeout=120)
    assert second.returncode == 0, err.decode()
    started_2 = (tmp_path / "run2.log").read_text().split()
    assert len(started_2) == len(set(started_2)), "a point was computed twice in the rerun"
    assert set(started_2) == set(clean_run) - recorded, "the rerun must compute only the rest"

    lines = _data_lines(csv_path)
    assert len(lines) == 12  # one row per point: none twice, the torn line gone
    assert csv_path.read_bytes().endswith(b"\n")
    assert b"0123456789abcdef" not in csv_path.read_bytes()
    assert _comparable(read_results(csv_path)) == clean_run  # 2 processes == this process


def test_dask_local_cluster_gives_the_same_results(tmp_path, clean_run):
    distributed = pytest.importorskip("distributed")
    with (
        distributed.LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        by_address = run_study(
            parse_spec(SMALL), tmp_path / "a", scheduler=cluster.scheduler_address, progress=False
        )
        # A Client too, on one scenario of the study (the same points: ids are their values').
        one_scenario = parse_spec({**SMALL, "scenarios": {"misalignment_deg": [4.0]}})
        by_client = run_study(one_scenario, tmp_path / "b", scheduler=client, progress=False)
    for result, points in ((by_address, 12), (by_client, 4)):
        assert result.executor.startswith("Dask at tcp://")
        assert (result.computed, result.failed) == (points, 0)
        rows = _comparable(read_results(result.results_csv))
        assert len(rows) == points
        assert rows == {pid: clean_run[pid] for pid in rows}


def test_reduced_path_resumes_bit_for_bit_and_agrees_across_chunkings(tmp_path):
    """The real sim/study/reduced.py through the runner: its metrics fill every column; a resumed
    run evaluates the same batches as a clean one, so it gives the same bits; other batches
    agree to rounding."""
    pytest.importorskip("sim.study.reduced")
    data = {
        "study": {"name": "reduced", "path": "reduced", "turns": 0.1, "chunk_size": 4},
        "grid": {"tilt_gain_per_s": [1.0, 4.0]},
        "scenarios": {"misalignment_deg": [2.0, 6.0], "seed": [0, 1]},
    }
    clean = run_study(parse_spec(data), tmp_path / "clean", workers=0, progress=False)
    assert (clean.computed, clean.failed) == (8, 0)
    rows = read_results(clean.results_csv)
    assert {r["path"] for r in rows} == {"reduced"}
    assert all(r["ticks"] and r["misalignment_final_deg"] is not None for r in rows)
    # Resume after losing the second chunk (the header and the first 4 rows survive).
    resumed_dir = tmp_path / "resumed"
    resumed_dir.mkdir()
    for name in ("study.json", "results.csv"):
        (resumed_dir / name).write_bytes((clean.out_dir / name).read_bytes())
    kept = (resumed_dir / "results.csv").read_bytes().split(b"\n")[:5]
    (resumed_dir / "results.csv").write_bytes(b"\n".join(kept) + b"\n")
    resumed = run_study(parse_spec(data), resumed_dir, workers=0, progress=False)
    assert (resumed.skipped, resumed.computed) == (4, 4)
    assert _comparable(read_results(resumed.results_csv)) == _comparable(rows)
    # One point per chunk (those of seed 0): other batches, the same results to rounding.
    alone_spec = parse_spec(
        {
            **data,
            "study": {**data["study"], "chunk_size": 1},
            "scenarios": {**data["scenarios"], "seed": [0]},
        }
    )
    alone = _comparable(
        read_results(run_study(alone_spec, tmp_path / "a", workers=0, progress=False).results_csv)
    )
    assert len(alone) == 4
    clean_rows = _comparable(rows)
    for pid, row in alone.items():
        for key, value in clean_rows[pid].items():
            if isinstance(value, float):
                assert row[key] == pytest.approx(value, rel=1e-12, abs=1e-300), key
            else:
                assert row[key] == value, key


def test_missing_distributed_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed → ImportError
    with pytest.raises(StudyInputError, match=r'pip install "align-ctrl\[study\]"'):
        run_study(parse_spec(SMALL), tmp_path, scheduler="tcp://127.0.0.1:8786", progress=False)


def test_missing_reduced_path_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "sim.study.reduced", None)
    spec = parse_spec({**SMALL, "study": {**SMALL["study"], "path": "reduced"}})
    with pytest.raises(StudyInputError, match=r"sim/study/reduced\.py.*path = \"full\""):
        run_study(spec, tmp_path, workers=0, progress=False)
    assert not (tmp_path / "results.csv").exists()


def _synthetic(points, turns, base):
    """Test double for the report: metrics as closed forms of the gains (s, deg, N·m).

    convergence = 2/tilt + m/rate; peak torque = 0.2 tilt + 0.05 m; (tilt 4, rate 4) never
    converges at m = 5°; (tilt 1, rate 1, force 0) is stopped by the supervisor at m = 5°.
    """
    out = []
    for p in points:
        tilt, rate, m = p["tilt_gain_per_s"], p["max_tilt_rate_deg_s"], p["misalignment_deg"]
        metrics = dict.fromkeys(METRIC_COLUMNS)
        metrics.update(
            ticks=1000,
            supervisor_stops=0,
            convergence_time_s=2.0 / tilt + m / rate,
            peak_torque_Nm=0.2 * tilt + 0.05 * m,
            misalignment_final_deg=0.01 / tilt,
            settled_torque_Nm=0.01 * rate + 0.001 * tilt,
        )
        if (tilt, rate) == (4.0, 4.0) and m == 5.0:
            metrics["convergence_time_s"] = None
        if (tilt, rate, p["force_gain_m_per_Ns"]) == (1.0, 1.0, 0.0) and m == 5.0:
            metrics.update(supervisor_stops=1, stop_reason="torque limit")
        out.append(metrics)
    return out


REPORT_SPEC = {
    "study": {"name": "synthetic", "path": "full", "chunk_size": 5},
    "grid": {
        "tilt_gain_per_s": [1.0, 2.0, 4.0],
        "max_tilt_rate_deg_s": [1.0, 2.0, 4.0],
        "force_gain_m_per_Ns": [0.0, 1e-4],
    },
    "scenarios": {"misalignment_deg": [2.0, 5.0]},
}


def test_report_writes_its_files_and_picks_the_right_gains(tmp_path):
    out = tmp_path / "study"
    run_study(parse_spec(REPORT_SPEC), out, workers=0, progress=False, evaluate=_synthetic)
    written = write_report(out / "results.csv", out)
    names = {p.name for p in written}
    assert names == {
        "summary.md",
        "best_gains.csv",
        "pareto_front.csv",
        "pareto_front.png",
        "pareto_front_rms.csv",
        "pareto_front_rms.png",
        "heatmap_misalignment_final.png",
        "heatmap_convergence_time.png",
        "gain_effects.png",
    }
    for path in written:
        assert path.parent == out
        assert path.stat().st_size > 0
        if path.suffix == ".png":
            assert path.read_bytes().startswith(b"\x89PNG")
    best = {r["metric"]: r for r in read_results_plain(out / "best_gains.csv")}
    # Fastest: 2/t + 3.5/r is lowest at (4, 4), which failed a scenario; next is (2, 4).
    conv = best["convergence_time_s"]
    assert (float(conv["tilt_gain_per_s"]), float(conv["max_tilt_rate_deg_s"])) == (2.0, 4.0)
    assert float(conv["median"]) == pytest.approx(2 / 2 + 3.5 / 4)
    # Gentlest: tilt 1; (1, 1, force 0) had a supervisor stop, so (1, 1, 1e-4) wins.
    peak = best["peak_torque_Nm"]
    assert float(peak["tilt_gain_per_s"]) == 1.0
    assert float(peak["force_gain_m_per_Ns"]) == 1e-4
    # The Pareto front equals brute-force non-domination over the robust gain sets.
    robust = {
        (t, r, f)
        for t in (1.0, 2.0, 4.0)
        for r in (1.0, 2.0, 4.0)
        for f in (0.0, 1e-4)
        if (t, r) != (4.0, 4.0) and (t, r, f) != (1.0, 1.0, 0.0)
    }
    score = {g: (2 / g[0] + 3.5 / g[1], 0.2 * g[0] + 0.175) for g in robust}
    expected = {
        (round(c, 9), round(p, 9))
        for g, (c, p) in score.items()
        if not any(o[0] <= c and o[1] <= p and (o[0] < c or o[1] < p) for o in score.values())
    }
    front = read_results_plain(out / "pareto_front.csv")
    got = {
        (round(float(r["convergence_time_s"]), 9), round(float(r["peak_torque_Nm"]), 9))
        for r in front
    }
    assert got == expected
    summary = (out / "summary.md").read_text(encoding="utf-8")
    assert "points: 36 of 36" in summary
    assert "never converged: 2; supervisor stops: 1; errors: 0" in summary
    assert "Pareto front" in summary
    assert "tilt_gain_per_s = 2" in summary


def read_results_plain(path: Path) -> list[dict[str, str]]:
    import csv

    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def test_pareto_front_keeps_exactly_the_non_dominated_points():
    points = [(3.0, 1.0), (1.0, 3.0), (2.0, 2.0), (2.5, 2.5), (1.0, 3.0), (4.0, 0.5), (1.5, 4.0)]
    assert pareto_front(points) == [1, 2, 0, 5]


def test_points_that_raise_get_an_error_row_and_are_retried(tmp_path):
    spec = parse_spec(REPORT_SPEC)

    def flaky(points, turns, base):
        if any(p["tilt_gain_per_s"] == 2.0 and p["misalignment_deg"] == 5.0 for p in points):
            raise RuntimeError("solver blew up\non two lines")
        return _synthetic(points, turns, base)

    first = run_study(spec, tmp_path, workers=0, progress=False, evaluate=flaky)
    assert (first.computed, first.failed) == (36, 6)
    assert all("RuntimeError: solver blew up on two lines" in f for f in first.failures)
    rows = read_results(tmp_path / "results.csv")
    assert sum(bool(r["error"]) for r in rows) == 6  # only the bad points, not their chunks
    second = run_study(spec, tmp_path, workers=0, progress=False, evaluate=_synthetic)
    assert (second.skipped, second.computed, second.failed) == (30, 6, 0)
    assert not any(r["error"] for r in read_results(tmp_path / "results.csv"))
    assert len(_data_lines(tmp_path / "results.csv")) == 42  # the error rows are kept too


def test_an_evaluate_that_breaks_its_contract_stops_the_study(tmp_path):
    with pytest.raises(StudyError, match="list of 5 metrics dicts"):
        run_study(
            parse_spec(REPORT_SPEC), tmp_path, workers=0, progress=False, evaluate=lambda *a: []
        )
    with pytest.raises(StudyInputError, match="module-level function"):
        run_study(
            parse_spec(REPORT_SPEC), tmp_path, workers=2, progress=False, evaluate=lambda *a: []
        )


def test_a_folder_of_another_study_is_refused(tmp_path):
    run_study(parse_spec(REPORT_SPEC), tmp_path, workers=0, progress=False, evaluate=_synthetic)
    before = (tmp_path / "results.csv").read_bytes()
    other = {**REPORT_SPEC, "scenarios": {"misalignment_deg": [2.0, 6.0]}}
    with pytest.raises(StudyInputError, match=r"different study.*another --out folder"):
        run_study(parse_spec(other), tmp_path, workers=0, progress=False, evaluate=_synthetic)
    assert (tmp_path / "results.csv").read_bytes() == before


def test_progress_bar_is_quiet_off_a_terminal_and_shows_rate_and_eta_on_one():
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    quiet = io.StringIO()
    bar = runner._Progress("s", 10, 2, True, quiet)
    bar.advance(1)
    bar.close()
    assert quiet.getvalue() == ""
    tty = Terminal()
    bar = runner._Progress("s", 10, 2, True, tty)
    time.sleep(0.01)
    bar.advance(1)
    bar.close()
    drawn = tty.getvalue()
    assert "3/10 points" in drawn
    assert "pts/s" in drawn
    assert "ETA" in drawn
    assert drawn.endswith("\n")
    assert runner._Progress("s", 10, 2, False, Terminal()).stream.getvalue() == ""


# --------------------------------------------------------------------------- CLI


def _toml(path: Path, misalignments: list[float]) -> Path:
    path.write_text(
        '[study]\nname = "cli"\npath = "full"\nturns = 0.01\n'
        "[grid]\ntilt_gain_per_s = [2.0, 5.0]\n"
        f"[scenarios]\nmisalignment_deg = {misalignments}\n",
        encoding="utf-8",
    )
    return path


def test_cli_runs_resumes_and_redraws_the_report(tmp_path, capsys):
    config, out = _toml(tmp_path / "s.toml", [3.0]), tmp_path / "out"
    argv = ["study", "--config", str(config), "--out", str(out), "--workers", "0"]
    assert main([*argv, "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "2 computed, 0 already there, 0 failed" in text
    assert (out / "summary.md").is_file()
    assert (out / "study.json").is_file()
    assert main(argv) == 0
    assert "0 computed, 2 already there" in capsys.readouterr().out
    (out / "summary.md").unlink()
    assert main(["study", "report", str(out)]) == 0
    assert "summary.md" in capsys.readouterr().out
    assert (out / "summary.md").is_file()
    # The same folder with another study: refused, nothing touched.
    assert (
        main(["study", "--config", str(_toml(tmp_path / "t.toml", [6.0])), "--out", str(out)]) == 2
    )
    assert "different study" in capsys.readouterr().err
    assert len(read_results(out / "results.csv")) == 2


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["study"], "--config is required"),
        (["study", "--config", "x.toml", "--scheduler", "localhost:8786"], "tcp://HOST:PORT"),
        (["study", "--config", "x.toml", "--workers", "-1"], "--workers -1"),
        (["study", "--config", "x.toml", "--workers", "2", "--scheduler", "tcp://h:1"], "exclude"),
        (["study", "--config", "missing.toml"], "does not exist"),
        (["study", "report", "no-such-dir"], "has no results.csv"),
    ],
)
def test_cli_usage_errors_exit_2_and_say_the_fix(argv, expected, capsys):
    assert main(argv) == 2
    assert expected in capsys.readouterr().err


def test_cli_spec_errors_name_the_field(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[study]\nname = "x"\n[grid]\ntilt_gain = [1.0]\n', encoding="utf-8")
    assert main(["study", "--config", str(bad)]) == 2
    assert "grid.tilt_gain" in capsys.readouterr().err


def test_every_study_parameter_is_a_csv_column():
    assert COLUMNS[0] == "point_id"
    assert COLUMNS[-3:] == ("path", "wall_s", "error")
    assert len(set(COLUMNS)) == len(COLUMNS)
    assert COLUMNS[1 : 1 + len(PARAMETER_NAMES)] == PARAMETER_NAMES
    assert len(PARAMETER_NAMES) == 19  # controller, 9 gains, 9 scenario parameters


# --------------------------------------------------------------------------- base configuration


def test_every_parameter_is_a_configuration_key_both_ways():
    """A point is an overlay: each name writes its key (with its unit conversion), and the
    configuration it makes reads back as the point; names a point leaves out are the base's."""
    base = BASE.overlay({"controller.tilt_gain_per_s": 1.5, "world.seed": 4})
    point = {
        "controller": "admittance",
        "max_tilt_rate_deg_s": 6.0,
        "forgetting_time_s": 4.0,
        "ready_min_turns": 0.2,
        "max_jerk_rad_s3": 15.0,
        "direction_deg": 30.0,
        "offset_x_mm": 3.0,
        "offset_y_mm": -2.0,
        "k_factor": 1.3,
        "torque_bias_y_Nm": 0.05,
        "coulomb_Nm": 0.1,
    }
    config = point_config(point, base)
    assert config.controller.mode == "admittance"
    assert config.controller.max_tilt_rate_deg_s == 6.0
    assert loop_estimator_settings(config).forgetting_time_s == 4.0
    assert config.closed_loop.estimator["ready_min_turns"] == 0.2
    assert config.smoothing.max_jerk_rad_s3 == 15.0
    assert config.world.misalignment_direction_deg == 30.0
    assert config.world.offset == pytest.approx((0.003, -0.002, base.world.offset[2]))
    assert config.contact.k == pytest.approx(1.3 * base.world.contact.k)
    assert config.world.contact == base.world.contact  # the truth stays; the belief moves
    assert config.world.sensor.bias[4] == 0.05
    assert config.world.valve.coulomb_Nm == 0.1
    full = complete_point(point, base)
    assert (full["tilt_gain_per_s"], full["seed"]) == (1.5, 4)  # from the base
    converted = {"offset_x_mm", "offset_y_mm", "k_factor"}  # to m and a ratio, and back
    assert base_point(config) == {
        name: pytest.approx(value) if name in converted else value for name, value in full.items()
    }
    # A point at the base's values changes nothing: the base stays exact.
    assert point_overrides(base_point(base), base) == {}


def test_the_noise_seed_is_the_base_configuration_s_unless_the_study_sets_one():
    spec = parse_spec({"study": {"name": "s"}, "scenarios": {"misalignment_deg": [2.0, 4.0]}})
    seeded = BASE.overlay({"world.seed": 9})
    assert {p["seed"] for p in expand_points(spec, seeded)} == {9}
    assert {p["seed"] for p in expand_points(parse_spec(SMALL), seeded)} == {3}  # [study] seed


def test_a_value_outside_its_configuration_key_s_range_names_the_study_field():
    spec = parse_spec({"study": {"name": "s"}, "scenarios": {"misalignment_deg": [2.0, 20.0]}})
    with pytest.raises(ConfigError, match=r"scenarios\.misalignment_deg = 20\.0.*world\.misalign"):
        expand_points(spec, BASE)
    base = BASE.overlay({"controller.mode": "open-loop"})
    with pytest.raises(ValueError, match=r"base configuration's controller\.mode"):
        expand_points(parse_spec({"study": {"name": "s"}}), base)


def _study_with_base(
    folder: Path, base_lines: str, path: str = "full", turns: float = 0.02
) -> Path:
    """A two-point study file beside a base configuration file of ``base_lines``."""
    (folder / "configs").mkdir(exist_ok=True)
    (folder / "configs" / "base.toml").write_text(base_lines, encoding="utf-8")
    study = folder / "study.toml"
    study.write_text(
        f'[study]\nname = "based"\npath = "{path}"\nturns = {turns}\nconfig = "configs/base.toml"\n'
        "[scenarios]\nmisalignment_deg = [3.0, 6.0]\n",
        encoding="utf-8",
    )
    return study


def test_a_study_s_base_config_reaches_the_points_on_the_full_path(tmp_path):
    """[study] config names a configuration (relative to the study file): its keys that no
    study parameter covers (here the QP's posture gain) reach every point's simulation, and
    its ids, which differ from the same study on the embedded defaults."""
    study = _study_with_base(tmp_path, "[controller]\nposture_gain_per_s = 0.05\n")
    spec = load_spec(study)
    base = base_config(spec, study)
    assert base.controller.posture_gain_per_s == 0.05
    on_base = run_study(spec, tmp_path / "a", workers=0, progress=False, base=base)
    on_defaults = run_study(spec, tmp_path / "b", workers=0, progress=False, base=BASE)
    a = {r["misalignment_deg"]: r for r in read_results(on_base.results_csv)}
    b = {r["misalignment_deg"]: r for r in read_results(on_defaults.results_csv)}
    assert set(a) == set(b) == {3.0, 6.0}
    for m in (3.0, 6.0):
        assert a[m]["point_id"] != b[m]["point_id"]
        assert a[m]["misalignment_final_deg"] != b[m]["misalignment_final_deg"]
    # The folder records the base: study.json its changes, base_config.toml all of it.
    recorded = json.loads((tmp_path / "a" / "study.json").read_text(encoding="utf-8"))
    assert recorded["base_config"]["changes"] == {"controller.posture_gain_per_s": 0.05}
    assert load_config(tmp_path / "a" / "base_config.toml") == base


def test_a_study_s_base_config_reaches_the_points_on_the_reduced_path(tmp_path):
    # Half a turn: the estimate is ready and the noise moves the tilt it drives.
    noise = "[world.sensor]\ntorque_noise_Nm = 2.5e-3\n"
    study = _study_with_base(tmp_path, noise, "reduced", turns=0.5)
    spec = load_spec(study)
    base = base_config(spec, study)
    noisy = run_study(spec, tmp_path / "a", workers=0, progress=False, base=base)
    quiet = run_study(spec, tmp_path / "b", workers=0, progress=False, base=BASE)
    a, b = read_results(noisy.results_csv), read_results(quiet.results_csv)
    assert {r["point_id"] for r in a}.isdisjoint(r["point_id"] for r in b)
    for ra, rb in zip(a, b, strict=True):
        assert ra["misalignment_initial_deg"] == rb["misalignment_initial_deg"]
        assert ra["misalignment_final_deg"] != rb["misalignment_final_deg"]


def test_the_reduced_path_refuses_a_world_it_is_not_calibrated_for(tmp_path):
    study = _study_with_base(tmp_path, "[world]\njoint_stiffness_Nm_per_deg = 0.3\n", "reduced")
    spec = load_spec(study)
    base = base_config(spec, study)
    with pytest.raises(StudyInputError, match=r'joint_stiffness_Nm_per_deg = 0\.3.*path = "full"'):
        run_study(spec, tmp_path / "out", workers=0, progress=False, base=base)
    assert not (tmp_path / "out" / "results.csv").exists()


def test_cli_set_changes_the_base_and_a_folder_on_another_base_is_refused(tmp_path, capsys):
    study = _toml(tmp_path / "s.toml", [3.0])
    out = tmp_path / "out"
    argv = ["study", "--config", str(study), "--out", str(out), "--workers", "0"]
    assert main([*argv, "--set", "world.sensor.torque_noise_Nm=1e-3", "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "differs from the embedded defaults in world.sensor.torque_noise_Nm" in captured.err
    assert "world.sensor.torque_noise_Nm = 0.001" in (out / "summary.md").read_text("utf-8")
    assert main([*argv, "--set", "world.sensor.torque_noise_Nm=1e-3"]) == 0  # the same: resume
    assert "0 computed, 2 already there" in capsys.readouterr().out
    assert main(argv) == 2  # the same study file on the embedded defaults: another study
    err = capsys.readouterr().err
    assert "different study" in err
    assert "base configuration differs in world.sensor.torque_noise_Nm" in err
    assert main([*argv, "--set", "world.sensor.torque_noise=1"]) == 2
    assert "world.sensor.torque_noise" in capsys.readouterr().err
    bad_base = tmp_path / "b.toml"
    bad_base.write_text('[study]\nname = "x"\nconfig = "nope.toml"\n', encoding="utf-8")
    assert main(["study", "--config", str(bad_base), "--out", str(tmp_path / "x")]) == 2
    assert "study.config = 'nope.toml'" in capsys.readouterr().err
