"""Hostile configuration files and values: each one a clean error.

Every CLI case runs ``align-ctrl`` in process through the shared harness (tests/hostile_cli.py)
and checks exit 2 (EXIT_USAGE), no traceback, a message naming the key, flag or file, and that
no file that was there before changed; none simulates more than 0.01 turn. A few cases run the
real entry point in a fresh interpreter (the installed program exits 2 without a traceback).
Unit tests of the bounds, the strict types, the bounded reader and ``physical_bounds`` follow.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import pytest
from hostile_cli import assert_clean_error, run_cli, snapshot

from align_ctrl import registry
from align_ctrl.cli.common import EXIT_USAGE
from align_ctrl.config import (
    MAX_FILE_BYTES,
    AlignConfig,
    ConfigError,
    bound_problem,
    load_config,
    parse_override,
    physical_bounds,
    read_toml,
)

REPO = Path(__file__).resolve().parents[1]
REAL = (
    '[hardware]\narm = "kortex"\narm_options = {ip = "192.0.2.1"}\nsensor = "netft-udp"\n'
    'sensor_options = {host = "192.0.2.1"}\nsensor_rpy_deg = [0.0, 0.0, 0.0]\n'
)
REAL_ARM = {
    "hardware.arm": "kortex",
    "hardware.arm_options": {"ip": "192.0.2.1"},
    "hardware.sensor": "netft-udp",
    "hardware.sensor_options": {"host": "192.0.2.1"},
    "hardware.sensor_rpy_deg": [0.0, 0.0, 0.0],
}
NOT_A_CPU = max(os.sched_getaffinity(0)) + 1000


def _nested_arrays(depth: int) -> str:
    return "[contact]\noffset = " + "[" * depth + "]" * depth + "\n"


# (file contents, what stderr must name): `align-ctrl config check FILE`.
FILES = [
    # -- values that would switch a safety check off (item 5)
    pytest.param(
        "[supervisor]\nsensor_timeout_s = 1e9\n", ["supervisor.sensor_timeout_s"], id="timeout-1e9"
    ),
    pytest.param(
        "[supervisor]\nstartup_grace_s = 1e9\n", ["supervisor.startup_grace_s"], id="grace-1e9"
    ),
    pytest.param(
        "[supervisor]\nmax_force_N = 1e308\n", ["supervisor.max_force_N"], id="force-1e308"
    ),
    pytest.param(
        "[supervisor]\nmax_total_tilt_deg = 1e6\n",
        ["supervisor.max_total_tilt_deg"],
        id="supervisor-tilt-1e6",
    ),
    pytest.param(
        "[supervisor]\nmax_torque_Nm = 1e9\n", ["supervisor.max_torque_Nm"], id="torque-1e9"
    ),
    pytest.param(
        "[supervisor]\nmax_total_shift_m = 5.0\n",
        ["supervisor.max_total_shift_m"],
        id="supervisor-shift-5m",
    ),
    pytest.param(
        "[supervisor]\ninvalid_samples_to_stop = 1000000000\n",
        ["supervisor.invalid_samples_to_stop"],
        id="invalid-samples-1e9",
    ),
    pytest.param(
        "[supervisor]\nqp_failures_to_stop = 1000000000\n",
        ["supervisor.qp_failures_to_stop"],
        id="qp-failures-1e9",
    ),
    pytest.param(
        REAL + "[supervisor]\nstop_on_saturation = false\n",
        ["supervisor.stop_on_saturation", "kortex"],
        id="saturation-off-real-arm",
    ),
    pytest.param(
        "[estimator]\nresidual_alarm_sigma = inf\n",
        ["estimator.residual_alarm_sigma", "finite"],
        id="alarm-sigma-inf",
    ),
    pytest.param(
        "[closed_loop.estimator]\nresidual_floor_Nm = inf\n",
        ["closed_loop.estimator.residual_floor_Nm"],
        id="loop-alarm-floor-inf",
    ),
    pytest.param(
        "[controller]\nmax_total_tilt_deg = 90.0\n",
        ["controller.max_total_tilt_deg"],
        id="qp-tilt-90",
    ),
    pytest.param(
        "[controller]\nturn_rate_rad_s = 36.0\n",
        ["controller.turn_rate_rad_s", "70°/s"],
        id="turn-rate-deg-as-rad",
    ),
    # -- booleans and strings for numbers (strict types)
    pytest.param("[contact]\nk = true\n", ["contact.k", "boolean"], id="k-true"),
    pytest.param(
        "[world.contact]\nk = false\n", ["world.contact.k", "boolean"], id="world-k-false"
    ),
    pytest.param('[contact]\nk = "1e4"\n', ["contact.k", "string"], id="k-string"),
    pytest.param(
        "[estimator]\nharmonics = 4.5\n", ["estimator.harmonics"], id="harmonics-fraction"
    ),
    pytest.param("[estimator]\nharmonics = true\n", ["estimator.harmonics"], id="harmonics-true"),
    pytest.param(
        "[world]\noffset = [true, 0.0, 0.0]\n", ["world.offset", "item 1"], id="offset-bool"
    ),
    pytest.param(
        "[controller]\nosqp_polishing = 1\n", ["controller.osqp_polishing"], id="bool-given-1"
    ),
    # -- impossible geometry
    pytest.param(
        "[contact]\nr_valve = 0.5\nr_gripper = 0.001\n",
        ["contact.r_valve", "contact.r_gripper"],
        id="radii-impossible",
    ),
    pytest.param(
        "[world.contact]\nr_valve = 0.1\nr_gripper = 0.01\n",
        ["world.contact", "factor"],
        id="world-radii-factor-10",
    ),
    pytest.param("[contact]\nr_valve = 43.0\n", ["contact.r_valve"], id="radius-in-mm"),
    pytest.param("[world]\noffset = [5.0, 0.0, 0.0]\n", ["world.offset"], id="offset-in-mm"),
    pytest.param(
        "[world]\noffset = [0.012, 0.012, 0.0]\n[world.contact]\nr_gripper = 0.015\n"
        "r_valve = 0.015\n",
        ["world", "off the rim"],
        id="offset-off-the-rim",
    ),
    pytest.param("[world.contact]\nk = 1e-296\n", ["world.contact.k"], id="k-1e-296"),
    # -- sizes, the machine, the solver, the world
    pytest.param("[runner]\nturns = 1e9\n", ["runner.turns"], id="turns-1e9"),
    pytest.param(
        "[estimator]\nresidual_window = 1000000000\n",
        ["estimator.residual_window"],
        id="residual-window-1e9",
    ),
    pytest.param(f"[runner]\ncpu = {NOT_A_CPU}\n", ["runner.cpu", "CPU"], id="cpu-not-here"),
    pytest.param(
        '[controller]\nbackend = "qpsolvers:nonexistent"\n',
        ["controller.backend", "nonexistent", "qpsolvers:osqp"],
        id="backend-not-installed",
    ),
    pytest.param(
        '[controller]\nbackend = "gurobi"\n', ["controller.backend"], id="backend-no-prefix"
    ),
    pytest.param("[world.sensor]\nlatency_s = 1e9\n", ["world.sensor.latency_s"], id="latency-1e9"),
    pytest.param(
        "[world.sensor]\nbias = [0.0, 0.0, 0.0, 0.0, 0.0, 50.0]\n",
        ["world.sensor", "bias tz"],
        id="bias-beyond-range",
    ),
    pytest.param(
        "[world.sensor]\ngain = [0.0, 1.0, 1.0, 1.0, 1.0, 1.0]\n",
        ["world.sensor.gain"],
        id="gain-zero",
    ),
    pytest.param(
        '[hardware]\nsensor = "netft-udp"\nemulate_sensor = true\nsensor_options = {bogus = 1}\n',
        ["hardware.sensor_options.bogus", "not an option"],
        id="unknown-driver-option",
    ),
    pytest.param(
        '[hardware]\narm = "kortex"\nsensor = "netft-udp"\n', ["hardware"], id="real-arm-no-host"
    ),
    # -- files that are not configurations (item 7)
    pytest.param(b"[contact]\nk = 1.0\xff\xfe\n", ["c.toml", "UTF-8"], id="not-utf8"),
    pytest.param(bytes(range(256)) * 4, ["c.toml"], id="binary"),
    pytest.param(b"", ["c.toml", "empty"], id="empty"),
    pytest.param(b"\n  \n\t\n", ["c.toml", "empty"], id="whitespace-only"),
    pytest.param(
        "[contact]\nk = 1.0\nk = 2.0\n", ["c.toml", "line 3", "k = 2.0"], id="duplicate-key"
    ),
    pytest.param("[contact]\nk = = 3\n", ["c.toml", "line 2"], id="syntax-error"),
    pytest.param(_nested_arrays(5000), ["c.toml", "nested"], id="nested-arrays-5000"),
    pytest.param(_nested_arrays(50), ["c.toml", "contact.offset"], id="nested-arrays-50"),
    pytest.param(
        "[" + ".".join(f"t{i}" for i in range(40)) + "]\nk = 1\n",
        ["c.toml", "t0.t1.t2"],
        id="nested-tables-40",
    ),
    pytest.param(
        "a = " + "{b = " * 3000 + "1" + "}" * 3000 + "\n", ["c.toml", "nested"], id="inline-3000"
    ),
    pytest.param("[contact]\nk = inf\n", ["contact.k", "finite"], id="k-inf"),
    pytest.param("[world]\nmisalignment_deg = nan\n", ["world.misalignment_deg"], id="nan"),
    pytest.param(
        "[contact]\noffset = [" + ", ".join(["0.0"] * 100_000) + "]\n",
        ["contact.offset", "3 values"],
        id="huge-array",
    ),
    pytest.param(
        "# padding\n" * (MAX_FILE_BYTES // 10 + 10), ["c.toml", "larger than 1 MiB"], id="over-1MiB"
    ),
    pytest.param("[contcat]\nk = 1.0\n", ["contcat"], id="unknown-section"),
]


@pytest.fixture
def keep(tmp_path: Path) -> Path:
    """A file that was there before the command (it must not change)."""
    path = tmp_path / "keep.txt"
    path.write_text("recorded before\n", encoding="utf-8")
    return path


@pytest.mark.parametrize(("content", "names"), FILES)
def test_bad_config_file_is_a_clean_error(tmp_path, keep, content, names):
    path = tmp_path / "c.toml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    before = snapshot(tmp_path)
    result = run_cli("config", "check", path, cwd=tmp_path)
    assert_clean_error(result, code=EXIT_USAGE, names=names, unchanged=before)
    assert len(result.stderr) < 4000, "the error echoes the whole input"


@pytest.mark.parametrize(
    ("content", "names"),
    [
        pytest.param(
            "[supervisor]\nsensor_timeout_s = 1e9\n",
            ["supervisor.sensor_timeout_s"],
            id="timeout-1e9",
        ),
        pytest.param(_nested_arrays(5000), ["c.toml", "nested"], id="nested-arrays-5000"),
    ],
)
def test_the_installed_program_exits_2_without_a_traceback(tmp_path, keep, content, names):
    """The real entry point in a fresh interpreter: its exit status and stderr, not main's."""
    path = tmp_path / "c.toml"
    path.write_text(content, encoding="utf-8")
    before = snapshot(tmp_path)
    result = run_cli("config", "check", path, cwd=tmp_path, process=True)
    assert_clean_error(result, code=EXIT_USAGE, names=names, unchanged=before)


