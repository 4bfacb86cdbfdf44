"""The whole configuration (:class:`AlignConfig`), its validation with errors that name the
key and the fix, and the schema's bounds of a key (for callers that vary one)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import annotated_types
from pydantic import BaseModel, Field, ValidationError, model_validator

from align_ctrl import registry
from align_ctrl.config_base import TURN_RATE_MAX_RAD_S, ConfigError, Strict
from align_ctrl.config_beliefs import ContactConfig, RobotConfig, SensingConfig
from align_ctrl.config_operation import CommissioningConfig, HardwareConfig, RunnerConfig
from align_ctrl.config_tuning import (
    ClosedLoopConfig,
    ControllerConfig,
    EstimatorConfig,
    SmoothingConfig,
    SupervisorConfig,
)
from align_ctrl.config_world import WorldConfig

__all__ = [
    "AlignConfig",
    "bound_problem",
    "describe",
    "parse_config",
    "physical_bounds",
    "set_dotted",
]


class AlignConfig(Strict):
    """The whole configuration: the controller's beliefs and tuning, and the simulated world.

    Sections are built on first use (``default_factory``), not when this module is imported:
    checking ``[hardware]`` asks the registry about the named drivers.
    """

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
        # The wrench limits may be looser than the sensor's range (the configuration cannot
        # know a real sensor's): the saturation stop covers the rest, so it stays on with a
        # real arm (docs/configuration.md, "Physical bounds").
        if not self.supervisor.stop_on_saturation and not registry.simulated(
            "arm", self.hardware.arm
        ):
            raise ValueError(
                f"supervisor.stop_on_saturation = false with the real arm {self.hardware.arm!r}"
                " switches off the stop on saturated F/T samples (their values are garbage)."
                " Fix: remove it (it may be off in simulation only)"
            )
        return self

    def loop_estimator(self) -> EstimatorConfig:
        """[estimator] with the [closed_loop.estimator] overrides: the loop's estimator."""
        return EstimatorConfig(**{**self.estimator.model_dump(), **self.closed_loop.estimator})

    def overlay(self, overrides: Mapping[str, Any]) -> AlignConfig:
        """This configuration with dotted keys replaced (``{"controller.tilt_gain_per_s": 2}``),
        validated as a whole (a :class:`ConfigError` names a bad key)."""
        data = self.model_dump()
        for key, value in overrides.items():
            set_dotted(data, key, value)
        return parse_config(data, source="overrides")


def parse_config(data: dict[str, Any], source: str = "<dict>") -> AlignConfig:
    """Validate a mapping (as read from TOML) into an :class:`AlignConfig`."""
    try:
        return AlignConfig.model_validate(data)
    except ValidationError as error:
        raise ConfigError(describe(error, source)) from None


def set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    """Set ``data[a][b][c] = value`` for the dotted ``key`` "a.b.c", making the tables."""
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {key}: {part} is a value, not a section")
        node = child
    node[parts[-1]] = value


def describe(error: ValidationError, source: str) -> str:
    """A validation error as lines ``  key: what is wrong (got value). Fix: ...``."""
    lines = [f"invalid configuration in {source}:"]
    for item in error.errors():
        loc = ".".join(str(part) for part in item["loc"]) or "(top level)"
        message = item["msg"].removeprefix("Value error, ")
        got = _short_repr(item.get("input"))
        if item["type"] == "extra_forbidden":
            hint = " Fix: remove it or check its spelling against config/default.toml."
        elif item["type"] in _BOUND_ERRORS:
            interval = _interval(loc) if _is_key(loc) else "its bounds"
            hint = (
                f" Fix: a value in {interval}; docs/configuration.md, 'Physical bounds', says why."
            )
        elif "Fix:" in message:
            hint = ""
        else:
            hint = " Fix: see the commented value in config/default.toml."
        lines.append(f"  {loc}: {message} (got {got}).{hint}")
    return "\n".join(lines)


_BOUND_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}


