"""The data of an F/T calibration (:class:`FTSamples`): raw readings and what is known about
the load, per row, read from a recording (:func:`read_ft_csv`) and refused where no sensor of
the configured range can give them (:func:`check_physical`)."""

from __future__ import annotations

import math
from array import array as typed_array
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.data_file import DataFile

FORCE_AXES = ("fx", "fy", "fz")
TORQUE_AXES = ("tx", "ty", "tz")
AXES = FORCE_AXES + TORQUE_AXES
REF_COLUMNS = tuple(f"{axis}_ref" for axis in AXES)
LOAD_KINDS = ("none", "known", "magnitude")
CSV_COLUMNS = ("t", *AXES, "load", *REF_COLUMNS, "f_ref_norm")
# Bounds on hostile input (docs/ft_calibration.md, "What is refused"), physical constants:
OVERLOAD_FACTOR = 10.0  # a Mini40 breaks at about 10× its calibrated range (ati_ft.md §4)
MAX_FILE_BYTES = 64 * 2**20  # ~600,000 rows: 10 min at 1 kHz; average or decimate longer ones


class FTCalibrationError(ValueError):
    """Bad calibration data or file; the message names the row/column or field and the fix."""


FT_FILE = DataFile(
    FTCalibrationError,
    label="",
    fix=". Fix: pass the recorded CSV",
    max_bytes=MAX_FILE_BYTES,
    too_big="(~600,000 rows, 10 min at 1 kHz) a calibration needs. Fix: average or decimate"
    " the recording",
    row="row",
    row_fix="one cell per column, empty where not applicable",
)


def first_bad(
    bad: NDArray[np.bool_], columns: Sequence[str], values: NDArray, problem: str
) -> None:
    """Raise for the first True cell of ``bad`` (n, k), in reading order, naming row and column."""
    if bad.any():
        i, j = divmod(int(np.argmax(bad.ravel())), bad.shape[1])
        raise FTCalibrationError(
            f"row {i + 1}, column {columns[j]}: {problem} (got {values[i, j]})"
        )


@dataclass(frozen=True)
class FTSamples:
    """Raw readings ``wrench_raw`` (n, 6; N, N·m, sensor frame) with a ``load`` label per row
    (none, known, magnitude), the true wrench on ``known`` rows and the true force magnitude
    (N) on ``magnitude`` rows (NaN elsewhere), and optional times (s, not used by the fit).
    Validated on construction; errors name the 1-based row and the column."""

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
        t = None if self.t is None else np.array(self.t, dtype=float)
        shapes = {"wrench_ref": (ref, (n, 6)), "f_ref_norm": (norm, (n,)), "t": (t, (n,))}
        for name, (value, shape) in shapes.items():
            if value is not None and value.shape != shape:
                raise FTCalibrationError(f"{name} must have shape {shape}; got {value.shape}")
        _check_cells(raw, self.load, np.array(load), ref, norm, t)
        values = (raw, load, ref, norm, t)
        for name, value in zip((f.name for f in fields(self)), values, strict=True):
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, name, value)

    def rows(self, kind: str) -> NDArray[np.bool_]:
        """Mask of the rows with load label ``kind``."""
        return np.array([label == kind for label in self.load], dtype=bool)


def _check_cells(raw, labels, kind, ref, norm, t) -> None:
    """Finite readings, a known label, and the references each row's label needs and no others."""
    first_bad(~np.isfinite(raw), AXES, raw, "raw reading is empty or not finite")
    if t is not None:
        first_bad(~np.isfinite(t)[:, None], ("t",), t[:, None], "time is not finite")
    valid = np.isin(kind, LOAD_KINDS)
    if not valid.all():
        i = int(np.argmin(valid))
        raise FTCalibrationError(
            f"row {i + 1}, column load: unknown label {labels[i]!r}; use none, known or magnitude"
        )
    known, magnitude = (kind == "known")[:, None], (kind == "magnitude")[:, None]
    norms, N = norm[:, None], ("f_ref_norm",)
    need_ref, empty = "needed for load = known, but empty or not finite", "must be empty unless"
    need_norm = "needed for load = magnitude: a finite force magnitude > 0 N"
    for bad, columns, values, problem in (
        (known & ~np.isfinite(ref), REF_COLUMNS, ref, need_ref),
        (~known & ~np.isnan(ref), REF_COLUMNS, ref, f"{empty} load = known"),
        (magnitude & ~(np.isfinite(norms) & (norms > 0.0)), N, norms, need_norm),
        (~magnitude & ~np.isnan(norms), N, norms, f"{empty} load = magnitude"),
    ):
        first_bad(bad, columns, values, problem)


