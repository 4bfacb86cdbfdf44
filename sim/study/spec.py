"""What a gain study computes: a :class:`StudySpec` read from TOML, expanded into points.

``config/study.toml`` is the commented template of a study file. A point is an overlay on
the base configuration (:func:`base_config`) completed with the base's values; its
``point_id`` hashes the values with the base's digest, so a rerun recognises the points it
has and the spec hash that guards a results folder refuses another base.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from align_ctrl.config import AlignConfig, ConfigError, load_config, read_toml
from sim.study.params import (
    CONTROLLER_MODES,
    GAINS,
    PARAMETERS,
    SCENARIO,
    Point,
    base_point,
    complete_point,
    point_config,
)

GAIN_NAMES: tuple[str, ...] = ("controller", *GAINS)
SCENARIO_NAMES: tuple[str, ...] = tuple(SCENARIO)
# Column order of the parameters everywhere (CSV, reports): controller, gains, scenario.
PARAMETER_NAMES: tuple[str, ...] = (*GAIN_NAMES, *SCENARIO_NAMES)
MAX_POINTS = 1_000_000  # more than this is almost surely a typo in a grid
# Simulated valve turns of a whole study (points × turns per episode): more is a typo.
MAX_POINT_TURNS = 1_000_000
DEFAULT_CHUNK_SIZE = {"reduced": 100, "full": 1}


def _check_value(table: str, name: str, value: Any) -> Any:
    """One value of ``name`` under ``[table]``, normalised; ValueError says the fix."""
    where = f"{table}.{name}"
    if name == "controller":
        if value not in CONTROLLER_MODES:
            raise ValueError(
                f"{where}: {value!r} is not a controller; use one of {CONTROLLER_MODES}"
            )
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{where}: {value!r} is not a number; write it without quotes")
    if name == "seed":
        if not isinstance(value, int) or value < 0:
            raise ValueError(f"{where}: {value!r}: a noise seed is an integer >= 0")
        return int(value)
    if not math.isfinite(value):
        raise ValueError(f"{where}: {value!r}: must be a finite number")
    if problem := PARAMETERS[name].low_problem(value):
        raise ValueError(f"{where}: {problem}")
    return _real(value)


def _check_names(table: str, names: list[str], allowed: tuple[str, ...]) -> None:
    for name in names:
        if name in allowed:
            continue
        if table != "scenarios" and name in SCENARIO:
            raise ValueError(f"{table}.{name} is a scenario parameter: move it to [scenarios]")
        if table == "scenarios" and name in GAIN_NAMES:
            raise ValueError(f"scenarios.{name} is a gain: move it to [grid] or [random]")
        close = difflib.get_close_matches(name, allowed, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(
            f"{table}.{name}: unknown parameter.{hint} Known here: {', '.join(allowed)}"
            " (sim/study/params.py)"
        )


def _check_table(table: str, values: dict[str, Any], allowed: tuple[str, ...]) -> dict:
    """A [grid] or [scenarios] table: name -> non-empty list of distinct, valid values."""
    _check_names(table, list(values), allowed)
    out = {}
    for name, items in values.items():
        if not isinstance(items, list):
            raise ValueError(f"{table}.{name}: give a list of values, e.g. {name} = [{items!r}]")
        if not items:
            raise ValueError(f"{table}.{name}: the list is empty; give at least one value")
        checked = [_check_value(table, name, item) for item in items]
        if twice := [item for i, item in enumerate(checked) if item in checked[:i]]:
            raise ValueError(f"{table}.{name}: {twice[0]!r} is listed twice; list each value once")
        out[name] = checked
    return out


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class StudySection(_Strict):
    """``[study]``: what runs, where it is simulated, and how it is split into tasks."""

    name: str = Field(min_length=1, max_length=80)  # folder-safe
    # "reduced": sim/study/reduced.py (vectorised); "full": sim/closed_loop.py
    path: Literal["reduced", "full"] = "reduced"
    turns: float = Field(1.0, gt=0, le=20)  # valve turns per episode
    # Seeds [random] and every point's noise unless [scenarios] sets seed (None: world.seed).
    seed: int | None = Field(None, ge=0)
    chunk_size: int | None = Field(None, ge=1, le=100_000)  # points per task (None: 100 / 1)
    # The base configuration TOML file, relative to the study file (None: embedded defaults).
    config: str | None = Field(None, min_length=1)

    @field_validator("name")
    @classmethod
    def _folder_safe(cls, value: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", value):
            raise ValueError(
                f"{value!r}: use letters, digits, '.', '_' and '-' only (it names a folder)"
            )
        return value

    @property
    def points_per_chunk(self) -> int:
        return self.chunk_size or DEFAULT_CHUNK_SIZE[self.path]


class Range(_Strict):
    """One ``[random]`` parameter: uniform in [low, high), or log-uniform with ``log = true``."""

    low: float
    high: float
    log: bool = False

    def at(self, u: float) -> float:
        """The value at ``u`` in [0, 1), to 10 digits: readable CSV, exact round trip."""
        low, high = (math.log(self.low), math.log(self.high)) if self.log else (self.low, self.high)
        value = low + u * (high - low)
        return float(f"{math.exp(value) if self.log else value:.10g}")

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be below high ({self.high})")
        if self.log and not self.low > 0:
            raise ValueError(f"log = true needs low > 0 (got {self.low}); or set log = false")
        return self


class RandomSection(_Strict):
    """``[random]``: ``n`` seeded samples over per-parameter ranges (gains only)."""

    n: int = Field(ge=1, le=MAX_POINTS)  # number of samples
    ranges: dict[str, Range]  # gain -> {low, high, log}

    @model_validator(mode="before")
    @classmethod
    def _split(cls, data: Any) -> Any:
        # In TOML the ranges sit next to n.
        if isinstance(data, dict) and "ranges" not in data:
            data = dict(data)
            n = data.pop("n", None)
            return {"n": n, "ranges": data} if n is not None else {"ranges": data}
        return data

    @field_validator("ranges")
    @classmethod
    def _names(cls, value: dict[str, Range]) -> dict[str, Range]:
        if not value:
            raise ValueError("give at least one range, e.g. tilt_gain_per_s = {low = 1, high = 8}")
        if "controller" in value:
            raise ValueError("random.controller: a controller is not a range; list it in [grid]")
        _check_names("random", list(value), tuple(GAINS))
        for name, rng in value.items():
            if problem := PARAMETERS[name].low_problem(rng.low):
                raise ValueError(f"random.{name}.low: {problem}")
        return value


class StudySpec(_Strict):
    """A whole study: ``[study]``, gain sets from ``[grid]`` × ``[random]``, × ``[scenarios]``."""

    study: StudySection
    grid: dict[str, list[Any]] = Field(default_factory=dict)  # gain -> values
    random: RandomSection | None = None
    scenarios: dict[str, list[Any]] = Field(default_factory=dict)  # scenario parameter -> values

    @field_validator("grid", "scenarios")
    @classmethod
    def _tables(cls, value: dict[str, list[Any]], info: Any) -> dict[str, list[Any]]:
        allowed = GAIN_NAMES if info.field_name == "grid" else SCENARIO_NAMES
        return _check_table(info.field_name, value, allowed)

    @model_validator(mode="after")
    def _consistent(self) -> StudySpec:
        ranges = self.random.ranges if self.random is not None else {}
        if both := sorted(set(self.grid) & set(ranges)):
            raise ValueError(
                f"grid.{both[0]} is also in [random]; keep each gain in one of the two tables"
            )
        n = self.count_points()
        if n > MAX_POINTS:
            raise ValueError(
                f"the study has {n:,} points (more than {MAX_POINTS:,}); shorten the lists in"
                " [grid]/[scenarios] or lower random.n"
            )
        if n * self.study.turns > MAX_POINT_TURNS:
            raise ValueError(
                f"the study has {n:,} points of study.turns = {self.study.turns:g}:"
                f" {n * self.study.turns:,.0f} simulated turns (more than {MAX_POINT_TURNS:,});"
                " shorten the lists in [grid]/[scenarios], lower random.n or study.turns"
            )
        return self

    def count_points(self) -> int:
        """Number of points :func:`expand_points` will return."""
        n = math.prod(len(v) for v in self.grid.values())
        n *= self.random.n if self.random is not None else 1
        return n * math.prod(len(v) for v in self.scenarios.values())


_FIXES = {
    "extra_forbidden": " Fix: remove it or check its spelling against config/study.toml.",
    "missing": " Fix: add it (see config/study.toml).",
    "value_error": "",  # our own messages already say what to do
}


def _describe(error: ValidationError, source: str) -> str:
    lines = [f"invalid study specification in {source}:"]
    for item in error.errors():
        where = ".".join(str(part) for part in item["loc"] if part != "ranges") or "(top level)"
        message = item["msg"].removeprefix("Value error, ")
        fix = _FIXES.get(item["type"], " Fix: see the commented value in config/study.toml.")
        got = f" (got {item['input']!r})" if item["type"] not in ("missing", "value_error") else ""
        if not message.startswith(("grid.", "random.", "scenarios.")):  # else it names the field
            message = f"{where}: {message}"
        lines.append(f"  {message}{got}.{fix}")
    return "\n".join(lines)


def parse_spec(data: dict[str, Any], source: str = "<dict>") -> StudySpec:
    """Validate a mapping read from TOML; :class:`ConfigError` names each bad field."""
    try:
        return StudySpec.model_validate(data)
    except ValidationError as error:
        raise ConfigError(_describe(error, source)) from None


def load_spec(path: str | Path) -> StudySpec:
    """Read and validate a study TOML file."""
    path = Path(path)
    return parse_spec(read_toml(path, kind="study file", template="config/study.toml"), str(path))


def base_config(
    spec: StudySpec, study_file: str | Path | None = None, overrides: dict | None = None
) -> AlignConfig:
    """``[study] config`` (relative to ``study_file``'s folder, else the current directory) or
    the embedded defaults, with ``overrides`` (dotted keys, ``--set``) on top."""
    path: Path | None = None
    if spec.study.config is not None:
        path = Path(spec.study.config)
        if not path.is_absolute() and study_file is not None:
            path = Path(study_file).parent / path
    try:
        return load_config(path, overrides)
    except ConfigError as error:
        if path is None:
            raise
        where = f"study.config = {spec.study.config!r}"
        raise ConfigError(f"{where} (the base configuration, {path}): {error}") from None


def json_sha256(body: Any, default: Any = None) -> str:
    """SHA-256 (hex) of ``body`` as compact JSON, keys sorted (``default``: as json.dumps)."""
    text = json.dumps(body, separators=(",", ":"), sort_keys=True, default=default)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def config_digest(config: AlignConfig) -> str:
    """SHA-256 (hex) of the whole configuration as canonical JSON: folded into point ids."""
    return json_sha256(config.model_dump(mode="json"))


def study_seed(spec: StudySpec, base: AlignConfig) -> int:
    """``[study] seed``, else the base's ``world.seed``: seeds [random] and unlisted noise."""
    return spec.study.seed if spec.study.seed is not None else base.world.seed


def _canonical(point: dict[str, Any], base: AlignConfig, defaults: dict[str, Any]) -> dict:
    """``point`` completed from ``base`` (``defaults``: its base_point) and normalised."""
    full = complete_point(point, base, defaults)
    kinds = {"controller": str, "seed": int}
    return {name: kinds.get(name, _real)(full[name]) for name in PARAMETER_NAMES}


def _real(value: Any) -> float:
    return float(value) + 0.0  # + 0.0: -0.0 → 0.0, so both hash alike


def _hash_point(params: dict[str, Any], base_digest: str) -> str:
    return json_sha256([base_digest, sorted(params.items())])[:16]


def point_id(point: dict[str, Any], base: AlignConfig) -> str:
    """16 hex digits of SHA-256 over the completed parameters and ``base``'s digest; a
    ``point_id`` key in ``point`` is ignored."""
    params = _canonical({k: v for k, v in point.items() if k != "point_id"}, base, base_point(base))
    return _hash_point(params, config_digest(base))


def _uniform(seed: int, name: str, index: int) -> float:
    """A number in [0, 1) fixed by (seed, name, index): from a hash, so samples do not change
    with numpy, the machine or a larger ``n``."""
    digest = hashlib.sha256(f"align-ctrl-study/{seed}/{name}/{index}".encode()).digest()
    return int.from_bytes(digest[:7], "big") / float(1 << 56)


def _random_sets(section: RandomSection, seed: int) -> list[dict[str, float]]:
    names = sorted(section.ranges)
    return [
        {n: section.ranges[n].at(_uniform(seed, n, i)) for n in names} for i in range(section.n)
    ]


def grid_product(table: dict[str, list[Any]]) -> list[dict[str, Any]]:
    names = list(table)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*table.values())]


