"""`align-ctrl sim`, the main job, as a user runs it (short turns to keep the suite fast)."""

import json

import pytest

from align_ctrl.cli import main
from align_ctrl.runlog import read_run_log

KEYS = (
    "misalignment_initial_deg",
    "misalignment_final_deg",
    "lateral_force_final_N",
    "torque_rms_first_half_turn_Nm",
    "torque_rms_last_half_turn_Nm",
    "peak_torque_Nm",
    "joint_limit_violations",
    "ticks",
    "wall_s",
)


def test_sim_json_plot_and_log(tmp_path, capsys):
    plot, log = tmp_path / "sim.png", tmp_path / "run.mcap"
    argv = ["sim", "--turns", "0.6", "--json", "--plot", str(plot), "--log", str(log)]
    assert main(argv) == 0
    metrics = json.loads(capsys.readouterr().out)
    for key in KEYS:
        assert key in metrics
    assert metrics["ticks"] == 6001
    assert metrics["misalignment_final_deg"] < metrics["misalignment_initial_deg"] / 3
    assert plot.read_bytes().startswith(b"\x89PNG")
    recorded = read_run_log(log)
    assert recorded.complete
    # Every control tick, then the smooth stop until the references are at rest.
    ticks = recorded["/tick"]
    statuses = [message["qp_status"] for _, message in ticks]
    assert statuses[:6001].count("stopping") == 0
    assert len(ticks) > 6001
    assert set(statuses[6001:]) == {"stopping"}
    assert max(abs(v) for v in ticks[-1][1]["dq_ref"]) < 1e-6  # ended at rest
    texts = [message["text"] for _, message in recorded["/event"]]
    assert texts == ["stopping: completed", "at rest; servoing stopped"]
    assert recorded.config["controller"] == "estimator"


def test_sim_side_by_side_baselines(capsys):
    assert main(["sim", "--turns", "0.3", "--controller", "all"]) == 0
    out = capsys.readouterr().out
    for name in ("estimator:", "admittance:", "open-loop:"):
        assert name in out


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


def _sim_json(capsys, *argv):
    assert main(["sim", "--turns", "0.3", "--json", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_world_of_the_file_is_the_world_simulated(tmp_path, capsys):
    """[world] reaches the simulated plant (a softer, smaller valve: the torque loop shrinks
    with K = 2 k r_G r_V), while the controller's belief stays what [contact] says."""
    world = tmp_path / "world.toml"
    world.write_text("[world.contact]\nk = 3000.0\nr_valve = 0.04\n", encoding="utf-8")
    default = _sim_json(capsys)
    changed = _sim_json(capsys, "--config", str(world))
    ratio = changed["peak_torque_Nm"] / default["peak_torque_Nm"]
    # 3000·0.04 / (1e4·0.043) = 0.28 on a rigid arm; the compliant arm tilts more under the
    # softer springs, so somewhat more.
    assert 0.28 < ratio < 0.4
    assert changed["misalignment_initial_deg"] != default["misalignment_initial_deg"]


def test_flags_set_keys_and_say_so(capsys):
    metrics = _sim_json(capsys, "--k-factor", "1.4", "--seed", "3")
    assert "--k-factor sets contact.k = 14000.0" in metrics["overrides"]
    assert "--seed sets world.seed = 3" in metrics["overrides"]
    same = _sim_json(capsys, "--set", "contact.k=14000.0", "--set", "world.seed=3")
    assert same["misalignment_final_deg"] == metrics["misalignment_final_deg"]
