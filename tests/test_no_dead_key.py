"""No key of the configuration is dead: changing any key changes what the commands build.

For every key of the schema, the test changes its value (to another valid one) and builds
what `align-ctrl sim` and `align-ctrl run` build from the configuration — the world, the sensor
path, the controller (estimator, QP, Ruckig), the supervisor and the loop's clock — through the
same functions the commands call, and what the offline commands (`analyze`, `figure`,
`synth-run`) build. A key the loop reads must change what `sim` builds AND what `run`
builds: if one of them leaves its objects as they were, that command silently ignores the key
(as `sim` once ignored `[contact]`, `[robot]` and `[smoothing]`). Keys that only document, or
that only the offline commands read, are listed below with the reason.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest

from align_ctrl.assembly import assemble, open_devices
from align_ctrl.config import AlignConfig, ConfigError, flatten
from align_ctrl.configure import estimator_settings, probe_settings, valve_contact
from align_ctrl.deadlines import runner_settings
from sim.closed_loop import prepare_closed_loop

DEFAULT = AlignConfig()

# Keys no built object carries, and why.
DOCUMENTATION_ONLY = {
    "robot.calibration_file": "read into robot.calibration when the file is loaded",
}

# Changed values for keys where "a bit more" is not valid or not enough.
CHANGED = {
    "controller.mode": "admittance",
    "controller.backend": "qpsolvers:osqp",
    "controller.posture_joints": [True] * 7,
    "robot.calibration.dq": [0.001] * 7,
    "world.calibration.dq": [0.001] * 7,
    "world.engine": "mujoco",
    "world.mujoco.contact_model": "pads",
    "hardware.arm": "kortex",
    "hardware.sensor": "netft-udp",
    "hardware.emulate_sensor": True,
    "hardware.arm_options": {"ip": "192.0.2.1"},  # the sim arm takes none: kortex's
    "hardware.sensor_options": {"receive_timeout_s": 0.5},
    "hardware.sensor_rpy_deg": [0.0, 0.0, 5.0],
    "runner.cpu": min(os.sched_getaffinity(0)),  # a CPU this process may use
    "runner.spin_s": 5.0e-4,
    "runner.rate_hz": 500.0,
    "world.misalignment_deg": 7.0,
    "estimator.harmonics": 5,
    "sensing.source": "wrist",
    "estimator.turn_harmonic": "on",
    "commissioning.file": "commissioning.json",
    "hardware.sensor_reports": "exerted_by_tool_side",
    "hardware.sensor_tool_side": "ground",
    "sensing.wrist_sensor_reports": "exerted_by_tool_side",
    "sensing.wrist_sensor_tool_side": "bracelet",
    "world.sensor.reports": "exerted_by_tool_side",
    "world.wrist_sensor.reports": "exerted_by_tool_side",
}
# A real sensor's options (checked when the configuration is loaded: netft-udp needs a host).
REAL_SENSOR = {
    "hardware.sensor_options": {"host": "192.0.2.1"},
    "hardware.sensor_rpy_deg": [0.0, 0.0, 0.0],
}
# Keys that only make sense together with others (a key alone would not validate).
WITH = {
    "hardware.arm": {"hardware.sensor": "netft-udp", **REAL_SENSOR},
    "hardware.arm_options": {
        "hardware.arm": "kortex",
        "hardware.sensor": "netft-udp",
        **REAL_SENSOR,
    },
    "hardware.sensor": {"hardware.emulate_sensor": True},
    "hardware.emulate_sensor": {"hardware.sensor": "netft-udp"},
    "hardware.sensor_options": {"hardware.sensor": "netft-udp", "hardware.emulate_sensor": True},
}


def _changed(key: str, value):
    if key in CHANGED:
        return CHANGED[key]
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        if math.isinf(value):
            return 10.0
        return value * 0.9 if value > 0 else value + 0.01
    if isinstance(value, tuple | list):
        items = list(value)
        if items and isinstance(items[0], list):  # a calibration table
            items[0] = [v + 0.001 for v in items[0]]
        else:
            items[0] = _changed(key, items[0]) if items[0] != 0 else 0.01
        return items
    if value is None:
        return CHANGED[key]
    raise AssertionError(f"no changed value for {key} = {value!r}")


def _describe(obj, depth: int = 0):
    """A comparable picture of a built object: settings, arrays, models, recursively."""
    if depth > 6:
        return repr(type(obj))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _describe(getattr(obj, f.name), depth + 1) for f in dataclasses.fields(obj)}
    if isinstance(obj, np.ndarray):
        return obj.round(12).tolist()
    if isinstance(obj, dict):
        return {k: _describe(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_describe(v, depth + 1) for v in obj]
    if isinstance(obj, float | int | str | bool) or obj is None:
        return obj
    return repr(type(obj).__name__)


def _pipeline_picture(pipeline) -> dict:
    kin, est, smoother = pipeline.kinematics, pipeline.estimator, pipeline.smoother
    return {
        "settings": _describe(pipeline.settings),
        "controller": _describe(pipeline.controller_settings),
        "estimator": _describe(est.settings),
        "contact": (est.model.k, est.model.r_gripper, est.model.r_valve),
        "calibration": _describe(kin.calibration),
        "tool_offset": _describe(np.asarray(kin.tool_offset)),
        "R_base_sensor": _describe(pipeline.R_base_sensor),
        "ruckig": _describe(
            [smoother.max_velocity, smoother.max_acceleration, smoother.max_jerk, smoother.dt]
        ),
    }


def _kind(sensor) -> str:
    """The loop sensor's class and the driver under its adapters (SignedSensor.driver)."""
    return f"{type(sensor).__name__}/{type(getattr(sensor, 'driver', sensor)).__name__}"


