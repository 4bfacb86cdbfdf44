"""The parameters a gain study varies: names over keys of the configuration, both ways.

A point is a flat dict ``{name: value}`` in the study's units (SI; degrees only in ``*_deg``,
millimetres in ``*_mm``). Each name is a configuration key with its conversion, so a point is
an overlay on a base configuration (:func:`point_config`); a name a point leaves out takes
the base's value (:func:`complete_point`). No default lives here. Gains are the controller's
knobs; scenario names describe the world and the controller's beliefs about it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

from align_ctrl.config import AlignConfig, bound_problem, physical_bounds
from align_ctrl.configure import loop_estimator_settings

CONTROLLER_MODES = ("estimator", "admittance")
Point = dict[str, Any]  # a study point: {parameter name: value}
_LOOP_ESTIMATOR = "closed_loop.estimator."


def _get(config: AlignConfig, key: str) -> Any:
    """The value of dotted ``key``; a ``closed_loop.estimator.*`` key is the value the loop
    runs with ([estimator] under the [closed_loop.estimator] overrides)."""
    if key.startswith(_LOOP_ESTIMATOR):
        return getattr(loop_estimator_settings(config), key.removeprefix(_LOOP_ESTIMATOR))
    return functools.reduce(getattr, key.split("."), config)


@dataclass(frozen=True)
class Parameter:
    """One study parameter: ``value = scale × config[key][index] / config[relative_to]``."""

    key: str  # dotted configuration key
    index: int | None = None  # the component of a vector key
    scale: float = 1.0  # study unit per configuration unit (1e3: mm for m)
    relative_to: str | None = None  # a ratio: the key it is relative to

    def read(self, config: AlignConfig) -> Any:
        """This parameter's value in ``config``, in the study's unit."""
        value = _get(config, self.key)
        if self.index is not None:
            value = value[self.index]
        if self.relative_to is not None:
            value = value / _get(config, self.relative_to)
        return value * self.scale if self.scale != 1.0 else value

    def write(self, value: Any, base: AlignConfig, overrides: dict, current: Any) -> None:
        """Add the override that gives this parameter ``value`` on ``base``, where it is
        ``current``; none when equal, as a round trip would perturb the last bit."""
        if value == current:
            return
        if self.scale != 1.0:
            value = value / self.scale
        if self.relative_to is not None:
            value = value * _get(base, self.relative_to)
        if self.index is None:
            overrides[self.key] = value
        else:  # one component: the rest of the vector stays the base's
            vector = overrides.setdefault(self.key, list(_get(base, self.key)))
            vector[self.index] = value

    def low_problem(self, value: float) -> str | None:
        """Why ``value`` (study unit) is below the schema's bound of ``key``, or None (a ratio
        is left to :func:`point_config`)."""
        if self.relative_to is not None:
            return None
        schema_key = self.key.replace(_LOOP_ESTIMATOR, "estimator.", 1)
        if value / self.scale > physical_bounds(schema_key)[0]:
            return None
        return bound_problem(schema_key, value / self.scale)


GAINS: dict[str, Parameter] = {
    "tilt_gain_per_s": Parameter("controller.tilt_gain_per_s"),
    "max_tilt_rate_deg_s": Parameter("controller.max_tilt_rate_deg_s"),
    "force_gain_m_per_Ns": Parameter("controller.force_gain_m_per_Ns"),
    "forgetting_time_s": Parameter("closed_loop.estimator.forgetting_time_s"),
    "ready_min_turns": Parameter("closed_loop.estimator.ready_min_turns"),
    "admittance_gain": Parameter("controller.admittance_gain"),
    "admittance_filter_s": Parameter("controller.admittance_filter_s"),
    "max_acceleration_rad_s2": Parameter("smoothing.max_acceleration_rad_s2"),
    "max_jerk_rad_s3": Parameter("smoothing.max_jerk_rad_s3"),
}

SCENARIO: dict[str, Parameter] = {
    "misalignment_deg": Parameter("world.misalignment_deg"),
    "direction_deg": Parameter("world.misalignment_direction_deg"),
    "offset_x_mm": Parameter("world.offset", index=0, scale=1e3),
    "offset_y_mm": Parameter("world.offset", index=1, scale=1e3),
    # The controller's belief of the contact stiffness over the world's.
    "k_factor": Parameter("contact.k", relative_to="world.contact.k"),
    "torque_bias_x_Nm": Parameter("world.sensor.bias", index=3),
    "torque_bias_y_Nm": Parameter("world.sensor.bias", index=4),
    "coulomb_Nm": Parameter("world.valve.coulomb_Nm"),
    "seed": Parameter("world.seed"),
}

# Every parameter, in the column order of results (controller, gains, scenario).
PARAMETERS: dict[str, Parameter] = {"controller": Parameter("controller.mode"), **GAINS, **SCENARIO}


def base_point(base: AlignConfig) -> dict[str, Any]:
    """Every parameter's value in ``base``: the values of a point that sets none."""
    return {name: parameter.read(base) for name, parameter in PARAMETERS.items()}


def complete_point(point: Point, base: AlignConfig, defaults: Point | None = None) -> Point:
    """``point`` with every missing parameter at its value in ``base`` (``defaults``: its
    :func:`base_point`, if the caller has it); unknown names are an error."""
    if unknown := sorted(set(point) - set(PARAMETERS)):
        raise ValueError(f"unknown study parameter(s) {unknown}; known: {', '.join(PARAMETERS)}")
    full = {**(base_point(base) if defaults is None else defaults), **point}
    if full["controller"] not in CONTROLLER_MODES:
        origin = "" if "controller" in point else " (the base configuration's controller.mode)"
        raise ValueError(
            f"controller must be one of {CONTROLLER_MODES}; got {full['controller']!r}{origin}"
        )
    full["seed"] = int(full["seed"])
    return full


def point_overrides(point: Point, base: AlignConfig, defaults: Point | None = None) -> dict:
    """The dotted configuration keys ``point`` changes in ``base``, with their values."""
    params = {k: v for k, v in point.items() if k != "point_id"}
    defaults = base_point(base) if defaults is None else defaults
    complete_point(params, base, defaults)  # unknown names, a controller of no study: errors
    overrides: dict[str, Any] = {}
    for name, value in params.items():
        PARAMETERS[name].write(value, base, overrides, current=defaults[name])
    return overrides


def point_config(point: Point, base: AlignConfig, defaults: Point | None = None) -> AlignConfig:
    """The configuration ``point`` simulates, validated as a whole (ConfigError names a key)."""
    return base.overlay(point_overrides(point, base, defaults))