def read_ft_csv(path: str | Path) -> FTSamples:
    """Read :class:`FTSamples` from a CSV of :data:`CSV_COLUMNS` (``fx … tz`` and ``load``
    required; cells that do not apply stay empty; docs/ft_calibration.md, "CSV input"); a
    label's missing reference column is named."""
    path = Path(path)
    with FT_FILE.reader(path) as reader:
        values, load = _read_columns(path, reader, _read_header(path, reader))
    if not load:
        raise FTCalibrationError(f"{path} has a header but no data rows")
    labels = [label.strip().lower() for label in load]
    for kind, needed in (("known", REF_COLUMNS), ("magnitude", ("f_ref_norm",))):
        for name in needed:
            if kind in labels and name not in values:
                raise FTCalibrationError(
                    f"{path}: row {labels.index(kind) + 1}, column {name}: the column is missing,"
                    f" and load = {kind} rows need it. Fix: add the column"
                )
    ref = None
    if any(name in values for name in REF_COLUMNS):
        n = len(load)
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


def _read_header(path: Path, reader: Iterator[list[str]]) -> list[str]:
    """The header's column names (lower case), each known, once, and the required ones there."""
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
    return header


def _read_columns(
    path: Path, reader: Iterator[list[str]], header: list[str]
) -> tuple[dict[str, NDArray[np.float64]], list[str]]:
    """The numeric columns (NaN for an empty cell) and the load labels, parsed as read."""
    index = {name: k for k, name in enumerate(header)}
    columns = {name: typed_array("d") for name in header if name != "load"}
    load: list[str] = []
    labels_seen: dict[str, str] = {}  # interned labels: one string per distinct label
    for row, record in enumerate(reader, start=1):
        FT_FILE.check_row(path, row, record, len(header))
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
    values = {name: np.frombuffer(column, dtype=float).copy() for name, column in columns.items()}
    return values, load


def check_physical(
    samples: FTSamples, sensor_range: ArrayLike, factor: float = OVERLOAD_FACTOR
) -> None:
    """Refuse readings beyond ``factor`` × ``sensor_range`` (6,; N, N·m, ``[world.sensor]
    range``) of their axis: the transducer breaks first (a unit error, a corrupt file)."""
    span = np.asarray(sensor_range, dtype=float)
    if span.shape != (6,) or not np.all(np.isfinite(span) & (span > 0)):
        raise FTCalibrationError(f"sensor range {sensor_range!r}: needs 6 finite values > 0")
    limits = ", ".join(f"{a} {v:g}" for a, v in zip(AXES, factor * span, strict=True))
    check_limits(
        samples,
        factor * span,
        f"beyond {factor:g}× the sensor's range ([world.sensor] range = {span.tolist()}; limits"
        f" {limits} N, N·m): not a physical reading (a Mini40 breaks at about 10× its range)."
        " Fix: check the units (N, N·m) and the file, or set the sensor's range",
    )


def check_limits(samples: FTSamples, limit: NDArray[np.float64], problem: str) -> None:
    """Raise for the first raw / reference cell beyond ``limit`` (6,), naming row and column."""
    with np.errstate(invalid="ignore"):
        first_bad(np.abs(samples.wrench_raw) > limit, AXES, samples.wrench_raw, problem)
        first_bad(np.abs(samples.wrench_ref) > limit, REF_COLUMNS, samples.wrench_ref, problem)
        norm = samples.f_ref_norm[:, None]
        first_bad(norm > float(np.max(limit[:3])), ("f_ref_norm",), norm, problem)
