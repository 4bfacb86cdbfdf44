"""Bias and gain of the F/T sensor (paper Appendix B, eqs. 18-20), identified from data.

Measurement model
-----------------
Every axis of the sensor, forces and torques alike, is an affine map of the true load, in the
sensor frame {S}::

    raw_j = gain_j · true_j + bias_j          j ∈ (fx, fy, fz, tx, ty, tz)
    true  = diag(gain)⁻¹ (raw − bias)         (what :meth:`FTCalibration.apply` computes)

Forces in N, torques in N·m, gains dimensionless (1 = the factory calibration is right).

One model for both halves of the wrench. The paper writes forces as eq. 18,
``f_CAL = diag⁻¹(c) (f_i − f_0)``, which is this model with ``c = gain_force`` and
``f_0 = bias_force``; and torques as eq. 19, ``τ_CAL = τ_0 + diag(g) τ_i``, the same per-axis
affine map parametrised from the other side: ``g = 1 / gain_torque`` and
``τ_0 = −bias_torque / gain_torque`` (:meth:`FTCalibration.torque_paper_form`).

The paper's identification equation is wrong as printed: it sets
``Σ_j ((f_ij − f_0j)/c_j)²`` (N²) equal to ``‖f_i‖`` (N) — a squared left side against an
unsquared right side — and puts the *measured* force on the right, whose norm carries the very
bias and gain errors being identified, so nothing on the right is a reference. The constraint
a load of known magnitude gives is ``Σ_j ((f_ij − f_0j)/c_j)² = ‖f_true,i‖²``: the raw readings
lie on an axis-aligned ellipsoid centred on the bias, with semi-axes ``gain · ‖f_true,i‖``.

Data (:class:`FTSamples`, read from CSV by :func:`read_ft_csv`), one label per row:

* ``none`` — static, no load: ``raw = bias`` (+ noise) on all six axes;
* ``known`` — a known reference wrench ``wrench_ref``: ``raw = gain ⊙ wrench_ref + bias``;
* ``magnitude`` — only the force magnitude ``f_ref_norm`` (N) is known, e.g. a known mass hung
  at an unknown orientation: the ellipsoid constraint above, force axes only.

Method (:func:`fit_ft_calibration`)
-----------------------------------
Least squares on residuals in N (N·m for torques). Rows ``none`` and ``known`` give the linear
residual ``raw_j − (gain_j ref_j + bias_j)`` per axis (``ref = 0`` on ``none`` rows), so
without ``magnitude`` rows every axis is an independent two-parameter linear fit, and with only
``none`` rows the bias is the mean of the static range. ``magnitude`` rows give
``‖diag(gain)⁻¹ (raw − bias)‖ − f_ref_norm``, the square root of the ellipsoid constraint, so
that the residual is in N and its noise does not grow with the load; they couple the three
force axes into one six-parameter fit. All fits are Gauss–Newton with a backtracking line
search (numpy only; linear fits converge in one step), started from the static-range mean, from
nominal, and from an algebraic ellipsoid fit; the first of these wins unless a later one fits
clearly better. Residual groups (each axis's ``none`` rows, each axis's ``known`` rows, the
``magnitude`` rows) get their own noise level, estimated by a first unweighted fit; the final
fit weights by it. Standard errors come from the residuals, ``s² (JᵀWJ)⁻¹`` with ``s²`` the
weighted residual variance on ``N − rank`` degrees of freedom: exact for the linear fits,
first-order (asymptotic) for the ellipsoid fit.

Identifiability. Data can leave parameters undetermined: no ``known`` load on an axis leaves
its gain free; loads in a single orientation leave the lateral gains (and, without a static
range, the biases) free. With parameters in comparable units (bias divided by the median load
magnitude, gain as is), a direction in parameter space counts as *determined* when a unit step
along it changes the residuals, per row, by more than ``noise_factor`` (3) times the noise of
the noisiest group. Rows are averaged within each group first, so a long static range cannot
hide a weak load design, and the test is noise-aware: noise alone cannot make a degenerate
design look determined. Every Gauss–Newton step stays in the determined directions, so
undetermined ones never absorb noise: they keep their nominal value (bias 0, gain 1), moved
only by what the data did determine (e.g. one combination of gains when all loads share one
orientation). A parameter that undetermined directions could bias by more than its standard
error (for deviations from nominal up to 0.1 in the scaled units) is listed in
``not_identifiable`` with a NaN standard error; treat its value as unknown.
"""

from __future__ import annotations

import csv
import math
import time
import tomllib
from array import array as typed_array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = [
    "AXES",
    "CSV_COLUMNS",
    "LOAD_KINDS",
    "PARAMETER_NAMES",
    "FTCalibration",
    "FTCalibrationError",
    "FTSamples",
    "check_physical",
    "fit_ft_calibration",
    "load_ft_calibration",
    "read_ft_csv",
]

FORCE_AXES = ("fx", "fy", "fz")
TORQUE_AXES = ("tx", "ty", "tz")
AXES = FORCE_AXES + TORQUE_AXES
REF_COLUMNS = tuple(f"{axis}_ref" for axis in AXES)
LOAD_KINDS = ("none", "known", "magnitude")
CSV_COLUMNS = ("t", *AXES, "load", *REF_COLUMNS, "f_ref_norm")
PARAMETER_NAMES = tuple(f"bias_{axis}" for axis in AXES) + tuple(f"gain_{axis}" for axis in AXES)
NOISE_FACTOR = 3.0  # identifiability threshold, in residual rms per row (see module docstring)
_PRIOR_DEVIATION = 0.1  # plausible |deviation| from nominal, scaled units (10 % load, gain 0.1)
_MIN_GROUP_ROWS = 5  # smaller residual groups use the pooled noise level
_MAX_ITERATIONS = 100
# Bounds on hostile input (docs/ft_calibration.md, "What is refused"), physical constants:
OVERLOAD_FACTOR = 10.0  # a Mini40 breaks at about 10× its calibrated range (ati_ft.md §4)
MAX_FILE_BYTES = 64 * 2**20  # ~600,000 rows: 10 min at 1 kHz; average or decimate longer ones
MAX_FIT_SECONDS = 60.0  # every fit ends by then (a 600,000-row fit takes ~10 s here)
_NUMERIC_LIMIT = 1e9  # N, N·m: no F/T sensor reads this (the largest ATI models: ~1e4 N)


