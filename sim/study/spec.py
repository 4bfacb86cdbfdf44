"""What a gain study computes: a :class:`StudySpec` read from TOML, expanded into points.

A study file has four tables (``config/study.toml`` is the commented template)::

    [study]
    name = "tilt-gains"     # names the default output folder, studies/<name>
    path = "reduced"        # "reduced": sim/study/reduced.py, vectorised; "full": the full stack
    turns = 1.0             # valve turns per episode (10 s each)
    seed = 0                # seeds [random] sampling; the noise seed unless [scenarios] sets it
    chunk_size = 100        # points per task (default: 100 reduced, 1 full)
    config = "lab.toml"     # the base configuration, relative to this file (default: embedded)

    [grid]                  # gains: cartesian product of the listed values
    tilt_gain_per_s = [1.0, 3.0]
    controller = ["estimator"]

    [random]                # gains: n seeded samples, crossed with the [grid] product
    n = 50
    force_gain_m_per_Ns = {low = 5e-5, high = 8e-4, log = true}

    [scenarios]             # the world: cartesian product, crossed with every gain set
    misalignment_deg = [2.0, 8.0]

Gains are the names of :data:`sim.study.params.GAINS` plus ``controller``; scenario parameters
are :data:`sim.study.params.SCENARIO`; each is a key of the configuration. A point is an
overlay on the study's *base configuration* (:func:`base_config`: ``[study] config`` and the
command line's ``--set`` on top of the embedded defaults): parameters a study does not list
keep the base configuration's values, and every key that is no study parameter (the
controller's posture gain, the sensor noise, …) is the base's.

Every point is *complete* (all parameters, the base's values filled in) and carries a
``point_id``: the first 16 hex digits of the SHA-256 of its parameters as canonical JSON
(sorted names, floats by ``repr``) together with the digest of the whole base configuration
(:func:`config_digest`). It depends on the values only — not on the order of the tables, on
``1`` vs ``1.0``, on the machine or on the run — so a rerun recognises the points it already
has. Any change of the base configuration (a ``--set``, another ``[study] config``, or a new
embedded default) changes every id, which is right: they are different simulations. The
spec hash that guards a results folder (:func:`spec_hash`) holds the base digest too, so a
rerun with another base configuration into the same folder is refused, not resumed.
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
    base_point,
    complete_point,
    point_config,
)

__all__ = [
    "GAIN_NAMES",
    "MAX_POINTS",
    "MAX_POINT_TURNS",
    "PARAMETER_NAMES",
    "SCENARIO_NAMES",
    "RandomSection",
    "Range",
    "StudySection",
    "StudySpec",
    "base_config",
    "check_values",
    "config_digest",
    "expand_points",
    "load_spec",
    "parse_spec",
    "point_id",
    "spec_hash",
    "study_seed",
]

GAIN_NAMES: tuple[str, ...] = ("controller", *GAINS)
SCENARIO_NAMES: tuple[str, ...] = tuple(SCENARIO)
# Column order of the parameters everywhere (CSV, reports): controller, gains, scenario.
PARAMETER_NAMES: tuple[str, ...] = (*GAIN_NAMES, *SCENARIO_NAMES)
MAX_POINTS = 1_000_000  # more than this is almost surely a typo in a grid
# Simulated valve turns of a whole study (points × turns per episode): more is a typo.
MAX_POINT_TURNS = 1_000_000
DEFAULT_CHUNK_SIZE = {"reduced": 100, "full": 1}


def _suggest(name: str, known: tuple[str, ...]) -> str:
    close = difflib.get_close_matches(name, known, n=1)
    return f" Did you mean {close[0]!r}?" if close else ""


def _check_value(table: str, name: str, value: Any) -> Any:
    """One value of parameter ``name`` under ``[table]``, normalised; ValueError says the fix."""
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
    problem = PARAMETERS[name].low_problem(value)
    if problem:
        raise ValueError(f"{where}: {problem}")
    return float(value) + 0.0  # + 0.0: -0.0 → 0.0, so both hash alike


def _check_names(table: str, names: list[str], allowed: tuple[str, ...]) -> None:
    for name in names:
        if name in allowed:
            continue
        if table != "scenarios" and name in SCENARIO:
            raise ValueError(f"{table}.{name} is a scenario parameter: move it to [scenarios]")
        if table == "scenarios" and name in GAIN_NAMES:
            raise ValueError(f"scenarios.{name} is a gain: move it to [grid] or [random]")
        raise ValueError(
            f"{table}.{name}: unknown parameter.{_suggest(name, allowed)} Known here:"
            f" {', '.join(allowed)} (sim/study/params.py)"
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
        seen = set()
        for item in checked:
            if item in seen:
                raise ValueError(f"{table}.{name}: {item!r} is listed twice; list each value once")
            seen.add(item)
        out[name] = checked
    return out


class _Strict(BaseModel):
    # strict: no str → number coercion (an int is still accepted where a float is expected)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class StudySection(_Strict):
    """``[study]``: what runs, where it is simulated, and how it is split into tasks."""

    name: str = Field(min_length=1, max_length=80, description="study name (folder-safe)")
    path: Literal["reduced", "full"] = Field(
        "reduced",
        description='"reduced": sim/study/reduced.py (vectorised); "full": sim/closed_loop.py',
    )
    turns: float = Field(1.0, gt=0, le=20, description="valve turns per episode (10 s each)")
    seed: int | None = Field(
        None,
        ge=0,
        description="seeds [random]; the noise seed of every point unless [scenarios] sets"
        " seed (None: the base configuration's world.seed, for both)",
    )
    chunk_size: int | None = Field(
        None, ge=1, le=100_000, description="points per task (None: 100 reduced, 1 full)"
    )
    config: str | None = Field(
        None,
        min_length=1,
        description="base configuration TOML file, relative to the study file (None: the"
        " embedded defaults)",
    )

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

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if not self.low < self.high:
            raise ValueError(f"low ({self.low}) must be below high ({self.high})")
        if self.log and not self.low > 0:
            raise ValueError(f"log = true needs low > 0 (got {self.low}); or set log = false")
        return self


class RandomSection(_Strict):
    """``[random]``: ``n`` seeded samples over per-parameter ranges (gains only)."""

    n: int = Field(ge=1, le=MAX_POINTS, description="number of samples")
    ranges: dict[str, Range] = Field(description="gain -> {low, high, log}")

    @model_validator(mode="before")
    @classmethod
    def _split(cls, data: Any) -> Any:
        # In TOML the ranges sit next to n ([random] n = 50, tilt_gain_per_s = {...}).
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
            problem = PARAMETERS[name].low_problem(rng.low)
            if problem:
                raise ValueError(f"random.{name}.low: {problem}")
        return value


class StudySpec(_Strict):
    """A whole study: ``[study]``, gain sets from ``[grid]`` × ``[random]``, × ``[scenarios]``."""

    study: StudySection
    grid: dict[str, list[Any]] = Field(default_factory=dict, description="gain -> values")
    random: RandomSection | None = None
    scenarios: dict[str, list[Any]] = Field(
        default_factory=dict, description="scenario parameter -> values"
    )

    @field_validator("grid")
    @classmethod
    def _grid(cls, value: dict[str, list[Any]]) -> dict[str, list[Any]]:
        return _check_table("grid", value, GAIN_NAMES)

    @field_validator("scenarios")
    @classmethod
    def _scenarios(cls, value: dict[str, list[Any]]) -> dict[str, list[Any]]:
        return _check_table("scenarios", value, SCENARIO_NAMES)

    @model_validator(mode="after")
    def _consistent(self) -> StudySpec:
        if self.random is not None:
            both = sorted(set(self.grid) & set(self.random.ranges))
            if both:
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


def _describe(error: ValidationError, source: str) -> str:
    lines = [f"invalid study specification in {source}:"]
    for item in error.errors():
        loc = [str(part) for part in item["loc"] if part != "ranges"]
        where = ".".join(loc) or "(top level)"
        message = item["msg"].removeprefix("Value error, ")
        if item["type"] == "extra_forbidden":
            fix = " Fix: remove it or check its spelling against config/study.toml."
        elif item["type"] == "missing":
            fix = " Fix: add it (see config/study.toml)."
        elif item["type"] == "value_error":
            fix = ""  # our own messages already say what to do
        else:
            fix = " Fix: see the commented value in config/study.toml."
        got = f" (got {item['input']!r})" if item["type"] not in ("missing", "value_error") else ""
        if message.startswith(("grid.", "random.", "scenarios.")):
            lines.append(f"  {message}{got}.{fix}")  # the message names the field itself
        else:
            lines.append(f"  {where}: {message}{got}.{fix}")
    return "\n".join(lines)


def parse_spec(data: dict[str, Any], source: str = "<dict>") -> StudySpec:
    """Validate a mapping (as read from TOML); :class:`ConfigError` names each bad field."""
    try:
        return StudySpec.model_validate(data)
    except ValidationError as error:
        raise ConfigError(_describe(error, source)) from None


def load_spec(path: str | Path) -> StudySpec:
    """Read and validate a study TOML file."""
    path = Path(path)
    data = read_toml(path, kind="study file", template="config/study.toml")
    return parse_spec(data, str(path))


def base_config(
    spec: StudySpec,
    study_file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> AlignConfig:
    """The base configuration of a study: ``[study] config`` (relative to the folder of
    ``study_file``; without one, to the current directory) or the embedded defaults, with
    ``overrides`` (dotted keys, e.g. from ``--set``) on top. A :class:`ConfigError` names the
    file or key and the fix."""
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


def config_digest(config: AlignConfig) -> str:
    """SHA-256 (hex) of the whole configuration as canonical JSON (sorted keys; inf as
    ``Infinity``): what point ids and the spec hash fold in."""
    text = json.dumps(config.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def study_seed(spec: StudySpec, base: AlignConfig) -> int:
    """The seed of ``[random]`` and the noise seed of the points that do not list one:
    ``[study] seed``, or else the base configuration's ``world.seed``."""
    return spec.study.seed if spec.study.seed is not None else base.world.seed