def _special_path(tmp_path: Path, kind: str) -> str:
    if kind == "dev-zero":
        return "/dev/zero"
    if kind == "directory":
        (tmp_path / "adir.toml").mkdir()
        return "adir.toml"
    return "missing.toml"


SPECIAL = [
    pytest.param("dev-zero", ["/dev/zero", "larger than 1 MiB"], id="dev-zero"),
    pytest.param("directory", ["adir.toml", "directory"], id="directory"),
    pytest.param("missing", ["missing.toml", "does not exist"], id="missing"),
]


@pytest.mark.parametrize(("kind", "names"), SPECIAL)
def test_a_path_that_is_no_config_file(tmp_path, keep, kind, names):
    path = _special_path(tmp_path, kind)
    before = snapshot(tmp_path)
    result = run_cli("config", "show", "--config", path, cwd=tmp_path)
    assert_clean_error(result, code=EXIT_USAGE, names=names, unchanged=before)


# Every command that reads a configuration, given a bad one (a study file for study/tune).
BAD = "[supervisor]\nsensor_timeout_s = 1e9\n"
COMMANDS = [
    pytest.param(("sim", "--config", "bad.toml", "--turns", "0.01"), id="sim"),
    pytest.param(("run", "--config", "bad.toml", "--dry-run"), id="run"),
    pytest.param(("config", "show", "--config", "bad.toml"), id="config-show"),
    pytest.param(("config", "show", "--config", "bad.toml", "--toml"), id="config-show-toml"),
    pytest.param(("bench", "envelope", "--config", "bad.toml"), id="bench-envelope"),
    pytest.param(
        (
            "calibrate",
            "kinematics",
            "--data",
            "poses.csv",
            "--out",
            "cal.toml",
            "--config",
            "bad.toml",
        ),
        id="calibrate-kinematics",
    ),
    pytest.param(("analyze", "run.csv", "--config", "bad.toml"), id="analyze"),
    pytest.param(("figure", "theta-star", "--out", "f.png", "--config", "bad.toml"), id="figure"),
    pytest.param(("synth-run", "--out", "s.csv", "--config", "bad.toml"), id="synth-run"),
    pytest.param(("synth-poses", "--out", "p.csv", "--config", "bad.toml"), id="synth-poses"),
]