def _sensing_picture(sensor, plant) -> dict:
    """What [sensing] and the wrist sensor make of the loop's sensor (align_ctrl/sensing.py)."""
    return {
        "sign": getattr(sensor, "sign", None),  # how its samples are turned (SignedSensor)
        "load": _describe(getattr(sensor, "load", None)),
        "joint_offsets": _describe(getattr(sensor, "offsets_Nm", None)),
        "R_ee_wrist": _describe(getattr(sensor, "R_ee_wrist", None)),
        "wrist_sensor": _describe(getattr(plant, "wrist_sensor_settings", None)),
        "joint_torque": _describe(getattr(plant, "joint_torque_settings", None)),
    }


def _sim_picture(config: AlignConfig) -> dict:
    """What `align-ctrl sim` builds (sim/closed_loop.py: prepare_closed_loop)."""
    try:
        parts = prepare_closed_loop(config)  # the transport [hardware] names, as `sim` uses
    except (ValueError, ConfigError) as error:
        return {"error": str(error)}
    try:
        return {
            "world": _describe(parts.world.plant.settings),
            "world_engine": parts.world.name,
            "sensor": _kind(parts.sensor),
            "sensing": _sensing_picture(parts.sensor, parts.world.plant),
            "pipeline": _pipeline_picture(parts.pipeline),
            "supervisor": _describe(parts.supervisor.settings),
            "loop": _describe(parts.loop_settings),
            "ticks": parts.ticks,
        }
    finally:
        parts.close()


def _run_picture(config: AlignConfig) -> dict:
    """What `align-ctrl run` builds (align_ctrl/assembly.py) before it moves."""
    try:
        devices = open_devices(config)
    except Exception as error:  # a driver that cannot be created: its message is the picture
        return {"error": f"{type(error).__name__}: {error}"}
    loop = None
    try:
        devices.start_sensor()
        loop = assemble(config, devices)
        sensor, pipeline, supervisor = loop.sensor, loop.pipeline, loop.supervisor
        return {
            "arm": type(loop.arm).__name__,
            "sensor": _kind(sensor),
            "sensor_options": _describe(vars(getattr(sensor, "driver", sensor)).get("_options")),
            "timeout": getattr(sensor, "receive_timeout_s", None),
            "world": None if devices.world is None else _describe(devices.world.plant.settings),
            "sensing": _sensing_picture(
                sensor, None if devices.world is None else devices.world.plant
            ),
            "pipeline": _pipeline_picture(pipeline),
            "supervisor": _describe(supervisor.settings),
            "loop": _describe(runner_settings(config, realtime=True)),
            "turns": config.runner.turns,
            # run's time limit of a turn (align_ctrl/cli/run.py computes it the same way)
            "duration_s": config.runner.max_turn_time_factor
            * config.runner.turns
            * 2.0
            * math.pi
            / abs(config.controller.turn_rate_rad_s),
        }
    finally:
        if loop is not None:
            loop.close()
        devices.close()