def _canonical(point: dict[str, Any], base: AlignConfig, defaults: dict[str, Any]) -> dict:
    """``point`` completed from ``base`` (whose :func:`~sim.study.params.base_point` is
    ``defaults``) and normalised (floats, int seed, str controller)."""
    full = complete_point(point, base, defaults)
    out: dict[str, Any] = {}
    for name in PARAMETER_NAMES:
        value = full[name]
        if name == "controller":
            out[name] = str(value)
        elif name == "seed":
            out[name] = int(value)
        else:
            out[name] = float(value) + 0.0
    return out


def _hash_point(params: dict[str, Any], base_digest: str) -> str:
    body = [base_digest, sorted(params.items())]
    # allow_nan: a base may never forget (forgetting_time_s = inf, written "Infinity").
    text = json.dumps(body, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def point_id(point: dict[str, Any], base: AlignConfig) -> str:
    """Stable id of a point on ``base``: 16 hex digits of SHA-256 over its completed
    parameters and :func:`config_digest` of ``base`` (so another base configuration gives
    other ids: other simulations).

    A ``point_id`` key in ``point`` is ignored, so the id of an expanded point is its own.
    """
    params = _canonical({k: v for k, v in point.items() if k != "point_id"}, base, base_point(base))
    return _hash_point(params, config_digest(base))


def _uniform(seed: int, name: str, index: int) -> float:
    """A number in [0, 1) fixed by (seed, name, index) alone.

    Drawn from a hash rather than a numpy Generator, so the samples are the same on every
    numpy version and machine, and a larger ``n`` keeps the first samples unchanged.
    """
    digest = hashlib.sha256(f"align-ctrl-study/{seed}/{name}/{index}".encode()).digest()
    return int.from_bytes(digest[:7], "big") / float(1 << 56)


def _random_sets(section: RandomSection, seed: int) -> list[dict[str, float]]:
    sets = []
    for i in range(section.n):
        sample = {}
        for name in sorted(section.ranges):
            rng = section.ranges[name]
            u = _uniform(seed, name, i)
            if rng.log:
                value = math.exp(math.log(rng.low) + u * (math.log(rng.high) - math.log(rng.low)))
            else:
                value = rng.low + u * (rng.high - rng.low)
            sample[name] = float(f"{value:.10g}")  # 10 digits: readable CSV, exact round trip
        sets.append(sample)
    return sets


def grid_product(table: dict[str, list[Any]]) -> list[dict[str, Any]]:
    names = list(table)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*table.values())]


