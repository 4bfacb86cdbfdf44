"""Hostile outputs, sizes and study folders: nothing lost.

Every case runs ``align-ctrl`` in process through the shared harness (tests/hostile_cli.py)
and checks the four promises of a clean error: the documented exit code, no traceback, a
message naming the flag or file, and no pre-existing file changed. The outputs are checked
before any work starts, so no case here simulates (the few that do, a resumed study or
tuning, simulate a hundredth of a turn). Unit tests of the pieces (atomic writes, the results
reader, the Dask TLS arguments) follow.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from hostile_cli import assert_clean_error, run_cli, snapshot

from align_ctrl.cli.common import (
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    atomic_path,
    check_workers,
    output_path,
    usable_cpus,
    write_atomic,
)

STUDY_TOML = (
    '[study]\nname = "h"\npath = "full"\nturns = 0.01\nseed = 1\n'
    "[grid]\ntilt_gain_per_s = [2.0]\n[scenarios]\nmisalignment_deg = [3.0]\n"
)
TUNE_TOML = (
    '[study]\nname = "ht"\npath = "reduced"\nturns = 0.05\nseed = 3\n'
    "[grid]\nforce_gain_m_per_Ns = [2.0e-4]\n"
    "[random]\nn = 1\ntilt_gain_per_s = {low = 0.5, high = 8.0, log = true}\n"
    "[scenarios]\nmisalignment_deg = [3.0]\n"
)
CONFIG_TOML = "[runner]\nturns = 0.05\n"


def _files(tmp: Path) -> None:
    """The pre-existing files every case may point at."""
    (tmp / "cfg.toml").write_text(CONFIG_TOML, encoding="utf-8")
    (tmp / "study.toml").write_text(STUDY_TOML, encoding="utf-8")
    (tmp / "tune.toml").write_text(TUNE_TOML, encoding="utf-8")
    for name in ("old.png", "old.csv", "old.mcap", "run-open-loop.mcap", "victim.png"):
        (tmp / name).write_bytes(b"precious " + name.encode())
    (tmp / "plain.txt").write_text("a regular file, not a folder\n", encoding="utf-8")
    (tmp / "link.png").symlink_to("victim.png")
    (tmp / "dangling.mcap").symlink_to("nowhere.mcap")
    (tmp / "cfg-link.png").symlink_to("cfg.toml")
    os.link(tmp / "cfg.toml", tmp / "cfg-hard.mcap")
    (tmp / "cfg.svg").write_text(CONFIG_TOML, encoding="utf-8")
    (tmp / "cfg.csv").write_text(CONFIG_TOML, encoding="utf-8")
    bench = tmp / "bench"
    bench.mkdir()
    (bench / "estimator_benchmark.json").write_text("{}\n", encoding="utf-8")
    (bench / "controller_benchmark.csv").write_text("x\n", encoding="utf-8")
    user = tmp / "mine"
    user.mkdir()
    (user / "summary.md").write_text("# my own notes\n", encoding="utf-8")
    old_tune = tmp / "old-tune"
    old_tune.mkdir()
    (old_tune / "trials.csv").write_text("trial,value\n0,1.0\n", encoding="utf-8")


SIM = ("sim", "--turns", "0.05")
FIG = ("figure", "torque-ellipses", "--samples", "16")
SYNTH = ("synth-run", "--turns", "0.05")
RUN = ("run", "--dry-run", "--dry-run-s", "0.05")
STUDY = ("study", "--config", "study.toml", "--no-progress")
TUNE = ("tune", "--config", "tune.toml", "--trials", "1")

# (id, argv, names the message must contain)
OUTPUT_CASES = [
    # an existing output, without --force
    ("figure-out-exists", (*FIG, "--out", "old.png"), ["--out", "old.png", "--force"]),
    ("figure-csv-exists", (*FIG, "--out", "n.png", "--csv", "old.csv"), ["--csv", "--force"]),
    ("sim-plot-exists", (*SIM, "--plot", "old.png"), ["--plot", "old.png", "--force"]),
    ("sim-log-exists", (*SIM, "--log", "old.mcap"), ["--log", "old.mcap", "--force"]),
    (
        "sim-all-log-exists",
        (*SIM, "--controller", "all", "--log", "run.mcap"),
        ["--log", "run-open-loop.mcap", "--force"],
    ),
    ("run-log-exists", (*RUN, "--log", "old.mcap"), ["--log", "old.mcap", "--force"]),
    ("synth-run-out-exists", (*SYNTH, "--out", "old.csv"), ["--out", "old.csv", "--force"]),
    (
        "bench-estimator-out-dir-exists",
        ("bench", "estimator", "--quick", "--out-dir", "bench"),
        ["--out-dir", "estimator_benchmark.json", "--force"],
    ),
    (
        "bench-controller-out-dir-exists",
        ("bench", "controller", "--ticks", "10", "--out-dir", "bench"),
        ["--out-dir", "controller_benchmark.csv", "--force"],
    ),
    # through a symbolic link: refused without --force (never written through)
    ("figure-out-symlink", (*FIG, "--out", "link.png"), ["--out", "link.png", "symbolic link"]),
    ("sim-log-dangling-symlink", (*SIM, "--log", "dangling.mcap"), ["--log", "dangling.mcap"]),
    # an output that is the --config file (a link to it, a hard link, the same name)
    (
        "sim-plot-is-config-symlink",
        (*SIM, "--config", "cfg.toml", "--plot", "cfg-link.png", "--force"),
        ["--plot", "same file as --config"],
    ),
    (
        "run-log-is-config-hardlink",
        (*RUN, "--config", "cfg.toml", "--log", "cfg-hard.mcap", "--force"),
        ["--log", "same file as --config"],
    ),
    (
        "figure-out-is-config",
        (*FIG, "--config", "cfg.svg", "--out", "cfg.svg", "--force"),
        ["--out", "same file as --config"],
    ),
    (
        "synth-run-out-is-config",
        (*SYNTH, "--config", "cfg.csv", "--out", "cfg.csv", "--force"),
        ["--out", "same file as --config"],
    ),
    # outputs under /proc: refused before anything runs
    ("sim-plot-proc", (*SIM, "--plot", "/proc/align.png"), ["--plot", "/proc"]),
    ("sim-log-proc", (*SIM, "--log", "/proc/align/run.mcap"), ["--log", "/proc"]),
    ("run-log-proc", (*RUN, "--log", "/proc/run.mcap"), ["--log", "/proc"]),
    ("figure-out-proc", (*FIG, "--out", "/proc/fig.png"), ["--out", "/proc"]),
    ("figure-csv-proc", (*FIG, "--out", "f.png", "--csv", "/proc/f.csv"), ["--csv", "/proc"]),
    ("synth-run-out-proc", (*SYNTH, "--out", "/proc/run.csv"), ["--out", "/proc"]),
    ("study-out-proc", (*STUDY, "--out", "/proc/study"), ["--out", "/proc"]),
    ("tune-out-proc", (*TUNE, "--out", "/proc/tune"), ["--out", "/proc"]),
    (
        "bench-estimator-out-dir-proc",
        ("bench", "estimator", "--quick", "--out-dir", "/proc/bench"),
        ["--out-dir", "/proc"],
    ),
    # a parent that is a regular file (a "read-only folder" for root, who may write anywhere)
    ("sim-plot-under-file", (*SIM, "--plot", "plain.txt/p.png"), ["--plot", "plain.txt"]),
    ("run-log-under-file", (*RUN, "--log", "plain.txt/r.mcap"), ["--log", "plain.txt"]),
    ("figure-out-under-file", (*FIG, "--out", "plain.txt/a/f.png"), ["--out", "plain.txt"]),
    ("synth-run-under-file", (*SYNTH, "--out", "plain.txt/r.csv"), ["--out", "plain.txt"]),
    ("study-out-under-file", (*STUDY, "--out", "plain.txt/s"), ["--out", "plain.txt"]),
    ("study-out-is-file", (*STUDY, "--out", "plain.txt"), ["--out", "plain.txt"]),
    (
        "bench-controller-out-dir-under-file",
        ("bench", "controller", "--ticks", "10", "--out-dir", "plain.txt/b"),
        ["--out-dir", "plain.txt"],
    ),
    # folders that are not a study's (or a tuning's)
    ("study-out-user-folder", (*STUDY, "--out", "mine"), ["--out", "mine", "summary.md"]),
    ("tune-out-old-folder", (*TUNE, "--out", "old-tune"), ["--out", "old-tune", "trials.csv"]),
    # sizes that cannot be meant, non-finite numbers, negative seeds
    ("figure-samples-1e9", (*FIG[:2], "--out", "f.png", "--samples", "1000000000"), ["--samples"]),
    ("figure-samples-float", (*FIG[:2], "--out", "f.png", "--samples", "1e9"), ["--samples"]),
    ("figure-n2-nan", (*FIG, "--out", "f.png", "--n2", "nan"), ["--n2"]),
    ("figure-n2-inf", (*FIG, "--out", "f.png", "--n2", "0.02", "inf"), ["--n2"]),
    ("figure-n1-nan", (*FIG, "--out", "f.png", "--n1", "nan"), ["--n1"]),
    ("figure-full-turn-n-inf", (*FIG, "--out", "f.png", "--full-turn-n", "inf", "0"), ["--full"]),
    ("synth-run-turns-1e9", ("synth-run", "--out", "r.csv", "--turns", "1e9"), ["--turns"]),
    ("synth-run-rate-1e9", (*SYNTH, "--out", "r.csv", "--rate-hz", "1e9"), ["--rate-hz"]),
    (
        "synth-run-samples",
        (*SYNTH[:1], "--out", "r.csv", "--turns", "5000", "--rate-hz", "10000"),
        ["--turns", "--rate-hz", "samples"],
    ),
    ("synth-run-turns-nan", ("synth-run", "--out", "r.csv", "--turns", "nan"), ["--turns"]),
    ("synth-run-seed-negative", (*SYNTH, "--out", "r.csv", "--seed", "-1"), ["--seed"]),
    ("sim-seed-negative", (*SIM, "--seed", "-1"), ["--seed"]),
    ("sim-turns-nan", ("sim", "--turns", "nan"), ["--turns"]),
    ("sim-direction-nan", (*SIM, "--misalignment-direction-deg", "nan"), ["--misalignment-dir"]),
    ("sim-offset-inf", (*SIM, "--offset-mm", "inf", "0", "0"), ["--offset-mm"]),
    ("sim-admittance-gain-nan", (*SIM, "--admittance-gain", "nan"), ["--admittance-gain"]),
    ("sim-yaw-inf", (*SIM, "--sensor-yaw-error-deg", "-inf"), ["--sensor-yaw-error-deg"]),
    ("study-workers-10000", (*STUDY, "--out", "s", "--workers", "10000"), ["--workers", "cpu"]),
    ("study-workers-negative", (*STUDY, "--out", "s", "--workers", "-1"), ["--workers"]),
    ("tune-workers-10000", (*TUNE, "--out", "t", "--workers", "10000"), ["--workers", "cpu"]),
    # Dask: a tls:// scheduler needs its certificate files
    ("study-tls-without-files", (*STUDY, "--scheduler", "tls://h:8786"), ["--tls-cert"]),
    (
        "study-tls-missing-file",
        (
            *STUDY,
            "--scheduler",
            "tls://h:8786",
            "--tls-ca-file",
            "ca.pem",
            "--tls-cert",
            "cfg.toml",
            "--tls-key",
            "cfg.toml",
        ),
        ["--tls-ca-file", "ca.pem"],
    ),
    ("tune-tls-without-files", (*TUNE, "--scheduler", "tls://h:8786"), ["--tls-key"]),
    (
        "study-tls-files-on-tcp",
        (*STUDY, "--scheduler", "tcp://h:8786", "--tls-cert", "cfg.toml"),
        ["--tls-cert", "tls://"],
    ),
    ("study-tls-files-alone", (*STUDY, "--tls-key", "cfg.toml"), ["--tls-key", "--scheduler"]),
    ("study-scheduler-udp", (*STUDY, "--scheduler", "udp://h:8786"), ["--scheduler"]),
]


@pytest.mark.parametrize(
    ("argv", "names"), [c[1:] for c in OUTPUT_CASES], ids=[c[0] for c in OUTPUT_CASES]
)
def test_hostile_outputs_are_refused_before_any_work(tmp_path, argv, names):
    _files(tmp_path)
    before = snapshot(tmp_path)
    result = run_cli(*argv, cwd=tmp_path, timeout=60)
    assert_clean_error(result, code=EXIT_USAGE, names=names, unchanged=before)
    # Refused before the work: no simulation output, no new folder of results.
    assert "closed-loop turn" not in result.stdout
    assert not list(tmp_path.glob("*/results.csv"))


# --------------------------------------------------------------------------- study folders


@pytest.fixture(scope="module")
def study_folder(tmp_path_factory) -> Path:
    """A finished one-point study (0.01 turn on the full stack), computed once."""
    from sim.study.runner import run_study
    from sim.study.spec import load_spec

    root = tmp_path_factory.mktemp("study")
    (root / "study.toml").write_text(STUDY_TOML, encoding="utf-8")
    run_study(load_spec(root / "study.toml"), root / "out", workers=0, progress=False)
    return root / "out"


def _garbage(out: Path) -> None:
    with (out / "results.csv").open("ab") as f:
        f.write(b"this is not a row\n")


def _non_utf8(out: Path) -> None:
    with (out / "results.csv").open("ab") as f:
        f.write(b"\xff\xfe" + b"," * 40 + b"\n")


def _bad_integer(out: Path) -> None:
    lines = (out / "results.csv").read_text(encoding="utf-8").splitlines(keepends=True)
    header = lines[0].rstrip("\n").split(",")
    cells = lines[1].rstrip("\n").split(",")
    cells[header.index("seed")] = "abc"
    (out / "results.csv").write_text(lines[0] + ",".join(cells) + "\n", encoding="utf-8")


def _foreign_results(out: Path) -> None:
    (out / "results.csv").write_text("name,score\nalice,3\n", encoding="utf-8")


def _results_is_a_folder(out: Path) -> None:
    (out / "results.csv").unlink()
    (out / "results.csv").mkdir()
    (out / "results.csv" / "keep.txt").write_text("mine\n", encoding="utf-8")


def _manifest_garbage(out: Path) -> None:
    (out / "study.json").write_bytes(b"\x89PNG\r\n\x1a\n not json")


def _manifest_foreign(out: Path) -> None:
    (out / "study.json").write_text('{"spec_hash": 12345}\n', encoding="utf-8")


def _manifest_is_a_folder(out: Path) -> None:
    (out / "study.json").unlink()
    (out / "study.json").mkdir()


CORRUPT = [
    ("garbage-line", _garbage, ["results.csv", "line 3"]),
    ("non-utf8-bytes", _non_utf8, ["results.csv", "line 3", "utf-8"]),
    ("bad-integer", _bad_integer, ["results.csv", "line 2", "seed"]),
    ("foreign-results", _foreign_results, ["results.csv", "columns"]),
    ("results-is-a-folder", _results_is_a_folder, ["results.csv", "not a regular file"]),
    ("manifest-garbage", _manifest_garbage, ["study.json"]),
    ("manifest-foreign", _manifest_foreign, ["study.json", "spec_hash"]),
    ("manifest-is-a-folder", _manifest_is_a_folder, ["study.json", "not a regular file"]),
]


@pytest.mark.parametrize("action", ["resume", "report"])
@pytest.mark.parametrize(("damage", "names"), [c[1:] for c in CORRUPT], ids=[c[0] for c in CORRUPT])
def test_a_corrupt_study_folder_is_a_clean_error_and_kept(
    tmp_path, study_folder, damage, names, action
):
    out = tmp_path / "out"
    shutil.copytree(study_folder, out)
    (tmp_path / "study.toml").write_text(STUDY_TOML, encoding="utf-8")
    damage(out)
    before = snapshot(tmp_path)
    if action == "resume":
        argv = ("study", "--config", "study.toml", "--out", "out", "--workers", "0")
    else:
        argv = ("study", "report", "out")
    result = run_cli(*argv, cwd=tmp_path, timeout=60)
    assert_clean_error(result, code=EXIT_USAGE, names=names, unchanged=before)


def test_a_last_row_without_its_newline_is_kept_on_resume(tmp_path, study_folder):
    out = tmp_path / "out"
    shutil.copytree(study_folder, out)
    (tmp_path / "study.toml").write_text(STUDY_TOML, encoding="utf-8")
    data = (out / "results.csv").read_bytes()
    (out / "results.csv").write_bytes(data.rstrip(b"\n"))
    result = run_cli("study", "--config", "study.toml", "--out", "out", cwd=tmp_path)
    assert result.returncode == EXIT_OK, result
    assert "0 computed, 1 already there" in result.stdout, result
    assert (out / "results.csv").read_bytes() == data  # the row kept, its newline restored


def test_tune_resumes_and_keeps_its_trials(tmp_path):
    pytest.importorskip("optuna")
    _files(tmp_path)
    argv = ("tune", "--config", "tune.toml", "--workers", "0", "--out", "t")
    first = run_cli(*argv, "--trials", "1", cwd=tmp_path)
    assert first.returncode == EXIT_OK, first
    kept = (tmp_path / "t" / "trials.csv").read_bytes()
    again = run_cli(*argv, "--trials", "2", cwd=tmp_path)
    assert again.returncode == EXIT_OK, again
    assert "1 trial(s) already done" in again.stderr
    now = (tmp_path / "t" / "trials.csv").read_bytes()
    assert now.startswith(kept)
    assert now.count(b"\n") == kept.count(b"\n") + 1
    # Another tuning into the same folder: refused, nothing touched.
    (tmp_path / "other.toml").write_text(TUNE_TOML.replace("3.0]", "6.0]"), encoding="utf-8")
    before = snapshot(tmp_path / "t")
    other = run_cli("tune", "--config", "other.toml", "--trials", "1", "--out", "t", cwd=tmp_path)
    assert_clean_error(other, code=EXIT_USAGE, names=["another tuning"], unchanged=before)


def test_force_replaces_a_symlink_itself_never_its_target(tmp_path):
    _files(tmp_path)
    result = run_cli(*FIG, "--out", "link.png", "--force", cwd=tmp_path)
    assert result.returncode == EXIT_OK, result
    assert (tmp_path / "victim.png").read_bytes() == b"precious victim.png"
    assert not (tmp_path / "link.png").is_symlink()
    assert (tmp_path / "link.png").read_bytes().startswith(b"\x89PNG")
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left behind


# --------------------------------------------------------------------------- units


def test_output_path_checks(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("a.png").write_bytes(b"x")
    with pytest.raises(UsageError, match=r"--out 'a\.png' exists"):
        output_path("a.png", "--out", {".png"}, force=False)
    assert output_path("a.png", "--out", {".png"}, force=True) == Path("a.png")
    with pytest.raises(UsageError, match="same file as --config"):
        output_path("a.png", "--out", {".png"}, force=True, inputs=[("--config", "a.png")])
    with pytest.raises(UsageError, match="must end in"):
        output_path("a.txt", "--out", {".png"}, force=True)
    assert output_path("sub/b.png", "--out", {".png"}, force=False) == Path("sub/b.png")
    assert Path("sub").is_dir()
    assert not list(Path("sub").iterdir())
    assert Path("a.png").read_bytes() == b"x"


def test_atomic_writes_keep_the_old_file_on_failure_and_leave_no_temporary(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("old\n", encoding="utf-8")

    def failing_writer() -> None:
        with atomic_path(target) as tmp:
            tmp.write_text("half", encoding="utf-8")
            raise RuntimeError("the writer failed")

    with pytest.raises(RuntimeError):
        failing_writer()
    assert target.read_text(encoding="utf-8") == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]
    write_atomic(target, "new\n")
    assert target.read_text(encoding="utf-8") == "new\n"
    # Without force an output that appeared meanwhile is not replaced; the new one is kept.
    fresh = tmp_path / "fresh.csv"

    def racing_writer() -> None:
        with atomic_path(fresh, force=False) as tmp:
            tmp.write_text("mine\n", encoding="utf-8")
            fresh.write_text("theirs\n", encoding="utf-8")  # another program, meanwhile

    with pytest.raises(UsageError, match="appeared"):
        racing_writer()
    assert fresh.read_text(encoding="utf-8") == "theirs\n"
    assert [p.read_text() for p in tmp_path.glob(".fresh.*")] == ["mine\n"]


def test_a_symlink_target_is_never_written(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n", encoding="utf-8")
    link = tmp_path / "link.txt"
    link.symlink_to(victim)
    write_atomic(link, "replaced\n")
    assert victim.read_text(encoding="utf-8") == "precious\n"
    assert not link.is_symlink()
    assert link.read_text(encoding="utf-8") == "replaced\n"


def test_workers_are_bounded_by_the_machine():
    cap = 4 * usable_cpus()
    assert check_workers(cap) == cap
    assert check_workers(0) == 0
    assert check_workers(None) is None
    with pytest.raises(UsageError, match="usable CPU"):
        check_workers(cap + 1)


def test_read_results_keeps_a_whole_unterminated_row_and_drops_a_torn_one(study_folder, tmp_path):
    from sim.study.output import read_results

    data = (study_folder / "results.csv").read_bytes()
    path = tmp_path / "results.csv"
    path.write_bytes(data.rstrip(b"\n"))
    assert len(read_results(path)) == 1
    path.write_bytes(data.rstrip(b"\n")[:-12])  # cut inside a number: a torn write
    assert read_results(path) == []


def test_dask_tls_security_and_its_checks(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    import distributed

    from sim.study import runner

    for name in ("ca.pem", "cert.pem", "key.pem"):
        (tmp_path / name).write_text("-----BEGIN CERTIFICATE-----\n", encoding="utf-8")
    files = [str(tmp_path / n) for n in ("ca.pem", "cert.pem", "key.pem")]
    security = runner.dask_security(*files)
    assert security.require_encryption
    assert (security.tls_ca_file, security.tls_client_cert, security.tls_client_key) == tuple(files)
    with pytest.raises(runner.StudyInputError, match="--tls-key"):
        runner.dask_security(files[0], files[1], None)
    with pytest.raises(runner.StudyInputError, match="--tls-cert"):
        runner.dask_security(files[0], str(tmp_path / "missing.pem"), files[2])
    seen = {}

    def fake_client(address, **kwargs):
        seen.update(kwargs, address=address)
        raise OSError("no network in this test")

    monkeypatch.setattr(distributed, "Client", fake_client)
    with pytest.raises(runner.StudyInputError, match="tls://"), runner._dask_executor("tls://h:1"):
        pass
    with (
        pytest.raises(runner.StudyInputError, match="not tls://"),
        runner._dask_executor("tcp://h:8786", security),
    ):
        pass
    with (
        pytest.raises(runner.StudyInputError, match="cannot reach"),
        runner._dask_executor("tls://h:8786", security),
    ):
        pass
    assert seen["security"] is security
    assert seen["address"] == "tls://h:8786"
