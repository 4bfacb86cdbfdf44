"""Reading a configuration: bounded TOML files, ``--set`` overrides, the calibration file,
and where each effective value came from."""

from __future__ import annotations

import os
import re
import stat
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from align_ctrl.config_base import ConfigError
from align_ctrl.config_beliefs import KinematicCalibrationConfig
from align_ctrl.config_schema import AlignConfig, describe, parse_config, set_dotted

__all__ = [
    "MAX_FILE_BYTES",
    "MAX_NESTING",
    "config_sources",
    "flatten",
    "load_config",
    "parse_override",
    "read_kinematic_calibration",
    "read_toml",
]

MAX_FILE_BYTES = 1 << 20  # a configuration file is at most 1 MiB (default.toml: ~20 kB)
MAX_NESTING = 8  # tables and arrays nested at most this deep (the schema needs 5)


def read_toml(
    path: Path, kind: str = "configuration file", template: str = "config/default.toml"
) -> dict[str, Any]:
    """The table of a TOML file; a :class:`ConfigError` that says what to fix if it is
    missing, unreadable or not TOML (``kind`` and ``template`` name the file in the messages).

    Whatever the file is, this ends: at most :data:`MAX_FILE_BYTES` are read (``/dev/zero``
    is "larger than 1 MiB", not 2.4 GB of memory), the text must be UTF-8 (a BOM is
    accepted), and tables and arrays nest at most :data:`MAX_NESTING` deep.
    """
    path = Path(path)
    fix = f"Fix: pass a TOML file ({template} is a template)."
    try:
        with open(path, "rb") as file:
            if stat.S_ISDIR(os.fstat(file.fileno()).st_mode):
                raise IsADirectoryError(path)
            raw = file.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(
            f"{kind} {path} does not exist. Fix: pass an existing TOML file "
            f"({template} is a template)."
        ) from None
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
    except RecursionError:
        raise ConfigError(
            f"{path}: tables or arrays nested too deeply to read (at most {MAX_NESTING}"
            " levels; no key of the schema nests more than 5). Fix: flatten them."
        ) from None
    where = _too_deep(data)
    if where is not None:
        raise ConfigError(
            f"{path}: {where} is nested deeper than {MAX_NESTING} levels; no key of the schema"
            " is. Fix: remove it or check it against config/default.toml."
        )
    return data


def _at_line(text: str, error: tomllib.TOMLDecodeError) -> str:
    """``"; line 3 reads 'k = 2.0'"``: the line a TOML error points at (a duplicate key's
    message names no key)."""
    found = re.search(r"at line (\d+)", str(error))
    lines = text.splitlines()
    if found is None or not 1 <= int(found.group(1)) <= len(lines):
        return ""
    line = lines[int(found.group(1)) - 1].strip()
    line = line if len(line) <= 60 else line[:57] + "..."
    return f"; line {found.group(1)} reads {line!r}"


def _too_deep(data: Any) -> str | None:
    """The dotted path of the first value nested deeper than :data:`MAX_NESTING` (tables
    and arrays both count), walked without recursion; ``None`` if there is none."""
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
    """The ``[robot.calibration]`` table of a TOML file (as ``calibrate`` writes it),
    validated (:func:`align_ctrl.configure.load_kinematic_calibration` gives its
    ``KinematicCalibration``)."""
    path = Path(path)
    data = read_toml(
        path,
        kind="calibration file (robot.calibration_file)",
        template="config/calibration_table2.toml",
    )
    table = data.get("robot", {}).get("calibration")
    if table is None:
        raise ConfigError(
            f"{path} has no [robot.calibration] table. Fix: write it with"
            " `align-ctrl calibrate kinematics` or copy config/calibration_table2.toml."
        )
    known = set(KinematicCalibrationConfig.model_fields)
    core = {key: value for key, value in table.items() if key in known}
    try:
        return KinematicCalibrationConfig.model_validate(core)
    except ValidationError as error:
        raise ConfigError(describe(error, f"{path} [robot.calibration]")) from None


def parse_override(text: str) -> tuple[str, Any]:
    """``"section.key=value"`` → (dotted key, value); the value is read as TOML (numbers,
    booleans, arrays, quoted strings), a bare word as a string."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: write KEY=VALUE, e.g. controller.tilt_gain_per_s=2.5")
    if not all(part.strip() for part in key.split(".")):
        raise ConfigError(
            f"--set {text!r}: the key {key!r} has an empty part. Fix: SECTION.KEY=VALUE, e.g."
            " controller.tilt_gain_per_s=2.5"
        )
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
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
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
    # A calibration file is read here, so a loaded configuration carries it inline (with a
    # calibration table too, RobotConfig refuses the two).
    if isinstance(calib_file, str) and "calibration" not in robot:
        calib_path = Path(calib_file)
        if not calib_path.is_absolute():
            calib_path = path.parent / calib_path
        calibration = read_kinematic_calibration(calib_path)
        robot = {k: v for k, v in robot.items() if k != "calibration_file"}
        robot["calibration"] = calibration.model_dump()
        data = {**data, "robot": robot}
    return data


def load_config(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> AlignConfig:
    """The configuration of a TOML file (``None``: the embedded defaults) with ``overrides``
    (dotted keys → values, from the command line) on top; validated as a whole.

    A ``robot.calibration_file`` is resolved relative to the configuration file, read and
    validated here, so a loaded configuration always carries its calibration inline.
    """
    data: dict[str, Any] = {} if path is None else _file_data(Path(path))
    source = "the embedded defaults" if path is None else str(path)
    if overrides:
        flags: dict[str, Any] = {}
        for key, value in overrides.items():
            set_dotted(flags, key, value)
        data = _merge(data, flags)
        source += " with the command-line overrides"
    return parse_config(data, source=source)


def config_sources(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None
) -> list[tuple[str, Any, str]]:
    """(dotted key, effective value, where it came from: ``default``, ``file`` or ``flag``)
    for every key of the effective configuration, in schema order."""
    config = load_config(path, overrides)
    file_keys = set() if path is None else {key for key, _ in flatten(_file_data(Path(path)))}
    flag_keys = set(overrides or {})

    def origin(key: str) -> str:
        def covered(keys: set[str]) -> bool:
            return any(key == k or key.startswith(k + ".") or k.startswith(key + ".") for k in keys)

        if covered(flag_keys):
            return "flag"
        if covered(file_keys):
            return "file"
        return "default"

    return [(key, value, origin(key)) for key, value in flatten(config.model_dump())]
