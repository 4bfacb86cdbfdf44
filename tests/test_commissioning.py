"""Commissioning (issue 16, item 3): the probe identifies the sensor's frame and K, and ``run``
refuses a configuration that contradicts the record.

Every probe here is the real command (``align-ctrl commission``) on a simulated world; the truth
it is checked against is the world's configuration, which the probe never reads.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pinocchio as pin
import pytest

from align_ctrl.assembly import Devices, open_devices
from align_ctrl.cli import main
from align_ctrl.cli.commission import check_commissioning
from align_ctrl.commissioning import predicted_change
from align_ctrl.config import AlignConfig, ConfigError, load_config

# A run that is accepted only has to show it turns: the checks come before the first tick.
SHORT_TURN = "runner.turns=0.1"


def _rpy(values) -> np.ndarray:
    return np.array(pin.rpy.rpyToMatrix(*np.radians(values)))


def _angle_deg(R_a, R_b) -> float:
    return math.degrees(float(np.linalg.norm(pin.log3(R_a.T @ R_b))))


def _commission(tmp_path, name, *sets, expect=None, phase="all"):
    out = tmp_path / f"{name}.json"
    argv = ["commission", "--out", str(out), "--phase", phase]
    for item in sets:
        argv += ["--set", item]
    code = main(argv)
    if expect is not None:
        assert code == expect
    return code, json.loads(out.read_text())


@pytest.fixture(scope="module")
def R_valve_nominal():
    devices = open_devices(AlignConfig())
    try:
        return devices.R_base_sensor_nominal.copy()
    finally:
        devices.close()


def test_the_linearised_springs_match_the_contact_model_by_finite_differences():
    """predicted_change against the paper's model (ValveContact.wrench_at) moved by a small
    shift and a small tilt through the grasp centre, at alignment: the formulas' signs and
    the projection (no torque for a tilt about the finger line) are the model's."""
    from align_ctrl.model import ValveContact

    contact = ValveContact(k=1.0e4, r_gripper=0.045, r_valve=0.043, offset=(0.0, 0.0, 0.0))
    assert pytest.approx(2 * contact.k * contact.r_gripper * contact.r_valve) == contact.K
    d, z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    cv_p, cv_m = contact.valve_contacts(0.0)
    cg_p, cg_m = contact.gripper_contacts(0.0, 0.0, 0.0)

    def wrench(cg_p, cg_m):
        fp, fm = contact.k * (cv_p - cg_p), contact.k * (cv_m - cg_m)
        return np.concatenate([fp + fm, np.cross(cv_p, fp) + np.cross(cv_m, fm)])

    rest = wrench(cg_p, cg_m)
    delta = np.array([1e-6, -2e-6, 3e-6])
    shifted = wrench(cg_p + delta, cg_m + delta) - rest
    np.testing.assert_allclose(shifted, predicted_change("shift", delta, contact, d, z), atol=1e-9)
    for phi in (np.array([0.0, 1e-6, 0.0]), np.array([1e-6, 0.0, 0.0])):
        R = pin.exp3(phi)
        tilted = wrench(R @ cg_p, R @ cg_m) - rest
        np.testing.assert_allclose(tilted, predicted_change("tilt", phi, contact, d, z), atol=1e-9)
    # The sign matters: a tilt about y gives −K φ about y (a flipped sign would pass nothing).
    assert predicted_change("tilt", np.array([0, 1e-3, 0]), contact, d, z)[4] < 0


