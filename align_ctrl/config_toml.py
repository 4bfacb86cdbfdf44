"""The configuration as a commented TOML file (``align-ctrl config show --toml`` and
``config/default.toml``): each key with its value, and its description and bounds as comment."""

from __future__ import annotations

import textwrap
from typing import Any

import tomli_w
from pydantic import BaseModel

from align_ctrl.config import AlignConfig, EstimatorConfig, interval

_HEADER = """\
# align-ctrl configuration: the embedded defaults, spelled out (generated from the schema in
# align_ctrl/config_*.py by `align-ctrl config show --toml`; a test keeps them equal).
# Copy this file, edit what you need and pass it with --config FILE; `align-ctrl config show
# --config FILE` tells where each value comes from. Each comment starts with the key's unit
# (- for none) and ends with its bounds when it has an upper one. Units are SI (m, N, N·m, rad,
# s) unless a key ends in _deg.
"""


def _toml_value(value: Any) -> str:
    if isinstance(value, list | tuple):
        items = [_toml_value(item) for item in value]
        if value and isinstance(value[0], list | tuple):  # a table of rows: one row a line
            return "[\n" + "".join(f"    {item},\n" for item in items) + "]"
        return "[" + ", ".join(items) + "]"
    return tomli_w.dumps({"v": value}).removeprefix("v = ").removesuffix("\n")  # a scalar


def _toml_line(key: str, value: Any, comment: str) -> str:
    if value is None:
        return f"# {key} = ...".ljust(32) + f"  # {comment} (not set)"
    first, *rest = f"{key} = {_toml_value(value)}".split("\n")  # rest: a multi-line array's
    return "\n".join([first.ljust(32) + f"  # {comment}", *rest])


def _toml_section(model: BaseModel, name: str, lines: list[str]) -> None:
    doc = " ".join((type(model).__doc__ or "").strip().split("\n\n")[0].split())
    lines += ["", f"[{name}]"] + [f"# {line}" for line in textwrap.wrap(doc, 92)]
    later: list[tuple[str, Any, str]] = []
    for key, info in type(model).model_fields.items():
        value = getattr(model, key)
        comment = info.description or ""
        if isinstance(value, BaseModel | dict):
            later.append((key, value, comment))
        else:
            bounds = interval(f"{name}.{key}")  # with an upper one, in the comment
            note = "" if bounds.endswith("inf]") else f" (bounds {bounds})"
            lines.append(_toml_line(key, value, comment + note))
    for key, value, comment in later:
        if isinstance(value, BaseModel):
            _toml_section(value, f"{name}.{key}", lines)
        else:
            lines += ["", f"[{name}.{key}]", f"# {comment}"]
            keys_of = _TABLE_KEYS.get(f"{name}.{key}")
            for sub, item in value.items():
                doc = keys_of.model_fields[sub].description if keys_of else "-, driver option"
                lines.append(_toml_line(sub, item, doc))


# Tables of free keys whose keys are those of a model (their comments come from it).
_TABLE_KEYS: dict[str, type[BaseModel]] = {"closed_loop.estimator": EstimatorConfig}


def to_toml(config: AlignConfig) -> str:
    """``config`` as a commented TOML file that :func:`load_config` reads back equal."""
    lines = [_HEADER.rstrip("\n")]
    for name in type(config).model_fields:
        _toml_section(getattr(config, name), name, lines)
    return "\n".join(lines) + "\n"
