"""`align-ctrl sim`, the main job, as a user runs it (short turns to keep the suite fast, one
full turn for the documented results); every supervisor stop is reported, with exit code 3."""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from align_ctrl.cli import main
from align_ctrl.cli.common import EXIT_STOPPED
from align_ctrl.runlog import read_run_log

KEYS = (
    "misalignment_initial_deg",
    "end_of_turn",
    "at_rest",
    "timing",
    "torque_rms_first_half_turn_Nm",
    "torque_rms_last_half_turn_Nm",
    "peak_torque_Nm",
    "joint_limit_violations",
    "ticks",
    "wall_s",
    "stopped",
    "stop_reason",
    "stop_time_s",
    "turn_completed",
    "turns_planned",
    "turns_completed",
    "supervisor_stops",
)
ALARM_TICK = 1000  # the injected estimator alarm is raised from this control tick on (1 s)
# The default world's |τ| at the grasp is 2.49 N·m: the supervisor stops at the first tick.
STOP_AT_0 = ["--set", "supervisor.max_torque_Nm=0.5"]


def inject_estimator_alarm(monkeypatch, from_tick: int = ALARM_TICK) -> None:
    """Every estimator raises its alarm from its ``from_tick``-th estimate on (the loop reads
    one per control tick): a stand-in for a slip or a sensor fault that does not depend on
    the estimator's thresholds. Only the estimate the loop reads changes."""
    from align_ctrl.estimator import TangencyEstimator

    latest, calls = TangencyEstimator.latest, {}

    def alarmed(self):
        estimate = latest(self)
        calls[id(self)] = calls.get(id(self), 0) + 1
        if calls[id(self)] <= from_tick:
            return estimate
        return replace(estimate, alarm=True, alarm_reason="injected model mismatch")

    monkeypatch.setattr(TangencyEstimator, "latest", alarmed)


def _completed(metrics, turns):
    assert metrics["stopped"] is False
    assert metrics["stop_reason"] is None
    assert metrics["stop_time_s"] is None
    assert metrics["turn_completed"] is True
    assert metrics["supervisor_stops"] == 0
    assert metrics["turns_planned"] == turns
    # The valve lags the gripper's turn by the grasp's compliance (0.02-0.035 turn).
    assert turns - 0.04 < metrics["turns_completed"] <= turns


