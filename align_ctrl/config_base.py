"""What every section of the schema shares: strict types, vector shapes and component bounds,
the error type, and the physical bounds that are not one key's."""

from __future__ import annotations

import math
import types
import typing
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from align_ctrl.constants import SENSOR_REPORTS

MODES = ("estimator", "admittance", "adaptive", "open-loop")  # [controller] mode
SENSING_SOURCES = ("valve", "wrist", "joints")  # [sensing] source (align_ctrl/sensing.py)

# Physical bounds that are not one key's (docs/configuration.md, "Physical bounds").
RADIUS_RATIO_MAX = 1.5  # r_G and r_V of a grasp are within this factor of each other
TURN_RATE_MAX_RAD_S = math.radians(70.0)  # |turn rate|: joint 7's hard limit (Gen3, 70°/s)
OFFSET_MAX_M = 0.02  # |component| of a grasp offset p_G: inside the smallest valve's rim

Reports = Literal[SENSOR_REPORTS]  # type: ignore[valid-type]
Vector3 = tuple[float, float, float]
Wrench = tuple[float, float, float, float, float, float]  # [fx, fy, fz, tx, ty, tz]
PerJoint = tuple[float, float, float, float, float, float, float]  # joints 1..7

# What the components of a fixed-length vector are, by length (a name with "rpy": angles).
_COMPONENTS = {3: " [x, y, z]", 6: " [fx, fy, fz, tx, ty, tz]", 7: " (joints 1..7)"}


def reports_field(whose: str) -> Any:
    """The key of how ``whose`` signs its samples (default: ATI's documented convention)."""
    return Field(
        SENSOR_REPORTS[0],
        description=f"-, how {whose} signs its samples: applied_to_tool_side (ATI's documented"
        " convention, the Net F/T's: the load applied to the tool side) or exerted_by_tool_side"
        " (its negative)",
    )


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the field and the fix."""


def _type_problem(annotation: Any, value: Any, shape: str) -> str | None:
    """Why ``value`` is not of the key's type read strictly (no boolean or string as a number, no
    fraction as a count; vectors by length, then item by item), or ``None``."""
    if annotation is bool:
        return None if isinstance(value, bool) else f"must be true or false, not {value!r}"
    if annotation in (float, int):
        if isinstance(value, bool):
            return f"must be a number, not the boolean {str(value).lower()}"
        if isinstance(value, str | bytes):
            return f"must be a number, not the string {value!r}: write it without quotes"
        if annotation is int and isinstance(value, float):
            return f"must be a whole number (an integer such as 4), not {value!r}"
        return None
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return None
        options = [arg for arg in args if arg is not type(None)]
        return _type_problem(options[0], value, shape) if len(options) == 1 else None
    if origin in (tuple, list) and isinstance(value, list | tuple):
        repeated = origin is list or (len(args) == 2 and args[1] is Ellipsis)
        if not repeated and len(value) != len(args):
            return f"needs exactly {len(args)} values{shape}, not {len(value)}"
        for index, item in enumerate(value):
            if problem := _type_problem(args[0] if repeated else args[index], item, ""):
                return f"item {index + 1}: {problem}"
    return None


def _shape(name: str, annotation: Any, description: str | None) -> str:
    """``" [x, y, z] in m"``: the components and unit of a vector key, for its messages."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if len(args) == 1:  # an optional vector
        args = list(typing.get_args(args[0]))
    unit = (description or "-").split(",")[0]
    what = " [roll, pitch, yaw]" if "rpy" in name else _COMPONENTS.get(len(args), "")
    return what + ("" if unit == "-" else f" in {unit}")


class Strict(BaseModel):
    """A section: unknown keys refused, frozen, numbers finite, types read strictly; each key
    described by its attribute docstring (its unit first, ``-`` for none)."""

    model_config = ConfigDict(
        extra="forbid", frozen=True, allow_inf_nan=False, use_attribute_docstrings=True
    )

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        # A key's description is its attribute docstring, on one line (default.toml's comment).
        for field in cls.model_fields.values():
            if field.description:
                field.description = " ".join(field.description.split())

    # Inclusive bounds on every component of a vector key: {field name: (low, high)}.
    component_bounds: typing.ClassVar[dict[str, tuple[float, float]]] = {}

    @field_validator("*", mode="before")
    @classmethod
    def _strict_types(cls, value: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields[info.field_name]
        shape = _shape(info.field_name, field.annotation, field.description)
        if problem := _type_problem(field.annotation, value, shape):
            raise ValueError(problem)
        return value

    @field_validator("*")
    @classmethod
    def _components_within_bounds(cls, value: Any, info: ValidationInfo) -> Any:
        bounds = cls.component_bounds.get(info.field_name)
        if bounds is not None and isinstance(value, tuple | list):
            low, high = bounds
            if outside := [v for v in value if not low <= v <= high]:
                raise ValueError(
                    f"every component must be within [{low:g}, {high:g}] (the key's unit);"
                    f" {outside[0]!r} is not"
                )
        return value
