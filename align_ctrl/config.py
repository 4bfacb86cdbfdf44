"""Validated configuration: pydantic models over TOML, the one place every default, bound,
unit and meaning is written, once (a key's attribute docstring: its unit, then its meaning).

The sections: what the controller believes (``config_beliefs``), how it is tuned
(``config_tuning``), how a turn is run (``config_operation``), what the simulator simulates
(``config_world``). Here: the whole (:class:`AlignConfig`), its errors and bounds, the reading
of files and overrides; no runtime module (:mod:`align_ctrl.configure` builds the Settings).
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field, ValidationError, model_validator

from align_ctrl import registry
from align_ctrl.config_base import MODES as MODES  # re-exported (X as X), as below
from align_ctrl.config_base import SENSING_SOURCES as SENSING_SOURCES
from align_ctrl.config_base import TURN_RATE_MAX_RAD_S, ConfigError, Strict
from align_ctrl.config_beliefs import (
    ContactConfig,
    KinematicCalibrationConfig,
    RobotConfig,
    SensingConfig,
)
from align_ctrl.config_beliefs import SpringsConfig as SpringsConfig
from align_ctrl.config_operation import CommissioningConfig, HardwareConfig, RunnerConfig
from align_ctrl.config_tuning import (
    ClosedLoopConfig,
    ControllerConfig,
    EstimatorConfig,
    SmoothingConfig,
    SupervisorConfig,
)
from align_ctrl.config_world import WorldConfig as WorldConfig


class AlignConfig(Strict):
    """The whole configuration (sections built on first use: ``[hardware]`` asks the registry)."""

    contact: ContactConfig = Field(default_factory=ContactConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig)
    closed_loop: ClosedLoopConfig = Field(default_factory=ClosedLoopConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    smoothing: SmoothingConfig = Field(default_factory=SmoothingConfig)
    sensing: SensingConfig = Field(default_factory=SensingConfig)
    commissioning: CommissioningConfig = Field(default_factory=CommissioningConfig)
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    runner: RunnerConfig = Field(default_factory=RunnerConfig)
    hardware: HardwareConfig = Field(default_factory=HardwareConfig)
    world: WorldConfig = Field(default_factory=WorldConfig)

    @model_validator(mode="after")
    def _loop_estimator_consistent(self) -> AlignConfig:
        try:
            self.loop_estimator()
        except ValidationError as error:
            problems = "; ".join(item["msg"] for item in error.errors())
            message = f"[estimator] with the [closed_loop.estimator] overrides: {problems}"
            raise ValueError(message) from None
        return self

    @model_validator(mode="after")
    def _saturation_stop_on_real_arms(self) -> AlignConfig:
        # The saturation stop covers what the wrench limits cannot know of a real sensor's range.
        arm = self.hardware.arm
        if not self.supervisor.stop_on_saturation and not registry.simulated("arm", arm):
            raise ValueError(
                f"supervisor.stop_on_saturation = false with the real arm {arm!r}"
                " switches off the stop on saturated F/T samples (their values are garbage)."
                " Fix: remove it (it may be off in simulation only)"
            )
        return self

    def loop_estimator(self) -> EstimatorConfig:
        """[estimator] with the [closed_loop.estimator] overrides: the loop's estimator."""
        return EstimatorConfig(**{**self.estimator.model_dump(), **self.closed_loop.estimator})

    def overlay(self, overrides: Mapping[str, Any]) -> AlignConfig:
        """This configuration with dotted keys replaced, validated as a whole."""
        return parse_config(_set_dotted(self.model_dump(), overrides), source="overrides")


def parse_config(data: dict[str, Any], source: str = "<dict>") -> AlignConfig:
    """Validate a mapping (as read from TOML) into an :class:`AlignConfig`."""
    try:
        return AlignConfig.model_validate(data)
    except ValidationError as error:
        raise ConfigError(_describe(error, source)) from None