def _short_repr(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a 100,000-item array is not echoed)."""
    try:
        text = repr(value)
    except RecursionError:
        text = f"<a {type(value).__name__} nested too deeply to show>"
    return text if len(text) <= limit else text[: limit - 5] + " ...]"


def _is_key(key: str) -> bool:
    try:
        _field_of(key)
    except KeyError:
        return False
    return True


def _field_of(key: str) -> tuple[type[BaseModel], str]:
    """The model and field name of a dotted key (``closed_loop.estimator.X``: [estimator]'s);
    a ``KeyError`` names a key the schema does not have."""
    model: type[BaseModel] = AlignConfig
    parts = key.split(".")
    if parts[:2] == ["closed_loop", "estimator"] and len(parts) == 3:
        model, parts = EstimatorConfig, parts[2:]
    for index, part in enumerate(parts):
        info = model.model_fields.get(part)
        if info is None:
            raise KeyError(key)
        if index == len(parts) - 1:
            return model, part
        annotation = info.annotation
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            raise KeyError(key)
        model = annotation
    raise KeyError(key)


# Bounds a validator keeps (not a Field's ge/le): dotted key -> (low, high).
_VALIDATOR_BOUNDS = {
    "controller.turn_rate_rad_s": (-TURN_RATE_MAX_RAD_S, TURN_RATE_MAX_RAD_S),
}


def _bounds(key: str) -> tuple[float, float, bool, bool]:
    """(low, high, low excluded, high excluded) of ``key``, from the schema."""
    model, name = _field_of(key)
    if key in _VALIDATOR_BOUNDS:
        return (*_VALIDATOR_BOUNDS[key], False, False)
    components = getattr(model, "component_bounds", {})
    if name in components:
        low, high = components[name]
        return (float(low), float(high), False, False)
    low, high, exclusive_low, exclusive_high = -math.inf, math.inf, False, False
    for item in model.model_fields[name].metadata:
        if isinstance(item, annotated_types.Ge | annotated_types.Gt):
            exclusive_low = isinstance(item, annotated_types.Gt)
            low = float(item.gt if exclusive_low else item.ge)
        elif isinstance(item, annotated_types.Le | annotated_types.Lt):
            exclusive_high = isinstance(item, annotated_types.Lt)
            high = float(item.lt if exclusive_high else item.le)
    return (low, high, exclusive_low, exclusive_high)


def physical_bounds(key: str) -> tuple[float, float]:
    """``(low, high)`` of a numeric key (dotted, e.g. ``"world.misalignment_deg"``; each
    component of a vector key), in the key's unit, read from the schema's own bounds
    (``-inf``/``inf``: none on that side; whether a bound is inclusive: :func:`bound_problem`).
    A ``KeyError`` names a key the schema does not have. Checks that involve two keys
    (r_G/r_V, the offset inside the rim, a bias inside the sensor's range) are the model's:
    validate a whole configuration for those (``AlignConfig.overlay``)."""
    return _bounds(key)[:2]


def bound_problem(key: str, value: float) -> str | None:
    """Why ``value`` is outside the schema's bounds of ``key`` (``None``: it is inside, or
    ``key`` has none): for callers that vary a key over a range (study and tune ranges) and
    want to refuse a range before running it. Exclusive bounds (``gt``/``lt``) are honoured."""
    low, high, exclusive_low, exclusive_high = _bounds(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
        return f"{key} must be a number, not {value!r}"
    below = value <= low if exclusive_low else value < low
    above = value >= high if exclusive_high else value > high
    if below or above:
        return (
            f"{key} = {value!r} is outside its physical bounds {_interval(key)}"
            " (docs/configuration.md, 'Physical bounds')"
        )
    return None


def _interval(key: str) -> str:
    """``"(0, 0.2]"``: the bounds of ``key`` as an interval."""
    low, high, exclusive_low, exclusive_high = _bounds(key)
    left, right = "(" if exclusive_low else "[", ")" if exclusive_high else "]"
    return f"{left}{low:g}, {high:g}{right}"
