"""Validated configuration: pydantic models over TOML files in ``config/``.

The defaults below are the paper's values; ``config/default.toml`` spells the same values out
for users to copy and edit (a test keeps the two equal). Units are SI, as everywhere inside
the package; a key that is not SI says so in its name (``*_deg``).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from align_ctrl.model import ValveContact

__all__ = ["AlignConfig", "ConfigError", "ContactConfig", "load_config", "parse_config"]


class ConfigError(ValueError):
    """A configuration file or value is invalid; the message names the field and the fix."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ContactConfig(_Strict):
    """The two-spring contact model of paper Sec. II (values of Fig. 3)."""

    k: float = Field(1.0e4, gt=0, description="contact spring stiffness, N/m")
    r_gripper: float = Field(0.045, gt=0, description="finger contact radius r_G, m")
    r_valve: float = Field(0.043, gt=0, description="valve contact radius r_V, m")
    offset: tuple[float, float, float] = Field(
        (0.005, 0.005, 0.005), description="gripper centre p_G in the valve frame, m"
    )

    @field_validator("offset", mode="before")
    @classmethod
    def _three_components(cls, value: Any) -> Any:
        if isinstance(value, list | tuple) and len(value) != 3:
            raise ValueError(f"needs exactly 3 values [d1, d2, d3] in m, not {len(value)}")
        return value

    def to_model(self) -> ValveContact:
        """The :class:`ValveContact` these values describe."""
        return ValveContact(
            k=self.k, r_gripper=self.r_gripper, r_valve=self.r_valve, offset=self.offset
        )


class AlignConfig(_Strict):
    """Top-level configuration. Sections are added as capabilities land."""

    contact: ContactConfig = ContactConfig()


def _describe(error: ValidationError, source: str) -> str:
    lines = [f"invalid configuration in {source}:"]
    for item in error.errors():
        loc = ".".join(str(part) for part in item["loc"]) or "(top level)"
        got = item.get("input")
        hint = ""
        if item["type"] == "extra_forbidden":
            hint = " Fix: remove it or check its spelling against config/default.toml."
        else:
            hint = " Fix: see the commented value in config/default.toml."
        lines.append(f"  {loc}: {item['msg']} (got {got!r}).{hint}")
    return "\n".join(lines)


def parse_config(data: dict[str, Any], source: str = "<dict>") -> AlignConfig:
    """Validate a mapping (as read from TOML) into an :class:`AlignConfig`."""
    try:
        return AlignConfig.model_validate(data)
    except ValidationError as error:
        raise ConfigError(_describe(error, source)) from None


def load_config(path: str | Path | None = None) -> AlignConfig:
    """Load and validate a TOML configuration file; ``None`` gives the embedded defaults."""
    if path is None:
        return AlignConfig()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"configuration file {path} does not exist. Fix: pass an existing TOML file "
            "(config/default.toml is a template)."
        ) from None
    except OSError as error:
        raise ConfigError(f"cannot read configuration file {path}: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path} is not valid TOML: {error}") from None
    return parse_config(data, source=str(path))