@pytest.mark.parametrize("argv", COMMANDS)
def test_every_command_refuses_a_bad_config(tmp_path, keep, argv):
    (tmp_path / "bad.toml").write_text(BAD, encoding="utf-8")
    (tmp_path / "poses.csv").write_text("x\n", encoding="utf-8")
    (tmp_path / "run.csv").write_text("t,theta,fx,fy,fz,tx,ty,tz\n0,0,0,0,0,0,0,0\n")
    before = snapshot(tmp_path)
    result = run_cli(*argv, cwd=tmp_path)
    assert_clean_error(
        result, code=EXIT_USAGE, names=["bad.toml", "supervisor.sensor_timeout_s"], unchanged=before
    )
    outputs = {"cal.toml", "f.png", "s.csv", "p.csv"}
    assert not outputs & {p.name for p in tmp_path.iterdir()}, "an output was written"


STUDY_FILES = [
    pytest.param("study", b"[study]\x00\xff", id="study-binary"),
    pytest.param("tune", b"[study]\x00\xff", id="tune-binary"),
    pytest.param("study", _nested_arrays(5000).encode(), id="study-nested"),
]


@pytest.mark.parametrize(("command", "content"), STUDY_FILES)
def test_study_and_tune_refuse_a_bad_study_file(tmp_path, keep, command, content):
    (tmp_path / "s.toml").write_bytes(content)
    before = snapshot(tmp_path)
    result = run_cli(command, "--config", "s.toml", "--out", "out", cwd=tmp_path)
    assert_clean_error(result, code=EXIT_USAGE, names=["s.toml"], unchanged=before)
    assert not (tmp_path / "out").exists()