def _check_in_schema(where: str, point: dict[str, Any], base: AlignConfig) -> None:
    """``point`` on ``base`` must be a valid configuration."""
    try:
        point_config(point, base)
    except ConfigError as error:
        detail = " ".join(line.strip() for line in str(error).splitlines()[1:])
        raise ConfigError(
            f"invalid study specification: {where} gives an invalid configuration: {detail}"
        ) from None


def check_values(spec: StudySpec, base: AlignConfig) -> None:
    """Every listed value and [random] bound against the configuration schema, once: a bad
    value is a bad study file, not a failed point."""
    for table, values in (("grid", spec.grid), ("scenarios", spec.scenarios)):
        for name, items in values.items():
            for item in items:
                _check_in_schema(f"{table}.{name} = {item!r}", {name: item}, base)
    if spec.random is not None:
        for name, rng in spec.random.ranges.items():
            for bound, value in (("low", rng.low), ("high", rng.high)):
                _check_in_schema(f"random.{name}.{bound} = {value!r}", {name: value}, base)


def expand_points(spec: StudySpec, base: AlignConfig) -> list[dict[str, Any]]:
    """All points on ``base``, gain sets outermost, each ``{"point_id", <every parameter>}``.

    Without ``seed`` in [scenarios] every point gets :func:`study_seed` (common random numbers).
    Raises :class:`ConfigError` for a value outside its key's range or two equal points.
    """
    check_values(spec, base)
    seed = study_seed(spec, base)
    defaults, digest = base_point(base), config_digest(base)
    gain_sets = grid_product(spec.grid)
    if spec.random is not None:
        samples = _random_sets(spec.random, seed)
        gain_sets = [{**g, **s} for g in gain_sets for s in samples]
    scenarios = grid_product(spec.scenarios)
    points, seen = [], {}
    for gains, scenario in itertools.product(gain_sets, scenarios):
        params = _canonical({"seed": seed, **gains, **scenario}, base, defaults)
        pid = _hash_point(params, digest)
        if pid in seen:
            raise ConfigError(
                f"points {seen[pid]} and {len(points)} of the study are the same simulation"
                f" ({params}); remove the duplicate values"
            )
        seen[pid] = len(points)
        points.append({"point_id": pid, **params})
    return points


def spec_hash(spec: StudySpec, base: AlignConfig, points: list[Point] | None = None) -> str:
    """Hash of what a study's results depend on: path, turns, base digest, the set of point
    ids (``points``: from :func:`expand_points`, if the caller has them); not name or
    chunk_size."""
    points = expand_points(spec, base) if points is None else points
    body = {
        "path": spec.study.path,
        "turns": float(spec.study.turns),
        "base_config": config_digest(base),
        "point_ids": sorted(p["point_id"] for p in points),
    }
    return json_sha256(body)