class FTCalibrationError(ValueError):
    """Bad calibration data or file; the message names the row/column or field and the fix."""


# --------------------------------------------------------------------------------------------
# Data


def _cell(row: int, column: str, problem: str) -> FTCalibrationError:
    return FTCalibrationError(f"row {row}, column {column}: {problem}")


def _first_bad(
    bad: NDArray[np.bool_], columns: Sequence[str], values: NDArray[np.float64], problem: str
) -> None:
    """Raise for the first True cell of ``bad`` (n, k), in reading order, naming row and column."""
    if bad.any():
        i, j = divmod(int(np.argmax(bad.ravel())), bad.shape[1])
        raise _cell(i + 1, columns[j], f"{problem} (got {values[i, j]})")


@dataclass(frozen=True)
class FTSamples:
    """Raw F/T readings with what is known about the load, one row per sample.

    ``wrench_raw`` (n, 6): raw readings ``fx, fy, fz`` (N), ``tx, ty, tz`` (N·m), sensor frame.
    ``load`` (n,): ``"none"``, ``"known"`` or ``"magnitude"`` per row.
    ``wrench_ref`` (n, 6): the true wrench (N, N·m, sensor frame) on ``known`` rows, NaN
    elsewhere; may be omitted when there are no ``known`` rows.
    ``f_ref_norm`` (n,): the true force magnitude (N) on ``magnitude`` rows, NaN elsewhere.
    ``t`` (n,): optional sample times (s); kept for the record, not used by the fit.

    Validated on construction; errors name the 1-based row and the column.
    """

    wrench_raw: NDArray[np.float64]
    load: tuple[str, ...]
    wrench_ref: NDArray[np.float64] | None = None
    f_ref_norm: NDArray[np.float64] | None = None
    t: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        raw = np.array(self.wrench_raw, dtype=float)
        if raw.ndim != 2 or raw.shape[1] != 6:
            raise FTCalibrationError(
                f"wrench_raw must have shape (n, 6), columns {', '.join(AXES)}; got {raw.shape}"
            )
        n = raw.shape[0]
        if n == 0:
            raise FTCalibrationError("no data rows. Fix: record at least a static no-load range")
        load = tuple(str(label).strip().lower() for label in self.load)
        if len(load) != n:
            raise FTCalibrationError(f"load has {len(load)} labels for {n} rows of wrench_raw")
        ref = np.full((n, 6), np.nan) if self.wrench_ref is None else np.array(self.wrench_ref)
        norm = np.full(n, np.nan) if self.f_ref_norm is None else np.array(self.f_ref_norm)
        ref, norm = ref.astype(float), norm.astype(float)
        if ref.shape != (n, 6):
            raise FTCalibrationError(f"wrench_ref must have shape ({n}, 6); got {ref.shape}")
        if norm.shape != (n,):
            raise FTCalibrationError(f"f_ref_norm must have shape ({n},); got {norm.shape}")
        t = None if self.t is None else np.array(self.t, dtype=float)
        if t is not None and t.shape != (n,):
            raise FTCalibrationError(f"t must have shape ({n},); got {t.shape}")

        kind = np.array(load)
        known, magnitude = kind == "known", kind == "magnitude"
        _first_bad(~np.isfinite(raw), AXES, raw, "raw reading is empty or not finite")
        if t is not None:
            _first_bad(~np.isfinite(t)[:, None], ("t",), t[:, None], "time is not finite")
        labels = np.isin(kind, LOAD_KINDS)
        if not labels.all():
            i = int(np.argmin(labels))
            raise _cell(
                i + 1, "load", f"unknown label {self.load[i]!r}; use none, known or magnitude"
            )
        _first_bad(
            known[:, None] & ~np.isfinite(ref),
            REF_COLUMNS,
            ref,
            "needed for load = known, but empty or not finite",
        )
        _first_bad(
            ~known[:, None] & ~np.isnan(ref), REF_COLUMNS, ref, "must be empty unless load = known"
        )
        _first_bad(
            (magnitude & ~(np.isfinite(norm) & (norm > 0.0)))[:, None],
            ("f_ref_norm",),
            norm[:, None],
            "needed for load = magnitude: a finite force magnitude > 0 N",
        )
        _first_bad(
            (~magnitude & ~np.isnan(norm))[:, None],
            ("f_ref_norm",),
            norm[:, None],
            "must be empty unless load = magnitude",
        )

        for array in (raw, ref, norm, t):
            if array is not None:
                array.flags.writeable = False
        object.__setattr__(self, "wrench_raw", raw)
        object.__setattr__(self, "load", load)
        object.__setattr__(self, "wrench_ref", ref)
        object.__setattr__(self, "f_ref_norm", norm)
        object.__setattr__(self, "t", t)

    def rows(self, kind: str) -> NDArray[np.bool_]:
        """Mask of the rows with load label ``kind``."""
        return np.array([label == kind for label in self.load], dtype=bool)