SETS = [
    pytest.param(("contact.k=true",), ["contact.k", "boolean"], id="set-bool"),
    pytest.param(("supervisor.max_force_N=1e308",), ["supervisor.max_force_N"], id="set-1e308"),
    pytest.param((f"runner.cpu={NOT_A_CPU}",), ["runner.cpu"], id="set-cpu"),
    pytest.param(("contact.k=" + "[" * 3000,), ["contact.k", "nested"], id="set-deep"),
    pytest.param(("contact.k=[1.0,",), ["contact.k", "string"], id="set-bad-toml"),
    pytest.param(("=3",), ["--set", "KEY=VALUE"], id="set-no-key"),
    pytest.param(("contact..k=1",), ["--set", "empty part"], id="set-empty-part"),
    pytest.param(("contact.k",), ["--set", "KEY=VALUE"], id="set-no-value"),
    pytest.param(
        ("controller.backend=qpsolvers:nonexistent",), ["controller.backend"], id="set-backend"
    ),
]


@pytest.mark.parametrize(("values", "names"), SETS)
def test_bad_set_values(tmp_path, keep, values, names):
    argv = ["config", "show"]
    for value in values:
        argv += ["--set", value]
    before = snapshot(tmp_path)
    assert_clean_error(run_cli(*argv, cwd=tmp_path), code=EXIT_USAGE, names=names, unchanged=before)


