"""Validated configuration: pydantic models over TOML — the one place every default lives.

Two kinds of section, kept apart on purpose:

* **What the controller believes** (``[contact]``, ``[robot]``, ``[sensing]``, ``[hardware]
  sensor_rpy_deg``) and **how it is tuned** (``[estimator]``, ``[closed_loop]``,
  ``[controller]``, ``[smoothing]``, ``[supervisor]``, ``[commissioning]``, ``[runner]``,
  ``[hardware]``);
* **What the simulator simulates** (``[world]``): the valve, the grasp, the arm's compliance
  and true calibration, the sensor's placement and errors. The real robot ignores it.

Every default, bound, unit and meaning is written once, in a ``Field`` of these models;
``config/default.toml`` is generated from them (``align-ctrl config show --toml``, a test keeps
the file equal to the output). Each field's description starts with its unit (``-`` for
none), then says what it is. Units are SI; a key that is not SI says so in its name
(``*_deg``).

This module gathers the schema's public names. Its modules: ``config_base`` (strict types,
the error), ``config_beliefs``, ``config_tuning``, ``config_operation`` (the loop's machine),
``config_world``, ``config_schema`` (the whole, its errors and bounds) and ``config_reading``
(files, overrides). They are leaves: besides pydantic and the standard library they import
the shared constants, the Gen3's published numbers and the driver registry, no runtime module;
:mod:`align_ctrl.configure` builds the runtime modules' Settings from these models.
"""

from align_ctrl.config_base import MODES, SENSING_SOURCES, ConfigError
from align_ctrl.config_beliefs import (
    ContactConfig,
    KinematicCalibrationConfig,
    RobotConfig,
    SensingConfig,
    SpringsConfig,
)
from align_ctrl.config_operation import CommissioningConfig, HardwareConfig, RunnerConfig
from align_ctrl.config_reading import (
    MAX_FILE_BYTES,
    config_sources,
    flatten,
    load_config,
    parse_override,
    read_kinematic_calibration,
    read_toml,
)
from align_ctrl.config_schema import AlignConfig, bound_problem, parse_config, physical_bounds
from align_ctrl.config_tuning import (
    ClosedLoopConfig,
    ControllerConfig,
    EstimatorConfig,
    SmoothingConfig,
    SupervisorConfig,
)
from align_ctrl.config_world import WorldConfig

__all__ = [
    "MAX_FILE_BYTES",
    "MODES",
    "SENSING_SOURCES",
    "AlignConfig",
    "ClosedLoopConfig",
    "CommissioningConfig",
    "ConfigError",
    "ContactConfig",
    "ControllerConfig",
    "EstimatorConfig",
    "HardwareConfig",
    "KinematicCalibrationConfig",
    "RobotConfig",
    "RunnerConfig",
    "SensingConfig",
    "SmoothingConfig",
    "SpringsConfig",
    "SupervisorConfig",
    "WorldConfig",
    "bound_problem",
    "config_sources",
    "flatten",
    "load_config",
    "parse_config",
    "parse_override",
    "physical_bounds",
    "read_kinematic_calibration",
    "read_toml",
]