def read_ft_csv(path: str | Path) -> FTSamples:
    """Read F/T calibration data from CSV (stdlib ``csv``; header row required).

    Columns: ``fx, fy, fz, tx, ty, tz`` raw readings (N, N·m, sensor frame) and ``load``
    (``none`` | ``known`` | ``magnitude``) are required; ``t`` (s) is optional; reference columns
    ``fx_ref … tz_ref`` (N, N·m) are needed when a row is ``known`` and ``f_ref_norm`` (N) when
    a row is ``magnitude``. Cells that do not apply to a row's label stay empty. Errors name the
    file, the 1-based data row and the column. Files over :data:`MAX_FILE_BYTES` are refused
    before reading; rows are parsed as they are read (8 bytes per number in memory).
    """
    path = Path(path)
    try:
        if path.is_dir():
            raise FTCalibrationError(f"{path} is a directory. Fix: pass the recorded CSV")
        if path.exists() and not path.is_file():
            raise FTCalibrationError(
                f"{path} is not a regular file (a device or pipe). Fix: pass the recorded CSV"
            )
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise FTCalibrationError(
                f"{path} has {size / 2**20:.0f} MiB, more than the {MAX_FILE_BYTES // 2**20} MiB"
                " (~600,000 rows, 10 min at 1 kHz) a calibration needs. Fix: average or"
                " decimate the recording"
            )
        with open(path, newline="", encoding="utf-8-sig") as handle:
            return _parse_ft_csv(path, csv.reader(handle))
    except FileNotFoundError:
        raise FTCalibrationError(f"{path} does not exist. Fix: pass the recorded CSV") from None
    except UnicodeDecodeError as error:
        raise FTCalibrationError(
            f"cannot read {path}: not UTF-8 text (byte {error.start}). Fix: pass the recorded CSV"
        ) from None
    except csv.Error as error:
        raise FTCalibrationError(f"cannot read {path}: not a CSV file ({error})") from None
    except OSError as error:
        raise FTCalibrationError(f"cannot read {path}: {error.strerror or error}") from None


def _parse_ft_csv(path: Path, reader: Any) -> FTSamples:
    header_record = next(reader, None)
    if header_record is None:
        raise FTCalibrationError(f"{path} is empty; it needs a header row and data rows")
    header = [name.strip().lower() for name in header_record]
    for name in header:
        if name not in CSV_COLUMNS:
            raise FTCalibrationError(
                f"{path}: unknown column {name!r}. Fix: remove it or rename it to one of "
                f"{', '.join(CSV_COLUMNS)}"
            )
        if header.count(name) > 1:
            raise FTCalibrationError(f"{path}: column {name!r} appears more than once")
    for name in (*AXES, "load"):
        if name not in header:
            raise FTCalibrationError(
                f"{path}: required column {name!r} is missing (required: {', '.join(AXES)}, load)"
            )

    index = {name: k for k, name in enumerate(header)}
    columns = {name: typed_array("d") for name in header if name != "load"}
    load: list[str] = []
    labels_seen: dict[str, str] = {}  # interned labels: one string per distinct label
    for i, record in enumerate(reader):
        row = i + 1
        if len(record) != len(header):
            what = "is empty" if not record else f"has {len(record)} cells"
            raise FTCalibrationError(
                f"{path}: row {row} (line {row + 1}) {what}; the header has "
                f"{len(header)} columns. Fix: one cell per column, empty where not applicable"
            )
        label = record[index["load"]]
        load.append(labels_seen.setdefault(label, label))
        for name, column in columns.items():
            text = record[index[name]].strip()
            if not text:
                column.append(math.nan)
                continue
            try:
                column.append(float(text))
            except ValueError:
                raise FTCalibrationError(
                    f"{path}: row {row}, column {name}: {text!r} is not a number"
                ) from None
    if not load:
        raise FTCalibrationError(f"{path} has a header but no data rows")
    n = len(load)
    values = {name: np.frombuffer(column, dtype=float).copy() for name, column in columns.items()}

    labels = [label.strip().lower() for label in load]
    needs = {"known": REF_COLUMNS, "magnitude": ("f_ref_norm",)}
    for kind, needed in needs.items():
        if kind in labels:
            first = labels.index(kind) + 1
            for name in needed:
                if name not in values:
                    raise FTCalibrationError(
                        f"{path}: row {first}, column {name}: the column is missing, and "
                        f"load = {kind} rows need it. Fix: add the column"
                    )
    ref = None
    if any(name in values for name in REF_COLUMNS):
        ref = np.column_stack([values.get(name, np.full(n, np.nan)) for name in REF_COLUMNS])
    try:
        return FTSamples(
            wrench_raw=np.column_stack([values[axis] for axis in AXES]),
            load=tuple(load),
            wrench_ref=ref,
            f_ref_norm=values.get("f_ref_norm"),
            t=values.get("t"),
        )
    except FTCalibrationError as error:
        raise FTCalibrationError(f"{path}: {error}") from None


def check_physical(
    samples: FTSamples, sensor_range: ArrayLike, factor: float = OVERLOAD_FACTOR
) -> None:
    """Refuse readings no sensor of ``sensor_range`` can give (before fitting).

    ``sensor_range`` (6,): the calibrated range per axis ``fx … tz`` (N, N·m; the
    configuration's ``[world.sensor] range``). A raw reading or a reference wrench beyond
    ``factor`` times the range of its axis, or an ``f_ref_norm`` beyond ``factor`` times the
    largest force range, is not physical (the transducer breaks first: a unit error, a
    corrupt file). Errors name the 1-based row and the column.
    """
    span = np.asarray(sensor_range, dtype=float)
    if span.shape != (6,) or not np.all(np.isfinite(span) & (span > 0)):
        raise FTCalibrationError(f"sensor range {sensor_range!r}: needs 6 finite values > 0")
    limits = ", ".join(f"{a} {v:g}" for a, v in zip(AXES, factor * span, strict=True))
    _check_limits(
        samples,
        factor * span,
        f"beyond {factor:g}× the sensor's range ([world.sensor] range = {span.tolist()}; limits"
        f" {limits} N, N·m): not a physical reading (a Mini40 breaks at about 10× its range)."
        " Fix: check the units (N, N·m) and the file, or set the sensor's range",
    )