@pytest.mark.parametrize("mount_deg", [(0.0, 0.0, 10.0), (0.0, 0.0, 90.0), (10.0, 0.0, 0.0)])
def test_a_rotated_valve_sensor_is_identified_and_run_refuses_until_it_is_set(
    tmp_path, capsys, mount_deg, R_valve_nominal
):
    world = f"world.sensor.mount_rpy_deg={list(mount_deg)}"
    _, record = _commission(tmp_path, "rotated", world, expect=1)
    assert record["free"] is None  # the valve sensor carries no tool
    grasp = record["grasp"]
    truth = R_valve_nominal @ _rpy(mount_deg)
    found = _rpy(grasp["mount_rpy_deg"])
    assert not grasp["mirrored"]
    assert _angle_deg(found, truth) < 0.5  # the default probe, 5° misalignment: ~0.3°
    assert grasp["frame_angle_deg"] == pytest.approx(_angle_deg(truth, R_valve_nominal), abs=0.5)
    assert "hardware.sensor_rpy_deg" in record["findings"][0]
    capsys.readouterr()
    file = f"commissioning.file={json.dumps(str(tmp_path / 'rotated.json'))}"
    assert main(["run", "--lockstep", "--set", world, "--set", file]) == 2
    err = capsys.readouterr().err
    assert "contradicts the last commissioning" in err
    assert "Fix: hardware.sensor_rpy_deg = [" in err


def test_an_upside_down_sensor_is_refused_with_the_fixes_for_that_case(tmp_path, capsys):
    """The world's sensor is mounted tool side down, the configuration says the normal way:
    its samples have the opposite sign of the configured convention, a mirror no rpy can
    express. The finding names the two keys that could be wrong, each with the other value."""
    code, record = _commission(tmp_path, "flipped", "world.sensor.flipped=true")
    assert code == 1
    assert record["grasp"]["mirrored"] is True
    assert record["grasp"]["mount_rpy_deg"] is None  # no rotation is proposed for a mirror
    finding = record["findings"][0]
    assert "opposite sign of the convention configured" in finding
    assert "hardware.sensor_tool_side = 'ground'" in finding
    assert "hardware.sensor_reports = 'exerted_by_tool_side'" in finding
    assert record["grasp"]["convention"] == {
        "reports": "applied_to_tool_side",
        "tool_side": "valve",
    }
    assert "DISAGREES" in capsys.readouterr().out
    file = f"commissioning.file={json.dumps(str(tmp_path / 'flipped.json'))}"
    # Even with every rpy the user might try, run refuses a mirrored record.
    for rpy in ("[0, 0, 0]", "[180, 0, 0]"):
        argv = ["run", "--lockstep", "--set", "world.sensor.flipped=true", "--set", file]
        assert main([*argv, "--set", f"hardware.sensor_rpy_deg={rpy}"]) == 2
        assert "opposite sign" in capsys.readouterr().err


def test_an_upside_down_sensor_configured_as_such_is_accepted(tmp_path, R_valve_nominal):
    """The same upturned sensor, with the configuration saying so (its tool side toward the
    ground, its frame the upturned one): a rotation, within 0.5° of the truth; exit 0."""
    upturned = R_valve_nominal @ np.diag([1.0, -1.0, -1.0])
    rpy = [math.degrees(v) for v in pin.rpy.matrixToRpy(upturned)]
    sets = (
        "world.sensor.flipped=true",
        "hardware.sensor_tool_side=ground",
        f"hardware.sensor_rpy_deg={json.dumps(rpy)}",
    )
    _, record = _commission(tmp_path, "upturned", *sets, expect=0)
    assert not record["grasp"]["mirrored"]
    assert record["grasp"]["frame_angle_deg"] < 0.5
    assert _angle_deg(_rpy(record["grasp"]["mount_rpy_deg"]), upturned) < 0.5