def _set_dotted(data: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with ``data[a][b][c] = value`` for each dotted key "a.b.c" of ``overrides``."""
    for key, value in overrides.items():
        *sections, name = key.split(".")
        node = data
        for part in sections:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {key}: {part} is a value, not a section")
        node[name] = value
    return data


def _describe(error: ValidationError, source: str) -> str:
    """A validation error as lines ``  key: what is wrong (got value). Fix: ...``."""
    lines = [f"invalid configuration in {source}:"]
    for item in error.errors():
        loc = ".".join(str(part) for part in item["loc"]) or "(top level)"
        message = item["msg"].removeprefix("Value error, ")
        if item["type"] == "extra_forbidden":
            hint = " Fix: remove it or check its spelling against config/default.toml."
        elif item["type"].startswith(("greater_than", "less_than")):  # a bound
            try:
                bounds = interval(loc)
            except KeyError:  # a driver option's bound
                bounds = "its bounds"
            hint = f" Fix: a value in {bounds}; docs/configuration.md, 'Physical bounds', says why."
        elif "Fix:" in message:
            hint = ""
        else:
            hint = " Fix: see the commented value in config/default.toml."
        lines.append(f"  {loc}: {message} (got {_short_repr(item.get('input'))}).{hint}")
    return "\n".join(lines)


def _short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a 100,000-item array is not echoed)."""
    try:
        text = repr(value)
    except RecursionError:
        text = f"<a {type(value).__name__} nested too deeply to show>"
    return text if len(text) <= limit else text[: limit - 5] + " ...]"


def _field_of(key: str) -> tuple[type[BaseModel], str]:
    """The model and field name of a dotted key (``KeyError``: the schema has no such key)."""
    model: Any = AlignConfig
    *sections, name = key.split(".")
    if sections == ["closed_loop", "estimator"]:
        model, sections = EstimatorConfig, []
    for part in sections:
        info = model.model_fields.get(part)
        model = info and info.annotation
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            raise KeyError(key)
    if name not in model.model_fields:
        raise KeyError(key)
    return model, name


def _bounds(key: str) -> tuple[float, float, bool, bool]:
    """(low, high, low excluded, high excluded) of ``key``, from the schema."""
    model, name = _field_of(key)
    if key == "controller.turn_rate_rad_s":  # its validator's bound (a Field's: ge/le, below)
        return (-TURN_RATE_MAX_RAD_S, TURN_RATE_MAX_RAD_S, False, False)
    components = getattr(model, "component_bounds", {})
    if name in components:
        low, high = components[name]
        return (float(low), float(high), False, False)
    meta = model.model_fields[name].metadata  # annotated_types' Gt, Ge, Lt, Le
    b = {k: float(getattr(m, k)) for m in meta for k in ("gt", "ge", "lt", "le") if hasattr(m, k)}
    low, high = b.get("gt", b.get("ge", -math.inf)), b.get("lt", b.get("le", math.inf))
    return (low, high, "gt" in b, "lt" in b)


def physical_bounds(key: str) -> tuple[float, float]:
    """``(low, high)`` of a numeric dotted key (or of each component of a vector key) in its
    unit (``±inf``: none; ``KeyError``: no such key); two keys together: ``AlignConfig.overlay``."""
    return _bounds(key)[:2]


def bound_problem(key: str, value: float) -> str | None:
    """Why ``value`` is outside the schema's bounds of ``key`` (exclusive ones honoured), or
    ``None``: to refuse a study's or tune's range before running it."""
    low, high, exclusive_low, exclusive_high = _bounds(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
        return f"{key} must be a number, not {value!r}"
    below = value <= low if exclusive_low else value < low
    above = value >= high if exclusive_high else value > high
    if below or above:
        return (
            f"{key} = {value!r} is outside its physical bounds {interval(key)}"
            " (docs/configuration.md, 'Physical bounds')"
        )
    return None


def interval(key: str) -> str:
    """``"(0, 0.2]"``: the bounds of ``key`` as an interval (``KeyError``: no such key)."""
    low, high, exclusive_low, exclusive_high = _bounds(key)
    left, right = "(" if exclusive_low else "[", ")" if exclusive_high else "]"
    return f"{left}{low:g}, {high:g}{right}"


# -- reading, overriding, telling where a value came from ---------------------------------------

MAX_FILE_BYTES = 1 << 20  # a configuration file is at most 1 MiB (default.toml: ~20 kB)
MAX_NESTING = 8  # tables and arrays nested at most this deep (the schema needs 5)


def read_toml(
    path: Path, kind: str = "configuration file", template: str = "config/default.toml"
) -> dict[str, Any]:
    """The table of a TOML file, or a :class:`ConfigError` saying what to fix (``kind``,
    ``template``: the file's names); it ends on any file: :data:`MAX_FILE_BYTES` read at most."""
    path = Path(path)
    fix = f"Fix: pass a TOML file ({template} is a template)."
    try:
        with open(path, "rb") as file:  # a directory: IsADirectoryError (CPython checks)
            raw = file.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{kind} {path} does not exist. {fix}") from None
    except IsADirectoryError:
        raise ConfigError(f"{kind} {path} is a directory, not a file. {fix}") from None
    except OSError as error:
        reason = error.strerror or str(error)
        raise ConfigError(f"cannot read {kind} {path}: {reason}. {fix}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(
            f"{kind} {path} is larger than {MAX_FILE_BYTES >> 20} MiB: not a configuration"
            f" (config/default.toml is ~20 kB). {fix}"
        )
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise ConfigError(
            f"{kind} {path} is not UTF-8 text (byte 0x{raw[error.start]:02x} at offset"
            f" {error.start}; a binary file?). Fix: save it as UTF-8 TOML."
        ) from None
    if not text.strip():
        raise ConfigError(
            f"{kind} {path} is empty. Fix: write the keys to change (copy them from {template}),"
            " or leave the file out"
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path} is not valid TOML: {error}{_at_line(text, error)}") from None
    except RecursionError:  # nested too deeply for the parser itself
        data = None
    if (where := "a value" if data is None else _too_deep(data)) is not None:
        raise ConfigError(
            f"{path}: {where} is nested deeper than {MAX_NESTING} levels (no key of the schema"
            " is). Fix: remove it or check it against config/default.toml."
        )
    return data


def _at_line(text: str, error: tomllib.TOMLDecodeError) -> str:
    """``"; line 3 reads 'k = 2.0'"``: the line a TOML error points at."""
    found = re.search(r"at line (\d+)", str(error))
    lines = text.splitlines()
    if found is None or not 1 <= int(found.group(1)) <= len(lines):
        return ""
    line = lines[int(found.group(1)) - 1].strip()
    line = line if len(line) <= 60 else line[:57] + "..."
    return f"; line {found.group(1)} reads {line!r}"


def _too_deep(data: Any) -> str | None:
    """The dotted path of the first value nested deeper than :data:`MAX_NESTING`, or ``None``."""
    stack: list[tuple[Any, str, int]] = [(data, "", 0)]
    while stack:
        node, where, depth = stack.pop()
        if depth > MAX_NESTING:
            return where or "(top level)"
        if isinstance(node, dict):
            prefix = f"{where}." if where else ""
            stack.extend((v, f"{prefix}{k}", depth + 1) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend((v, f"{where}[{i}]", depth + 1) for i, v in enumerate(node))
    return None


def read_kinematic_calibration(path: str | Path) -> KinematicCalibrationConfig:
    """The ``[robot.calibration]`` table of a TOML file (as ``calibrate`` writes it), validated."""
    path, template = Path(path), "config/calibration_table2.toml"
    data = read_toml(path, "calibration file (robot.calibration_file)", template)
    if (table := data.get("robot", {}).get("calibration")) is None:
        raise ConfigError(
            f"{path} has no [robot.calibration] table. Fix: write it with"
            f" `align-ctrl calibrate kinematics` or copy {template}."
        )
    core = {k: v for k, v in table.items() if k in KinematicCalibrationConfig.model_fields}
    try:
        return KinematicCalibrationConfig.model_validate(core)
    except ValidationError as error:
        raise ConfigError(_describe(error, f"{path} [robot.calibration]")) from None


def parse_override(text: str) -> tuple[str, Any]:
    """``"section.key=value"`` → (dotted key, value read as TOML; a bare word: a string)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not all(part.strip() for part in key.split(".")):  # "" has an empty part
        example = "e.g. controller.tilt_gain_per_s=2.5"
        raise ConfigError(f"--set {text!r}: write SECTION.KEY=VALUE, no empty part, {example}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    except RecursionError:
        value = None
    if value is None or _too_deep(value) is not None:
        raise ConfigError(
            f"--set {key}=...: the value is nested deeper than {MAX_NESTING} levels. Fix: give"
            " a number, a boolean, a quoted string or a flat array"
        )
    return key, value


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        both_tables = isinstance(value, Mapping) and isinstance(out.get(key), dict)
        out[key] = _merge(out[key], value) if both_tables else value
    return out


def flatten(data: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every leaf of a nested mapping."""
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            yield from flatten(value, f"{name}.")
        else:
            yield name, value


def _file_data(path: Path) -> dict[str, Any]:
    data = read_toml(path)
    robot = data.get("robot")
    calib_file = robot.get("calibration_file") if isinstance(robot, dict) else None
    # A calibration file is read here: a loaded configuration carries it inline.
    if isinstance(calib_file, str) and "calibration" not in robot:
        calibration = read_kinematic_calibration(path.parent / calib_file)  # absolute: itself
        robot = {k: v for k, v in robot.items() if k != "calibration_file"}
        data = {**data, "robot": {**robot, "calibration": calibration.model_dump()}}
    return data


def load_config(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> AlignConfig:
    """The configuration of a TOML file (``None``: the embedded defaults) with ``overrides``
    (dotted keys → values) on top, validated as a whole; a ``robot.calibration_file`` read in."""
    data: dict[str, Any] = {} if path is None else _file_data(Path(path))
    source = "the embedded defaults" if path is None else str(path)
    if overrides:
        data = _merge(data, _set_dotted({}, overrides))
        source += " with the command-line overrides"
    return parse_config(data, source=source)


def config_sources(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> list[tuple[str, Any, str]]:
    """(dotted key, effective value, ``default``/``file``/``flag``) of every key."""
    config = load_config(path, overrides)
    file_keys = set() if path is None else {key for key, _ in flatten(_file_data(Path(path)))}
    flag_keys = set(overrides or {})

    def origin(key: str) -> str:
        for name, keys in (("flag", flag_keys), ("file", file_keys)):
            if any(key == k or key.startswith(k + ".") or k.startswith(key + ".") for k in keys):
                return name
        return "default"

    return [(key, value, origin(key)) for key, value in flatten(config.model_dump())]