def _check_limits(samples: FTSamples, limit: NDArray[np.float64], problem: str) -> None:
    """Raise for the first raw / reference cell beyond ``limit`` (6,), or an ``f_ref_norm``
    beyond the largest force limit, naming its row and column."""
    with np.errstate(invalid="ignore"):
        _first_bad(np.abs(samples.wrench_raw) > limit, AXES, samples.wrench_raw, problem)
        _first_bad(np.abs(samples.wrench_ref) > limit, REF_COLUMNS, samples.wrench_ref, problem)
        _first_bad(
            (samples.f_ref_norm > float(np.max(limit[:3])))[:, None],
            ("f_ref_norm",),
            samples.f_ref_norm[:, None],
            problem,
        )


# --------------------------------------------------------------------------------------------
# Result


_VECTOR_FIELDS = (
    "bias_force",
    "gain_force",
    "bias_torque",
    "gain_torque",
    "bias_force_std",
    "gain_force_std",
    "bias_torque_std",
    "gain_torque_std",
)
_TOML_HEADER = """\
# F/T sensor calibration written by align-ctrl (docs/ft_calibration.md).
# Per axis, sensor frame: raw = gain * true + bias, so true = (raw - bias) / gain.
# bias_force in N, bias_torque in N·m, gains dimensionless; *_std are standard errors in the
# same units; nan marks the parameters in not_identifiable, whose values the data did not
# determine (nominal bias 0 / gain 1, or one combination fitted): treat them as unknown.
# residual_rms_force in N, residual_rms_torque in N·m (nan: no rows); rows_* count data rows.
"""


def _parameter_slot(name: str) -> tuple[str, int]:
    """``"gain_ty"`` → (``"gain_torque"``, 1)."""
    kind, axis = name.split("_")
    half = "force" if axis in FORCE_AXES else "torque"
    return f"{kind}_{half}", AXES.index(axis) % 3