def test_a_sensor_reporting_the_reaction_needs_its_convention_set(tmp_path, capsys):
    """A sensor that reports the wrench its tool side exerts (not ATI's convention) reads as
    a mirror under the default belief; with ``hardware.sensor_reports`` set it commissions,
    and ``run`` then refuses a configuration that changed the convention since."""
    world = "world.sensor.reports=exerted_by_tool_side"
    code, record = _commission(tmp_path, "reaction", world)
    assert code == 1
    assert record["grasp"]["mirrored"]
    belief = "hardware.sensor_reports=exerted_by_tool_side"
    _, record = _commission(tmp_path, "reaction2", world, belief, expect=0)
    assert not record["grasp"]["mirrored"]
    capsys.readouterr()
    file = f"commissioning.file={json.dumps(str(tmp_path / 'reaction2.json'))}"
    assert main(["run", "--lockstep", "--set", world, "--set", file]) == 2
    err = capsys.readouterr().err
    assert "hardware.sensor_reports = 'applied_to_tool_side'" in err
    assert "Fix: hardware.sensor_reports = 'exerted_by_tool_side'" in err


def test_the_worlds_sensors_report_as_ati_documents_by_default():
    """ATI: the load applied to the tool side. Under the valve (tool side up) that is the
    load the gripper puts on the valve, the springs' force on the gripper negated; at the
    wrist (tool side toward the gripper) the load the gripper puts on the sensor, the
    bracelet's force on the gripper negated."""
    from sim.world import build_world

    config = AlignConfig()
    world = build_world(config)
    world.step()
    truth = world.truth()
    sample = world.plant.wrench_sample().wrench_sensor
    R_sensor_valve = world.plant.sensor_model.R_valve_sensor.T
    expected = -(R_sensor_valve @ truth.force_valve_N)
    assert np.linalg.norm(truth.force_valve_N) > 1.0  # the grasp offset pulls: a real test
    np.testing.assert_allclose(sample[:3], expected, atol=0.2)  # noise and counts


def test_the_mujoco_wrist_sensor_reports_as_ati_documents_by_default():
    """At the wrist (tool side toward the gripper) ATI's convention is the load the gripper
    puts on the sensor: the bracelet's wrench on the gripper negated (its weight at least)."""
    from sim.world import build_world

    world = build_world(AlignConfig().overlay({"world.engine": "mujoco"}))
    plant = world.plant
    plant.start_wrist_sensor()
    world.step()
    force_on_gripper, _ = plant.wrist_wrench()
    R_sensor_ee = np.asarray(plant.wrist_sensor_model.R_valve_sensor).T
    assert np.linalg.norm(force_on_gripper) > 5.0  # the 2F-85's weight: a real test
    sample = plant.wrist_sample().wrench_sensor
    np.testing.assert_allclose(sample[:3], -(R_sensor_ee @ force_on_gripper), atol=0.2)


def test_run_checks_the_sensing_before_the_turn_and_refuses_a_remounted_sensor(tmp_path, capsys):
    """Commissioned as mounted; then the sensor is turned 90° about z (the configuration and
    the record still agree): run's pre-flight probe finds the frame moved, names it and the
    fix, and exits 1 before the turn, its JSON summary saying so. Unmoved, the same run turns
    (exit 0)."""
    _commission(tmp_path, "asis", expect=0)
    file = f"commissioning.file={json.dumps(str(tmp_path / 'asis.json'))}"
    capsys.readouterr()
    remounted = "world.sensor.mount_rpy_deg=[0, 0, 90]"
    assert main(["run", "--lockstep", "--json", "--set", remounted, "--set", file]) == 1
    out, err = capsys.readouterr()
    summary = json.loads(out)
    assert summary["stopped"]
    assert summary["stopped_in"] == "pre-flight"
    assert summary["turn_completed"] is False
    assert summary["end_of_turn"] is None
    assert summary["stop_reason"] in err
    assert "pre-flight probe found the sensing changed" in err
    moved = re.search(r"the sensor frame moved (\d+\.\d+)°", err)
    assert moved is not None
    assert float(moved.group(1)) == pytest.approx(90.0, abs=1.0)
    assert "K = " not in err  # only what changed is named
    assert "commission again" in err
    # Unmoved, it passes the pre-flight and turns (a tenth of a turn shows it as well as one).
    assert main(["run", "--lockstep", "--json", "--set", file, "--set", SHORT_TURN]) == 0