def _check_in_schema(where: str, point: dict[str, Any], base: AlignConfig) -> None:
    """``point`` on ``base`` must be a valid configuration (e.g. misalignment_deg <= 15)."""
    try:
        point_config(point, base)
    except ConfigError as error:
        detail = " ".join(line.strip() for line in str(error).splitlines()[1:])
        raise ConfigError(
            f"invalid study specification: {where} gives an invalid configuration: {detail}"
        ) from None


def check_values(spec: StudySpec, base: AlignConfig) -> None:
    """Every listed value (and every [random] bound) against the configuration schema, once:
    a value out of its key's range is a bad study file, not a failed point."""
    for table, values in (("grid", spec.grid), ("scenarios", spec.scenarios)):
        for name, items in values.items():
            for item in items:
                _check_in_schema(f"{table}.{name} = {item!r}", {name: item}, base)
    if spec.random is not None:
        for name, rng in spec.random.ranges.items():
            for bound, value in (("low", rng.low), ("high", rng.high)):
                _check_in_schema(f"random.{name}.{bound} = {value!r}", {name: value}, base)


def expand_points(spec: StudySpec, base: AlignConfig) -> list[dict[str, Any]]:
    """All points of the study on ``base``, gain sets outermost, each ``{"point_id", <every
    parameter>}``.

    Gain sets are the [grid] product, each crossed with the [random] samples; each gain set is
    crossed with the [scenarios] product. Without ``seed`` in [scenarios] every point gets
    :func:`study_seed` as its noise seed (common random numbers: gain sets are compared on the
    same noise). Parameters the study does not list take ``base``'s values. Raises
    :class:`ConfigError` if a value is outside its configuration key's range or two points
    coincide.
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
    for gains in gain_sets:
        for scenario in scenarios:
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


def spec_hash(
    spec: StudySpec, base: AlignConfig, points: list[dict[str, Any]] | None = None
) -> str:
    """What the results of a study depend on: its path, turns, base configuration
    (:func:`config_digest`) and set of point ids (``points``: those of
    :func:`expand_points`, when the caller has them).

    ``name``, ``chunk_size`` and the spelling of the base (which file, which ``--set``) do not
    change any result and are left out; reordering values in a table does not change the set
    of points either.
    """
    points = expand_points(spec, base) if points is None else points
    body = {
        "path": spec.study.path,
        "turns": float(spec.study.turns),
        "base_config": config_digest(base),
        "point_ids": sorted(p["point_id"] for p in points),
    }
    text = json.dumps(body, separators=(",", ":"), sort_keys=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