def test_sim_refuses_a_bad_set_before_simulating(tmp_path, keep):
    before = snapshot(tmp_path)
    result = run_cli(
        "sim", "--turns", "0.01", "--set", "supervisor.startup_grace_s=1e9", cwd=tmp_path
    )
    assert_clean_error(
        result, code=EXIT_USAGE, names=["supervisor.startup_grace_s"], unchanged=before
    )


# -- in process: the bounds, the strict types, the reader --------------------------------------


def test_the_defaults_are_inside_every_bound():
    config = AlignConfig()
    for key, value in [
        ("supervisor.sensor_timeout_s", config.supervisor.sensor_timeout_s),
        ("supervisor.max_force_N", config.supervisor.max_force_N),
        ("contact.k", config.contact.k),
        ("world.misalignment_deg", config.world.misalignment_deg),
        ("controller.turn_rate_rad_s", config.controller.turn_rate_rad_s),
    ]:
        assert bound_problem(key, value) is None, key
    assert load_config(REPO / "config" / "default.toml") == config


@pytest.mark.parametrize(
    ("key", "bounds"),
    [
        ("supervisor.sensor_timeout_s", (0.0, 0.2)),
        ("supervisor.startup_grace_s", (0.0, 1.0)),
        ("supervisor.max_force_N", (0.0, 1000.0)),
        ("supervisor.max_total_tilt_deg", (0.0, 30.0)),
        ("world.misalignment_deg", (0.0, 15.0)),
        ("world.offset", (-0.02, 0.02)),
        ("contact.k", (1e2, 1e7)),
        ("world.contact.r_valve", (0.005, 0.2)),
        ("closed_loop.estimator.forgetting_time_s", (0.0, math.inf)),
        ("controller.turn_rate_rad_s", (-math.radians(70.0), math.radians(70.0))),
    ],
)
def test_physical_bounds_come_from_the_schema(key, bounds):
    assert physical_bounds(key) == pytest.approx(bounds)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        pytest.param("world.misalignment_deg", 80.0, id="misalignment-80"),
        pytest.param("world.misalignment_deg", 180.0, id="misalignment-180"),
        pytest.param("world.offset", 1e6, id="offset-1e9-mm"),
        pytest.param("contact.k", 1e-300 * 1e4, id="k-factor-1e-300"),
        pytest.param("supervisor.max_force_N", 0.0, id="exclusive-low"),
        pytest.param("contact.k", math.nan, id="nan"),
        pytest.param("contact.k", True, id="bool"),
    ],
)
def test_bound_problem_names_the_key(key, value):
    assert key in (bound_problem(key, value) or "")