def test_k_is_identified_within_5_percent_and_run_takes_the_fixed_value(tmp_path, capsys):
    """The world's springs are 25 % stiffer than believed: the probe measures K (and k) within
    5 % of the world's, run refuses the belief, and accepts the value the finding gives."""
    world = "world.contact.k=12500"
    code, record = _commission(tmp_path, "stiff", world)
    assert code == 1
    c = AlignConfig().world.contact
    K_true = 2 * 12500 * c.r_gripper * c.r_valve
    assert record["grasp"]["K_Nm_per_rad"] == pytest.approx(K_true, rel=0.05)
    assert record["grasp"]["k_N_per_m"] == pytest.approx(12500, rel=0.05)
    assert "contact.k" in record["findings"][0]
    capsys.readouterr()
    file = f"commissioning.file={json.dumps(str(tmp_path / 'stiff.json'))}"
    assert main(["run", "--lockstep", "--set", world, "--set", file]) == 2
    err = capsys.readouterr().err
    fix = err.split("Fix: contact.k = ")[1].split(",")[0]
    assert float(fix) == pytest.approx(12500, rel=0.05)
    argv = [
        "run",
        "--lockstep",
        "--json",
        "--set",
        world,
        "--set",
        file,
        "--set",
        f"contact.k={fix}",
        "--set",
        SHORT_TURN,
    ]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert not summary["stopped"]