def _offline_picture(config: AlignConfig) -> dict:
    """What the offline commands build: `analyze` (the [estimator] section as it is, without
    the loop's [closed_loop.estimator] changes, and the contact model), `figure` and
    `synth-run` (the contact model with its grasp offset)."""
    model = valve_contact(config.contact)
    return {
        "analyze_estimator": _describe(estimator_settings(config)),
        "model": (model.k, model.r_gripper, model.r_valve, model.offset),
    }


def _commission_picture(config: AlignConfig) -> dict:
    """What `commission` builds (its probe's settings) and the record `run` checks against."""
    return {
        "probe": _describe(probe_settings(config)),
        "file": config.commissioning.file,
    }


def _pictures(config: AlignConfig) -> tuple[dict, dict, dict, dict]:
    return (
        _sim_picture(config),
        _run_picture(config),
        _offline_picture(config),
        _commission_picture(config),
    )


# The [world.mujoco] keys act when the world is MuJoCo's: compared with that world's picture.
# The pad keys act with the pad contact.
BASES = {
    "default": DEFAULT,
    "mujoco": DEFAULT.overlay({"world.engine": "mujoco"}),
    "pads": DEFAULT.overlay({"world.engine": "mujoco", "world.mujoco.contact_model": "pads"}),
    "wrist": DEFAULT.overlay({"world.engine": "mujoco", "sensing.source": "wrist"}),
    "joints": DEFAULT.overlay({"world.engine": "mujoco", "sensing.source": "joints"}),
}


def _base(key: str) -> str:
    if key.startswith("world.mujoco.pad_"):
        return "pads"
    if key == "sensing.source":
        return "mujoco"  # valve -> wrist on the world that has a wrist sensor
    if key == "sensing.joint_torque_offsets_Nm":
        return "joints"
    if key.startswith(("sensing.", "world.wrist_sensor.")):
        return "wrist"
    return "mujoco" if key.startswith(("world.mujoco.", "world.joint_torque.")) else "default"


@pytest.fixture(scope="module")
def reference():
    return {name: _pictures(config) for name, config in BASES.items()}


KEYS = [key for key, _ in flatten(DEFAULT.model_dump())]


def test_every_documentation_only_key_exists():
    assert set(DOCUMENTATION_ONLY) <= set(KEYS)


# Keys only the offline commands read, and why the loop does not.
OFFLINE_ONLY = {
    "contact.offset": "the grasp of `figure` and `synth-run`; the loop's grasp is the world's",
    **{
        f"estimator.{key}": "the loop uses closed_loop.estimator's value instead"
        for key in DEFAULT.closed_loop.estimator
    },
}
# Keys only `commission` reads, and `run`'s check of its record (docs/commissioning.md).
COMMISSION_ONLY = {key for key in KEYS if key.startswith("commissioning.")}
PICTURES = ("sim", "run", "offline", "commission")


@pytest.mark.parametrize("key", [k for k in KEYS if k not in DOCUMENTATION_ONLY])
def test_changing_the_key_changes_what_the_commands_build(key, reference):
    """Every key the loop reads changes what BOTH `sim` and `run` build (a command that
    ignores it fails here); a key only the offline commands read changes what they build."""
    value = dict(flatten(DEFAULT.model_dump()))[key]
    new = _changed(key, value)
    if new is None:
        pytest.skip(f"{key}: only one valid value so far")
    config = BASES[_base(key)].overlay({key: new, **WITH.get(key, {})})
    before = reference[_base(key)]
    changed = {
        name: picture != old
        for name, picture, old in zip(PICTURES, _pictures(config), before, strict=True)
    }
    wanted = (
        ("offline",)
        if key in OFFLINE_ONLY
        else ("commission",)
        if key in COMMISSION_ONLY
        else ("sim", "run")
    )
    missed = [name for name in wanted if not changed[name]]
    assert not missed, f"{key} = {new!r} changes nothing that {' or '.join(missed)} builds"