def test_physical_bounds_of_an_unknown_key():
    with pytest.raises(KeyError):
        physical_bounds("contact.stiffness")


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        pytest.param({"contact.k": True}, "contact.k", id="bool-for-float"),
        pytest.param({"world.seed": 1.0}, "world.seed", id="float-for-int"),
        pytest.param(
            {"controller.posture_joints": [1, 1, 1, 1, 1, 1, 0]},
            "controller.posture_joints",
            id="int-for-bool",
        ),
        pytest.param(
            {"world.contact.r_gripper": 0.03, "world.contact.r_valve": 0.05},
            "world.contact",
            id="radii-factor-1.67",
        ),
        pytest.param(
            {"supervisor.stop_on_saturation": False, **REAL_ARM},
            "stop_on_saturation",
            id="saturation-off-real",
        ),
        pytest.param(
            {"estimator.forgetting_time_s": math.nan},
            "estimator.forgetting_time_s",
            id="forgetting-nan",
        ),
        pytest.param(
            {"controller.turn_torque_band_Nm": 3.0, "controller.turn_torque_limit_Nm": 2.0},
            "must not exceed turn_torque_limit_Nm",
            id="governor-band-above-limit",
        ),
    ],
)
def test_overlay_refuses(overrides, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        AlignConfig().overlay(overrides)


@pytest.mark.parametrize(
    ("key", "value", "says"),
    [
        ("world.sensor.bias", [0.0] * 5, "6 values [fx, fy, fz, tx, ty, tz] in N and N·m, not 5"),
        ("sensing.joint_torque_offsets_Nm", [0.0] * 6, "7 values (joints 1..7) in N·m, not 6"),
        ("hardware.sensor_rpy_deg", [0.0, 0.0], "3 values [roll, pitch, yaw] in deg, not 2"),
        ("sensing.gravity_m_s2", [0.0] * 4, "3 values [x, y, z] in m/s², not 4"),
    ],
)
def test_a_vector_of_the_wrong_length_names_its_components_and_unit(key, value, says):
    with pytest.raises(ConfigError, match=re.escape(f"{key}: needs exactly {says}")):
        AlignConfig().overlay({key: value})


def test_ints_are_floats_and_saturation_may_be_off_in_simulation():
    config = AlignConfig().overlay({"contact.k": 20000, "supervisor.stop_on_saturation": False})
    assert config.contact.k == 20000.0
    assert isinstance(config.contact.k, float)
    assert AlignConfig().overlay({"world.contact.r_gripper": 0.06}).world.contact.r_gripper == 0.06


def test_a_bom_is_accepted(tmp_path):
    path = tmp_path / "c.toml"
    path.write_bytes(b"\xef\xbb\xbf[contact]\nk = 2.0e4\n")
    assert load_config(path).contact.k == 2.0e4


def test_the_reader_reads_at_most_the_cap(tmp_path):
    with pytest.raises(ConfigError, match="larger than 1 MiB"):
        read_toml(Path("/dev/zero"))


def test_parse_override_is_bounded():
    with pytest.raises(ConfigError, match="nested"):
        parse_override("contact.k=" + "[" * 5000 + "]" * 5000)
    assert parse_override("contact.k=[1.0,") == ("contact.k", "[1.0,")


def test_a_driver_without_an_options_model_is_an_error_at_load(monkeypatch):
    class NoOptions:
        simulated = True

    monkeypatch.setattr(registry, "load", lambda kind, name: NoOptions)
    with pytest.raises(ConfigError, match="declares no Options model"):
        load_config(None, {"hardware.arm_options": {"x": 1}})


def test_unknown_options_are_refused_even_if_the_driver_model_ignores_them(monkeypatch):
    from pydantic import BaseModel

    class Lenient:
        simulated = True

        class Options(BaseModel):  # pydantic's default: extra keys ignored
            speed: float = 1.0

    monkeypatch.setattr(registry, "load", lambda kind, name: Lenient)
    with pytest.raises(ConfigError, match=r"hardware\.arm_options\.sped"):
        load_config(None, {"hardware.arm_options": {"sped": 2.0}})