def test_the_wrist_tool_load_and_frame_are_identified_on_the_mujoco_world(tmp_path, capsys):
    """Free phase: the world's gripper (1.0 kg at (3, -2, 60) mm, not the configured 0.925 kg
    at (0, 0, 55) mm) is identified; the grasp phase then finds the wrist sensor turned by
    10°; run refuses the configuration, and runs once both are set."""
    world = (
        'world.engine="mujoco"',
        'sensing.source="wrist"',
        "world.mujoco.gripper_mass_kg=1.0",
        "world.mujoco.gripper_com_m=[0.003, -0.002, 0.060]",
        "world.wrist_sensor.mount_rpy_deg=[0, 0, 10]",
    )
    code, record = _commission(tmp_path, "wrist", *world)
    assert code == 1
    free, grasp = record["free"], record["grasp"]
    assert free["tool_mass_kg"] == pytest.approx(1.0, abs=0.01)
    np.testing.assert_allclose(free["tool_com_m"], [0.003, -0.002, 0.060], atol=1e-3)
    assert _angle_deg(_rpy(grasp["mount_rpy_deg"]), _rpy((0, 0, 10))) < 0.5
    assert grasp["K_Nm_per_rad"] / grasp["believed"]["K_Nm_per_rad"] == pytest.approx(1, abs=0.05)
    findings = " ".join(record["findings"])
    for key in ("sensing.tool_mass_kg", "sensing.tool_com_m", "sensing.wrist_sensor_rpy_deg"):
        assert key in findings
    capsys.readouterr()
    sets = [*world, f"commissioning.file={json.dumps(str(tmp_path / 'wrist.json'))}"]
    argv = ["run", "--lockstep", *[x for item in sets for x in ("--set", item)]]
    assert main(argv) == 2
    err = capsys.readouterr().err
    fixes = [
        f"sensing.tool_mass_kg={free['tool_mass_kg']}",
        f"sensing.tool_com_m={free['tool_com_m']}",
        f"sensing.wrist_sensor_rpy_deg={grasp['mount_rpy_deg']}",
    ]
    assert all(f"Fix: {f.split('=')[0]} =" in err for f in fixes)
    argv += [x for item in fixes for x in ("--set", item)]
    # 0.6 turn: past the convergence (within 5 s, docs/sensing.md).
    assert main([*argv, "--json", "--set", "runner.turns=0.6"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert not summary["stopped"]
    assert summary["end_of_turn"]["truth"]["misalignment_deg"] < 0.01


def test_the_joint_offsets_and_k_are_identified_from_the_joint_torques(tmp_path):
    """Free phase: the seven offsets of [world.joint_torque] (drifting from t = 0) are found
    within 0.03 N·m; with them removed, the grasp phase's K is within 5 %."""
    world = AlignConfig().world.joint_torque
    code, record = _commission(
        tmp_path, "joints", 'world.engine="mujoco"', 'sensing.source="joints"'
    )
    assert code == 1  # the configuration believes no offsets
    free = record["free"]
    # The free probe takes 5 poses × 3.3 s: the drift has moved each offset by ≤ 0.03 N·m.
    drift = np.asarray(world.drift_Nm_per_s) * 9.0
    np.testing.assert_allclose(
        free["joint_offsets_Nm"], np.asarray(world.offset_Nm) + drift, atol=0.03
    )
    assert "sensing.joint_torque_offsets_Nm" in record["findings"][0]
    grasp = record["grasp"]
    assert grasp["K_Nm_per_rad"] / grasp["believed"]["K_Nm_per_rad"] == pytest.approx(1, abs=0.05)
    assert grasp["mount_rpy_deg"] is None
    assert grasp["frame_angle_deg"] < 3.0


def test_a_real_arm_without_a_record_is_refused():
    config = load_config(
        None,
        {
            "hardware.arm": "kortex",
            "hardware.sensor": "netft-udp",
            "hardware.sensor_rpy_deg": [0.0, 0.0, 0.0],
            "hardware.arm_options": {"ip": "192.0.2.1"},
            "hardware.sensor_options": {"host": "192.0.2.1"},
        },
    )
    devices = Devices(arm=None, sensor=None, R_base_sensor_nominal=None)
    with pytest.raises(ConfigError, match=r"commissioning\.file is not set"):
        check_commissioning(config, devices)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "does not exist"),
        ("{not json", "is not JSON"),
        ('{"schema": "other"}', "is not a commissioning record"),
        ('{"schema": "align-ctrl/commissioning/2", "source": "valve"}', "'grasp' is missing"),
        (
            '{"schema": "align-ctrl/commissioning/2", "source": "valve", "grasp": {"mirrored":'
            ' false, "K_Nm_per_rad": -1}}',
            "'grasp.K_Nm_per_rad' is missing",
        ),
    ],
)
def test_a_bad_record_is_a_clean_error_naming_the_file_and_the_fix(
    tmp_path, capsys, content, message
):
    path = tmp_path / "record.json"
    if content is not None:
        path.write_text(content)
    argv = ["run", "--lockstep", "--set", f"commissioning.file={json.dumps(str(path))}"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Fix: align-ctrl commission" in err
    assert "Traceback" not in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["commission"], "--out: give the record's file"),
        (["commission", "--out", "record.txt"], "--out"),
        (["commission", "--out", "r.json", "--phase", "free"], "the valve sensor carries no tool"),
        (
            ["commission", "--out", "r.json", "--set", 'sensing.source="wrist"'],
            "the paper world has no such sensor",
        ),
        (["commission", "--out", "r.json", "--set", "commissioning.shift_m=0.01"], "shift_m"),
        (
            ["commission", "--out", "r.json", "--set", "commissioning.stiffness_tolerance=0.9"],
            "stiffness_tolerance",
        ),
    ],
)
def test_bad_commission_arguments_are_clean_errors(tmp_path, monkeypatch, capsys, argv, message):
    """Named, exit 2, no traceback, nothing written (a tolerance beyond its bound would switch
    the check off: refused)."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err
    assert not list(tmp_path.iterdir())


def test_an_existing_record_is_not_replaced_without_force(tmp_path, capsys):
    out = tmp_path / "r.json"
    out.write_text("keep")
    assert main(["commission", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert out.read_text() == "keep"