@dataclass(frozen=True)
class FTCalibration:
    """Per-axis bias and gain of the F/T sensor, sensor frame: ``raw = gain ⊙ true + bias``.

    ``bias_force`` (3,) N, ``gain_force`` (3,) -, ``bias_torque`` (3,) N·m, ``gain_torque`` (3,)
    -, each with a standard error ``*_std`` in the same unit: NaN for the parameters named in
    ``not_identifiable`` (e.g. ``"gain_fx"``), which the data did not determine (their values
    are nominal, bias 0 and gain 1, moved at most along what the data did determine).
    ``residual_rms_force`` (N) and ``residual_rms_torque`` (N·m) summarise the fit (NaN when no
    row constrained that half); ``rows_none``, ``rows_known``, ``rows_magnitude`` count the rows
    used. Validated on construction; errors name the field.
    """

    bias_force: NDArray[np.float64]
    gain_force: NDArray[np.float64]
    bias_torque: NDArray[np.float64]
    gain_torque: NDArray[np.float64]
    bias_force_std: NDArray[np.float64]
    gain_force_std: NDArray[np.float64]
    bias_torque_std: NDArray[np.float64]
    gain_torque_std: NDArray[np.float64]
    residual_rms_force: float = math.nan
    residual_rms_torque: float = math.nan
    rows_none: int = 0
    rows_known: int = 0
    rows_magnitude: int = 0
    not_identifiable: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        for name in _VECTOR_FIELDS:
            try:
                value = np.array(getattr(self, name), dtype=float)
            except (TypeError, ValueError):
                raise FTCalibrationError(f"{name}: needs 3 numbers") from None
            if value.shape != (3,):
                raise FTCalibrationError(f"{name}: needs 3 values, got shape {value.shape}")
            value.flags.writeable = False
            object.__setattr__(self, name, value)
        held = tuple(str(name) for name in self.not_identifiable)
        for name in held:
            if name not in PARAMETER_NAMES:
                raise FTCalibrationError(
                    f"not_identifiable: unknown parameter {name!r}; names are "
                    f"{', '.join(PARAMETER_NAMES)}"
                )
        if len(set(held)) != len(held):
            raise FTCalibrationError("not_identifiable: a parameter is listed twice")
        object.__setattr__(self, "not_identifiable", held)

        for name in PARAMETER_NAMES:
            slot, k = _parameter_slot(name)
            value, std = getattr(self, slot)[k], getattr(self, f"{slot}_std")[k]
            where = f"{slot}[{k}] ({name})"
            if not math.isfinite(value):
                raise FTCalibrationError(f"{where} = {value}: must be finite")
            if slot.startswith("gain") and value == 0.0:
                raise FTCalibrationError(
                    f"{where} = 0: a gain must be nonzero (the axis would not respond to load)"
                )
            if name in held and not math.isnan(std):
                raise FTCalibrationError(
                    f"{slot}_std[{k}] = {std}: {name} is listed in not_identifiable, so its "
                    "standard error must be nan"
                )
            if name not in held and not (math.isfinite(std) and std >= 0.0):
                raise FTCalibrationError(
                    f"{slot}_std[{k}] = {std}: must be a finite standard error >= 0, or list "
                    f"{name} in not_identifiable"
                )
        for name in ("rows_none", "rows_known", "rows_magnitude"):
            count = getattr(self, name)
            if isinstance(count, bool) or int(count) != count or count < 0:
                raise FTCalibrationError(f"{name} = {count!r}: must be a whole number >= 0")
            object.__setattr__(self, name, int(count))
        counts = {
            "residual_rms_force": self.rows_none + self.rows_known + self.rows_magnitude,
            "residual_rms_torque": self.rows_none + self.rows_known,
        }
        for name, rows in counts.items():
            rms = float(getattr(self, name))
            if rows == 0 and not math.isnan(rms):
                raise FTCalibrationError(f"{name} = {rms}: must be nan when no rows were used")
            if rows > 0 and not (math.isfinite(rms) and rms >= 0.0):
                raise FTCalibrationError(f"{name} = {rms}: must be finite and >= 0")
            object.__setattr__(self, name, rms)

    @property
    def bias(self) -> NDArray[np.float64]:
        """All six biases (N, N·m), in ``AXES`` order."""
        return np.concatenate([self.bias_force, self.bias_torque])

    @property
    def gain(self) -> NDArray[np.float64]:
        """All six gains (-), in ``AXES`` order."""
        return np.concatenate([self.gain_force, self.gain_torque])

    def apply(self, wrench_raw: ArrayLike) -> NDArray[np.float64]:
        """Calibrated wrench ``(raw − bias) / gain``: (..., 6) → (..., 6), N and N·m, {S}.

        NaN readings stay NaN (no check, so it can run in the control loop)."""
        raw = np.asarray(wrench_raw, dtype=float)
        if raw.shape[-1:] != (6,):
            raise ValueError(f"wrench_raw must have shape (..., 6); got {raw.shape}")
        return (raw - self.bias) / self.gain

    def predict_raw(self, wrench_true: ArrayLike) -> NDArray[np.float64]:
        """What the sensor reads under ``wrench_true``: ``gain ⊙ true + bias``, (..., 6)."""
        true = np.asarray(wrench_true, dtype=float)
        if true.shape[-1:] != (6,):
            raise ValueError(f"wrench_true must have shape (..., 6); got {true.shape}")
        return self.gain * true + self.bias

    def torque_paper_form(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(τ_0, g)`` of the paper's eq. 19, ``τ_CAL = τ_0 + diag(g) τ_raw`` (N·m, -)."""
        g = 1.0 / self.gain_torque
        return -self.bias_torque * g, g

    def to_toml(self) -> str:
        """The ``[ft_calibration]`` table as TOML text (written with ``tomli_w``)."""
        import tomli_w

        table: dict[str, Any] = {
            name: [float(v) for v in getattr(self, name)] for name in _VECTOR_FIELDS
        }
        table |= {
            "residual_rms_force": self.residual_rms_force,
            "residual_rms_torque": self.residual_rms_torque,
            "rows_none": self.rows_none,
            "rows_known": self.rows_known,
            "rows_magnitude": self.rows_magnitude,
            "not_identifiable": list(self.not_identifiable),
        }
        return _TOML_HEADER + tomli_w.dumps({"ft_calibration": table})

    @classmethod
    def from_toml(cls, text: str, source: str = "<string>") -> FTCalibration:
        """Parse and validate TOML text holding an ``[ft_calibration]`` table (other tables are
        ignored, so one file can carry several calibrations)."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as error:
            raise FTCalibrationError(f"{source} is not valid TOML: {error}") from None
        table = data.get("ft_calibration")
        if not isinstance(table, dict):
            raise FTCalibrationError(
                f"{source}: no [ft_calibration] table. Fix: write it with "
                "`align-ctrl calibrate ft --out FILE`"
            )
        try:
            fields = _CalibrationTable.model_validate(table).model_dump()
        except ValidationError as error:
            lines = [f"invalid F/T calibration in {source}:"]
            for item in error.errors():
                loc = ".".join(str(part) for part in ("ft_calibration", *item["loc"]))
                lines.append(f"  {loc}: {item['msg']} (got {item.get('input')!r})")
            raise FTCalibrationError("\n".join(lines)) from None
        try:
            return cls(**fields)
        except FTCalibrationError as error:
            raise FTCalibrationError(
                f"invalid F/T calibration in {source}: ft_calibration.{error}"
            ) from None


class _CalibrationTable(BaseModel):
    """Shape and types of the ``[ft_calibration]`` table; values are checked by the dataclass."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=True)

    bias_force: tuple[float, float, float]
    gain_force: tuple[float, float, float]
    bias_torque: tuple[float, float, float]
    gain_torque: tuple[float, float, float]
    bias_force_std: tuple[float, float, float]
    gain_force_std: tuple[float, float, float]
    bias_torque_std: tuple[float, float, float]
    gain_torque_std: tuple[float, float, float]
    residual_rms_force: float
    residual_rms_torque: float
    rows_none: int = Field(ge=0)
    rows_known: int = Field(ge=0)
    rows_magnitude: int = Field(ge=0)
    not_identifiable: tuple[str, ...]


def load_ft_calibration(path: str | Path) -> FTCalibration:
    """Load and validate a calibration TOML file written by :meth:`FTCalibration.to_toml`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FTCalibrationError(
            f"{path} does not exist. Fix: run `align-ctrl calibrate ft --data … --out {path}`"
        ) from None
    except OSError as error:
        raise FTCalibrationError(f"cannot read {path}: {error}") from None
    return FTCalibration.from_toml(text, source=str(path))


# --------------------------------------------------------------------------------------------
# Least squares

Model = Callable[[NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.float64]]]


@dataclass
class _Problem:
    """A least-squares problem: residuals ``r(p)`` (in N or N·m) with Jacobian ``∂r/∂p``.

    ``groups`` labels each residual with its noise group; ``scale`` puts the parameters in
    comparable units for the identifiability test; ``starts`` are tried in order of preference.
    """

    label: str
    names: tuple[str, ...]
    model: Model
    groups: NDArray[np.int64]
    scale: NDArray[np.float64]
    starts: list[NDArray[np.float64]]
    apart: frozenset[int] = frozenset()  # groups that never share a pooled noise level


@dataclass
class _Solution:
    p: NDArray[np.float64]
    std: NDArray[np.float64]
    residual: NDArray[np.float64]
    not_identifiable: tuple[str, ...]


def _cost(r: NDArray[np.float64], w: NDArray[np.float64]) -> float:
    value = float(np.sum(w * r * r))
    return value if math.isfinite(value) else math.inf


def _determined(problem: _Problem, J: NDArray[np.float64], threshold: float) -> NDArray[np.float64]:
    """Orthonormal basis (scaled parameters, columns) of the directions the data determine.

    Information per row, averaged within each residual group and summed over groups, of the
    scaled Jacobian; a direction counts when its eigenvalue exceeds ``threshold`` (N² or
    (N·m)²: the squared residual change per row for a unit step) and 1e-14 of the largest.
    """
    Js = J * problem.scale
    info = np.zeros((Js.shape[1], Js.shape[1]))
    for group in np.unique(problem.groups):
        mask = problem.groups == group
        info += Js[mask].T @ Js[mask] / mask.sum()
    eigenvalues, vectors = np.linalg.eigh(info)
    top = float(eigenvalues.max(initial=0.0))
    if not top > 0.0:
        return np.zeros((Js.shape[1], 0))
    return vectors[:, eigenvalues > max(threshold, 1e-14 * top)]


def _gauss_newton(
    problem: _Problem,
    p: NDArray[np.float64],
    w: NDArray[np.float64],
    threshold: float | None,
    deadline: float,
) -> tuple[NDArray[np.float64], bool]:
    """Minimise ``Σ w r²`` by Gauss–Newton with backtracking; returns (p, converged).

    With a ``threshold``, every step stays in the span of the directions the data determine
    at the current point (:func:`_determined`), so undetermined directions never absorb noise.
    Bounded: :data:`_MAX_ITERATIONS` steps of at most 40 halvings, and ``deadline``
    (``time.monotonic()``); residuals that overflow are an error, never handed to LAPACK.
    """
    sw = np.sqrt(w)
    r, J = problem.model(p)
    cost = _cost(r, w)
    if not (math.isfinite(cost) and np.all(np.isfinite(J))):
        raise FTCalibrationError(
            f"{problem.label}: the residuals overflow at the start of the fit. Fix: check the"
            " units (N, N·m) and the readings"
        )
    for _ in range(_MAX_ITERATIONS):
        if time.monotonic() > deadline:
            raise FTCalibrationError(
                f"{problem.label}: the fit did not finish in {MAX_FIT_SECONDS:g} s. Fix: average"
                " or decimate the recording"
            )
        A = J * problem.scale * sw[:, None]
        if threshold is None:
            step = np.linalg.lstsq(A, -sw * r, rcond=1e-12)[0]
        else:
            basis = _determined(problem, J, threshold)
            if basis.shape[1] == 0:
                return p, True
            step = basis @ np.linalg.lstsq(A @ basis, -sw * r, rcond=1e-12)[0]
        t = 1.0
        while True:
            trial = p + t * step * problem.scale
            r_trial, J_trial = problem.model(trial)
            trial_cost = _cost(r_trial, w)
            if trial_cost <= cost:
                break
            t *= 0.5
            if t < 1e-12:
                return p, True  # no descent left along the Gauss–Newton direction
        decrease = cost - trial_cost
        p, r, J, cost = trial, r_trial, J_trial, trial_cost
        small_step = float(np.max(np.abs(t * step), initial=0.0)) < 1e-12
        if small_step or decrease <= 1e-13 * cost or cost == 0.0:
            return p, True
    return p, False


def _noise(
    r: NDArray[np.float64], groups: NDArray[np.int64], n_par: int, apart: frozenset[int]
) -> tuple[NDArray[np.float64], float]:
    """Weights ``1/σ²`` per residual group and the largest ``σ``, from fitted residuals.

    ``σ_g² = RSS_g / n_g · N / (N − p)``. Groups whose variances agree within a factor of 3 share
    one pooled value (estimated weights would only add noise to the standard errors), and so do
    groups of fewer than 5 rows; the groups in ``apart`` always keep their own.
    """
    dof = r.size - n_par
    correction = r.size / dof if dof > 0 else 1.0
    pooled = float(np.mean(r * r)) * correction
    w = np.ones_like(r)
    if not pooled > 0.0:
        return w, 0.0
    masks = [groups == group for group in np.unique(groups)]
    clusters = [[m for m in masks if m.sum() < _MIN_GROUP_ROWS]]  # pooled value
    shared: list[NDArray[np.bool_]] = []  # current run of similar groups
    floor = 0.0
    for m in sorted(
        (m for m in masks if m.sum() >= _MIN_GROUP_ROWS), key=lambda m: float(np.mean(r[m] ** 2))
    ):
        variance = float(np.mean(r[m] ** 2))
        if int(groups[m][0]) in apart:
            clusters.append([m])
        elif shared and variance <= 3.0 * floor:
            shared.append(m)
        else:
            shared, floor = [m], variance
            clusters.append(shared)
    largest = 0.0
    for k, cluster in enumerate(clusters):
        if not cluster:
            continue
        mask = np.logical_or.reduce(cluster)
        variance = pooled if k == 0 else float(np.mean(r[mask] ** 2)) * correction
        variance = max(variance, 1e-12 * pooled)
        w[mask] = 1.0 / variance
        largest = max(largest, math.sqrt(variance))
    return w, largest


def _solve(problem: _Problem, noise_factor: float, deadline: float) -> _Solution:
    """Fit in the determined subspace; standard errors from the residuals (module docstring).

    1. Unconstrained fits from every start, used only for the noise level of each residual
       group (where they let undetermined parameters run off, their residuals are still the
       noise).
    2. From every start, a weighted fit restricted to the determined directions; the earliest
       start (static-range mean, then nominal) wins unless another one fits clearly better
       (weighted cost lower by more than ``noise_factor²``).
    3. A parameter counts as determined when the undetermined directions at the solution
       could bias it by less than one standard error, for deviations from nominal of up to
       ``_PRIOR_DEVIATION`` in scaled units; the others are reported, with NaN standard error.
    """
    n_par = len(problem.names)
    ones = np.ones(problem.groups.size)
    loose = [
        _gauss_newton(problem, start.copy(), ones, None, deadline)[0] for start in problem.starts
    ]
    best = min(loose, key=lambda p: _cost(problem.model(p)[0], ones))
    w, noise = _noise(problem.model(best)[0], problem.groups, n_par, problem.apart)
    threshold = (noise_factor * noise) ** 2
    fits = [
        _gauss_newton(problem, start.copy(), w, threshold, deadline) for start in problem.starts
    ]
    costs = [_cost(problem.model(p)[0], w) for p, _ in fits]
    # weighted costs are χ² when the noise is known; noise-free data leave no tolerance
    worst = min(costs) * (1.0 + 1e-9) + (noise_factor**2 if noise > 0.0 else 0.0)
    p, converged = next(fit for fit, cost in zip(fits, costs, strict=True) if cost <= worst)
    if not converged:
        raise FTCalibrationError(
            f"{problem.label}: the fit did not converge in {_MAX_ITERATIONS} iterations. "
            "Fix: check the units (N, N·m) and that f_ref_norm is the magnitude of the load"
        )
    r, J = problem.model(p)
    basis = _determined(problem, J, threshold)
    rank = basis.shape[1]
    dof = r.size - rank
    if rank and dof < 1:
        raise FTCalibrationError(
            f"too few rows for {problem.label}: {r.size} residual(s) for {rank} determined "
            f"parameter(s); a standard error needs at least {rank + 1}. Fix: add no-load "
            "(load = none) or known-load rows"
        )
    std = np.zeros(n_par)
    if rank:
        A = (J * problem.scale * np.sqrt(w)[:, None]) @ basis
        cov = basis @ np.linalg.pinv(A.T @ A) @ basis.T * (_cost(r, w) / dof)
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None)) * problem.scale
    undetermined = np.sqrt(np.clip(1.0 - np.sum(basis**2, axis=1), 0.0, None))
    held = (undetermined > 1e-7) & (undetermined * _PRIOR_DEVIATION * problem.scale >= std)
    std[held] = np.nan
    held_names = tuple(name for name, h in zip(problem.names, held, strict=True) if h)
    return _Solution(p, std, r, held_names)


def _load_scale(values: NDArray[np.float64]) -> float:
    """Median load magnitude (N or N·m) over loaded rows; 1 when there is none."""
    values = values[np.isfinite(values) & (values > 0.0)]
    return float(np.median(values)) if values.size else 1.0


def _linear_axis(
    axis: str,
    raw: NDArray[np.float64],
    ref: NDArray[np.float64],
    kind: NDArray[np.int64],
    load_scale: float,
) -> _Problem:
    """``raw = gain · ref + bias`` on one axis (``ref = 0`` on no-load rows)."""

    def model(p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        r = raw - (p[1] * ref + p[0])
        return r, np.column_stack([-np.ones_like(ref), -ref])

    return _Problem(
        label=f"axis {axis}",
        names=(f"bias_{axis}", f"gain_{axis}"),
        model=model,
        groups=kind,
        scale=np.array([load_scale, 1.0]),
        starts=[np.array([0.0, 1.0])],
    )


def _force_joint(
    raw_lin: NDArray[np.float64],
    ref_lin: NDArray[np.float64],
    kind_lin: NDArray[np.int64],
    raw_mag: NDArray[np.float64],
    f_norm: NDArray[np.float64],
    load_scale: float,
) -> _Problem:
    """The three force axes together: linear rows plus the magnitude (ellipsoid) rows.

    Parameters ``[bias_fx, bias_fy, bias_fz, gain_fx, gain_fy, gain_fz]``. Magnitude residual
    ``‖y‖ − |f|`` with ``y = (raw − bias)/gain``: ``∂/∂bias_j = −y_j/(gain_j ‖y‖)``,
    ``∂/∂gain_j = −y_j²/(gain_j ‖y‖)``.
    """
    n_lin, n_mag = raw_lin.shape[0], raw_mag.shape[0]

    def model(p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        bias, gain = p[:3], p[3:]
        J = np.zeros((3 * n_lin + n_mag, 6))
        r_lin = raw_lin - (gain * ref_lin + bias)
        for j in range(3):
            rows = slice(j * n_lin, (j + 1) * n_lin)
            J[rows, j] = -1.0
            J[rows, 3 + j] = -ref_lin[:, j]
        y = (raw_mag - bias) / gain
        norm = np.linalg.norm(y, axis=1)
        safe = np.maximum(norm, 1e-300)[:, None]
        J[3 * n_lin :, :3] = -y / (gain * safe)
        J[3 * n_lin :, 3:] = -(y**2) / (gain * safe)
        return np.concatenate([r_lin.T.ravel(), norm - f_norm]), J

    groups = np.concatenate([kind_lin + 2 * j for j in range(3)] + [np.full(n_mag, 6)])
    nominal = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    starts = [nominal]
    none_rows = raw_lin[kind_lin == 0]
    if none_rows.shape[0]:  # the static range already gives the biases: start there
        starts.insert(0, np.concatenate([none_rows.mean(axis=0), np.ones(3)]))
    ellipsoid = _ellipsoid_start(raw_mag, f_norm)
    if ellipsoid is not None:
        starts.append(ellipsoid)
    return _Problem(
        label="force axes (fx, fy, fz)",
        names=tuple(f"bias_{a}" for a in FORCE_AXES) + tuple(f"gain_{a}" for a in FORCE_AXES),
        model=model,
        groups=groups,
        scale=np.array([load_scale] * 3 + [1.0] * 3),
        starts=starts,
        apart=frozenset({6}),  # magnitude residuals: noise along the load, not per axis
    )


def _ellipsoid_start(
    raw: NDArray[np.float64], f_norm: NDArray[np.float64]
) -> NDArray[np.float64] | None:
    """Algebraic fit ``Σ a_j x_j² + c_j x_j + d = |f|²`` (linear in a, c, d), as a start.

    ``a_j = 1/gain_j²`` and ``c_j = −2 bias_j/gain_j²``; None when it gives no ellipsoid."""
    if raw.shape[0] < 7:
        return None
    with np.errstate(over="ignore"):
        design = np.column_stack([raw**2, raw, np.ones(raw.shape[0])])
        target = f_norm**2
    if not (np.all(np.isfinite(design)) and np.all(np.isfinite(target))):
        return None  # never hand LAPACK an overflow (it may not return)
    coef = np.linalg.lstsq(design, target, rcond=1e-12)[0]
    a, c = coef[:3], coef[3:6]
    if not np.all(np.isfinite(coef)) or np.any(a <= 0.0):
        return None
    gain = 1.0 / np.sqrt(a)
    if np.any(gain < 1e-3) or np.any(gain > 1e3):
        return None
    return np.concatenate([-c / (2.0 * a), gain])


def fit_ft_calibration(samples: FTSamples, *, noise_factor: float = NOISE_FACTOR) -> FTCalibration:
    """Identify per-axis bias and gain from ``samples`` (see the module docstring).

    ``noise_factor`` sets the identifiability test (a parameter direction must change the
    residuals by more than this many noise levels per row). Raises
    :class:`FTCalibrationError` when there are too few rows for a standard error.
    """
    if not (math.isfinite(noise_factor) and noise_factor >= 0.0):
        raise FTCalibrationError(f"noise_factor = {noise_factor}: must be finite and >= 0")
    _check_limits(  # so that no square overflows: LAPACK may never return from one
        samples,
        np.full(6, _NUMERIC_LIMIT),
        f"beyond {_NUMERIC_LIMIT:g} (N, N·m), more than any F/T sensor reads. Fix: check the"
        " units and the file",
    )
    none, known, magnitude = (samples.rows(kind) for kind in LOAD_KINDS)
    linear = none | known
    raw, ref = samples.wrench_raw, np.where(known[:, None], samples.wrench_ref, 0.0)
    kind = known[linear].astype(np.int64)  # group 0: no-load rows, 1: known-load rows
    force_scale = _load_scale(
        np.concatenate([np.linalg.norm(ref[known, :3], axis=1), samples.f_ref_norm[magnitude]])
    )
    torque_scale = _load_scale(np.linalg.norm(ref[known, 3:], axis=1))

    p = np.array([0.0] * 6 + [1.0] * 6)  # PARAMETER_NAMES order
    std = np.full(12, np.nan)
    held: list[str] = []
    residuals: dict[str, list[NDArray[np.float64]]] = {"force": [], "torque": []}

    problems: list[tuple[str, _Problem]] = []
    if magnitude.any():
        problems.append(
            (
                "force",
                _force_joint(
                    raw[linear, :3],
                    ref[linear, :3],
                    kind,
                    raw[magnitude, :3],
                    samples.f_ref_norm[magnitude],
                    force_scale,
                ),
            )
        )
    for j, axis in enumerate(AXES):
        half = "force" if axis in FORCE_AXES else "torque"
        if half == "force" and magnitude.any():
            continue
        if not linear.any():
            held += [f"bias_{axis}", f"gain_{axis}"]
            continue
        scale = force_scale if half == "force" else torque_scale
        problems.append((half, _linear_axis(axis, raw[linear, j], ref[linear, j], kind, scale)))

    deadline = time.monotonic() + MAX_FIT_SECONDS
    for half, problem in problems:
        try:
            solution = _solve(problem, noise_factor, deadline)
        except np.linalg.LinAlgError as error:
            raise FTCalibrationError(
                f"{problem.label}: the least-squares solve failed ({error}). Fix: check the"
                " units (N, N·m) and the readings"
            ) from None
        for name, value, error in zip(problem.names, solution.p, solution.std, strict=True):
            k = PARAMETER_NAMES.index(name)
            p[k], std[k] = value, error
        held += solution.not_identifiable
        residuals[half].append(solution.residual)

    def rms(parts: Sequence[NDArray[np.float64]]) -> float:
        r = np.concatenate(parts) if parts else np.empty(0)
        return float(np.sqrt(np.mean(r**2))) if r.size else math.nan

    return FTCalibration(
        bias_force=p[0:3],
        bias_torque=p[3:6],
        gain_force=p[6:9],
        gain_torque=p[9:12],
        bias_force_std=std[0:3],
        bias_torque_std=std[3:6],
        gain_force_std=std[6:9],
        gain_torque_std=std[9:12],
        residual_rms_force=rms(residuals["force"]),
        residual_rms_torque=rms(residuals["torque"]),
        rows_none=int(none.sum()),
        rows_known=int(known.sum()),
        rows_magnitude=int(magnitude.sum()),
        not_identifiable=tuple(name for name in PARAMETER_NAMES if name in held),
    )