def test_the_documented_turn(capsys):
    """One default turn gives what README.md prints (3.693° → 0.0004°, lateral force 0.001 N,
    converged (0.1°) at 1.98 s, last half turn 0.0001 N·m), each within 2× (the run is
    deterministic). The torque admittance (0.0695°, 0.017 N, 9.21 s, 0.11 N·m in the README)
    fails every one of these limits."""
    assert main(["sim", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    _completed(m, 1.0)
    assert 10_001 < m["ticks"] < 10_001 + 600  # ends on the gripper's turn: + Ruckig's ramp-up
    assert m["misalignment_initial_deg"] == pytest.approx(3.693, abs=0.005)
    assert m["end_of_turn"]["truth"]["misalignment_deg"] < 0.0008
    assert m["end_of_turn"]["truth"]["lateral_force_N"] < 0.002
    assert m["convergence_time_s"] < 2.5  # None (never converged) fails too
    assert m["torque_rms_first_half_turn_Nm"] < 1.1  # open loop: 1.475
    assert m["torque_rms_last_half_turn_Nm"] < 0.0002
    assert m["joint_limit_violations"] == 0
    assert m["qp_failures"] == 0
    assert m["events"] == []


def test_sim_json_plot_and_log(tmp_path, capsys):
    plot, log = tmp_path / "sim.png", tmp_path / "run.mcap"
    argv = ["sim", "--turns", "0.6", "--json", "--plot", str(plot), "--log", str(log)]
    assert main(argv) == 0
    metrics = json.loads(capsys.readouterr().out)
    for key in KEYS:
        assert key in metrics
    # The run ends when the gripper has turned 0.6 turn (not at a clock): 6000 ticks at the
    # turn rate plus Ruckig's ramp-up (~0.2 s).
    ticks_turn = metrics["ticks"]
    assert 6001 < ticks_turn < 6001 + 600
    _completed(metrics, 0.6)
    # Converged at 3.43 s as in the full turn; at 0.6 turn 0.0084°, 0.031 N (admittance: 0.21°).
    assert metrics["misalignment_initial_deg"] == pytest.approx(3.693, abs=0.005)
    assert metrics["end_of_turn"]["truth"]["misalignment_deg"] < 0.02
    assert metrics["end_of_turn"]["truth"]["lateral_force_N"] < 0.06
    assert metrics["convergence_time_s"] < 3.9
    assert plot.read_bytes().startswith(b"\x89PNG")
    recorded = read_run_log(log)
    assert recorded.complete
    # Every control tick, then the smooth stop until the references are at rest.
    ticks = recorded["/tick"]
    statuses = [message["qp_status"] for _, message in ticks]
    assert statuses[:ticks_turn].count("stopping") == 0
    assert len(ticks) > ticks_turn
    assert set(statuses[ticks_turn:]) == {"stopping"}
    assert max(abs(v) for v in ticks[-1][1]["dq_ref"]) < 1e-6  # ended at rest
    texts = [message["text"] for _, message in recorded["/event"]]
    assert texts == ["stopping: completed", "at rest; servoing stopped"]
    assert recorded.config["controller"] == "estimator"


def test_sim_side_by_side_baselines(capsys):
    assert main(["sim", "--turns", "0.3", "--controller", "all"]) == 0
    out = capsys.readouterr().out
    for name in ("estimator:", "admittance:", "adaptive:", "open-loop:"):
        assert name in out
    assert "stopped" not in out


def test_baselines_are_not_stopped_by_the_estimator_alarm(monkeypatch, capsys):
    """The estimator runs alongside every controller, but only the one that acts on its
    estimate is stopped by its alarm; the baselines note it and finish their turn."""
    inject_estimator_alarm(monkeypatch)
    assert main(["sim", "--turns", "0.3", "--controller", "all", "--json"]) == EXIT_STOPPED
    captured = capsys.readouterr()
    runs = json.loads(captured.out)
    assert set(runs) == {"estimator", "admittance", "adaptive", "open-loop"}
    for name in ("admittance", "adaptive", "open-loop"):
        m = runs[name]
        _completed(m, 0.3)
        assert 3001 < m["ticks"] < 3001 + 600  # the turn's ticks and Ruckig's ramp-up
        notes = [e for e in m["events"] if "estimator alarm, not a stop" in e]
        assert len(notes) == 1, m["events"]
        assert notes[0].startswith("t = 1.000 s: estimator alarm, not a stop (the controller")
        assert notes[0].endswith("does not use the estimate): injected model mismatch")
        assert not any("supervisor stop" in e for e in m["events"])
    m = runs["estimator"]
    assert m["stopped"] is True
    assert m["turn_completed"] is False
    assert m["stop_reason"] == "estimator alarm: injected model mismatch"
    assert m["supervisor_stops"] == 1
    assert m["stop_time_s"] == pytest.approx(1.0)
    assert m["ticks"] == ALARM_TICK + 1  # the one that raised it is recorded
    assert m["duration_s"] == pytest.approx(m["stop_time_s"])
    assert 0.07 < m["turns_completed"] < 0.1
    assert m["turns_completed"] == m["turns"]
    assert m["events"][-1].endswith(f"supervisor stop: {m['stop_reason']}")
    assert "the supervisor stopped the estimator run at t = " in captured.err
    assert "admittance run" not in captured.err
    assert "open-loop run" not in captured.err


def test_a_stop_mid_turn_is_said_in_the_text_summary(monkeypatch, capsys):
    inject_estimator_alarm(monkeypatch)
    assert main(["sim", "--turns", "0.3"]) == EXIT_STOPPED
    out = capsys.readouterr().out
    lines = [line.strip() for line in out.splitlines()]
    stop = [line for line in lines if line.startswith("stopped at t = ")]
    assert len(stop) == 1, out
    assert stop[0].startswith("stopped at t = 1.000 s after 0.0")
    assert stop[0].endswith(
        " turn (of 0.3): estimator alarm: injected model mismatch; the end-of-turn figures are"
        " those at the stop, not after the full turn"
    )


def test_a_stop_at_the_first_tick_writes_json_plot_and_log(tmp_path, capsys):
    """A run the supervisor stops before its first control tick still has its figures (those
    of the tick it stopped at), its plot and its log, and says so; exit code 3."""
    plot, log = tmp_path / "stop.png", tmp_path / "stop.mcap"
    argv = ["sim", "--json", "--plot", str(plot), "--log", str(log), *STOP_AT_0]
    assert main(argv) == EXIT_STOPPED
    captured = capsys.readouterr()
    m = json.loads(captured.out)
    assert m["stopped"] is True
    assert m["turn_completed"] is False
    assert m["stop_reason"].startswith(
        "refused before servoing: torque 2.49 N·m above the limit 0.5 N·m at the first sample"
    )
    assert m["stop_time_s"] == 0.0
    assert m["supervisor_stops"] == 1
    assert m["ticks"] == 1
    assert m["turns_completed"] == 0.0
    assert m["turns_planned"] == 1.0
    assert m["misalignment_initial_deg"] == pytest.approx(3.693, abs=0.005)
    assert m["end_of_turn"]["truth"]["misalignment_deg"] == m["misalignment_initial_deg"]
    assert m["qp_failures"] == 0
    assert m["events"] == [f"t = 0.000 s: supervisor stop: {m['stop_reason']}"]
    assert "the supervisor stopped the estimator run at t = 0.000 s: refused before" in captured.err
    assert plot.read_bytes().startswith(b"\x89PNG")
    recorded = read_run_log(log)
    assert recorded.complete
    texts = [message["text"] for _, message in recorded["/event"]]
    assert texts[0] == f"stopping: {m['stop_reason']}"


def test_a_stop_at_the_first_tick_is_not_a_traceback(tmp_path):
    """As a user runs it: the reason on stdout, no traceback, exit code 3."""
    plot = tmp_path / "stop.png"
    argv = [sys.executable, "-m", "align_ctrl.cli", "sim", "--plot", str(plot), *STOP_AT_0]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == EXIT_STOPPED == 3, done.stderr
    assert "Traceback" not in done.stderr
    assert (
        "stopped at t = 0.000 s after 0.00 turn (of 1): refused before servoing: torque 2.49"
        " N·m above the limit 0.5 N·m at the first sample"
    ) in done.stdout
    assert "the end-of-turn figures are those at the stop, not after the full turn" in done.stdout
    assert plot.read_bytes().startswith(b"\x89PNG")


def test_the_exit_codes_are_documented(capsys):
    with pytest.raises(SystemExit):
        main(["sim", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "3 the safety supervisor stopped a run before its turn completed" in help_text
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    for code in ("| 0 |", "| 1 |", "| 2 |", "| 3 |", "| 4 |"):
        assert code in readme


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["sim", "--turns", "0"], "--turns 0.0"),
        (["sim", "--misalignment-deg", "40"], "--misalignment-deg 40.0"),
        (["sim", "--log", "x.txt"], "--log 'x.txt'"),
        (["sim", "--k-factor", "-1"], "--k-factor -1.0"),
    ],
)
def test_sim_rejects_bad_arguments_by_name(tmp_path, monkeypatch, capsys, argv, needle):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def _sim_json(capsys, *argv, turns="0.3"):
    assert main(["sim", "--turns", turns, "--json", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_world_of_the_file_is_the_world_simulated(tmp_path, capsys):
    """[world] reaches the simulated plant (a softer, smaller valve: the torque loop shrinks
    with K = 2 k r_G r_V), while the controller's belief stays what [contact] says."""
    world = tmp_path / "world.toml"
    # (k 30 % below the belief: inside the envelope the controller is specified for, ±40 %)
    world.write_text("[world.contact]\nk = 7000.0\nr_valve = 0.04\n", encoding="utf-8")
    default = _sim_json(capsys)
    changed = _sim_json(capsys, "--config", str(world))
    ratio = changed["peak_torque_Nm"] / default["peak_torque_Nm"]
    # 7000·0.04 / (1e4·0.043) = 0.651 on a rigid arm; the compliant arm tilts less under the
    # softer springs, so the loop shrinks somewhat less (0.69 measured).
    assert 0.651 < ratio < 0.75
    assert not changed["stopped"]
    assert changed["misalignment_initial_deg"] != default["misalignment_initial_deg"]


def test_flags_set_keys_and_say_so(capsys):
    # A tenth of a turn: the claim is that the two spellings give the same run, not its end.
    metrics = _sim_json(capsys, "--k-factor", "1.4", "--seed", "3", turns="0.1")
    assert "--k-factor sets contact.k = 14000.0" in metrics["overrides"]
    assert "--seed sets world.seed = 3" in metrics["overrides"]
    same = _sim_json(capsys, "--set", "contact.k=14000.0", "--set", "world.seed=3", turns="0.1")
    assert same["end_of_turn"] == metrics["end_of_turn"]
