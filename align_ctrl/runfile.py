"""Run files: one recorded (or simulated) valve turn as CSV.

Format
------
Optional comment lines starting with ``#`` (only before the header), then a header row, then
one row per sample. Required columns, in any order:

=========  ====  ============================================================================
column     unit  meaning
=========  ====  ============================================================================
t          s     sample time, strictly increasing
theta      rad   gripper contact parameter θ of eq. (4): rotation of the gripper about its
                 own axis, unwrapped (no 2π jumps)
fx fy fz   N     force f_V measured under the valve, in the valve/sensor frame {V}
tx ty tz   N·m   torque τ_V about the valve centre p_V, in {V}
=========  ====  ============================================================================

Optional: ``zgx zgy zgz``, the gripper axis z_G in {V} (unit vector, e.g. from the robot's
calibrated kinematics) — all three or none. Any other column is ignored.

:func:`read_run` checks everything above and raises :class:`RunFileError`, whose message names
the data row (1-based, header excluded), the file line and the column. :func:`write_run` writes
the same format with every float in its shortest exact (``repr``) form, so a round trip is exact.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "MIN_ROWS",
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "UNIT_NORM_TOLERANCE",
    "RunFileError",
    "RunRecord",
    "read_run",
    "write_run",
]

REQUIRED_COLUMNS = ("t", "theta", "fx", "fy", "fz", "tx", "ty", "tz")
OPTIONAL_COLUMNS = ("zgx", "zgy", "zgz")
MIN_ROWS = 8  # fewer samples than this cannot describe a turn
UNIT_NORM_TOLERANCE = 1e-3  # allowed | |z_G| − 1 |


class RunFileError(ValueError):
    """A run file (or record) is malformed; the message names the row, line and column.

    Attributes ``row`` (1-based data row), ``line`` (1-based file line) and ``column`` are
    ``None`` when the problem is not tied to one of them (e.g. an empty file).
    """

    def __init__(
        self,
        message: str,
        row: int | None = None,
        line: int | None = None,
        column: str | None = None,
    ) -> None:
        super().__init__(message)
        self.row = row
        self.line = line
        self.column = column


def _frozen_array(name: str, value: ArrayLike, shape_tail: tuple[int, ...]) -> NDArray:
    arr = np.array(value, dtype=float)  # a copy: the record owns its data
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        wanted = "(N,)" if not shape_tail else f"(N, {shape_tail[0]})"
        raise RunFileError(f"RunRecord.{name} must have shape {wanted}; got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        index = int(np.flatnonzero(~np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1))[0])
        raise RunFileError(
            f"RunRecord.{name} has a non-finite value at sample {index}; repair or drop it",
            row=index + 1,
        )
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class RunRecord:
    """One valve turn, sample by sample (read-only arrays, SI units, frames in the names).

    Attributes:
        t: Sample times, s, shape (N,), strictly increasing.
        theta: Gripper contact parameter θ (eq. 4), rad, unwrapped, shape (N,).
        force_valve: Force f_V in {V}, N, shape (N, 3).
        tau_valve: Torque τ_V about p_V in {V}, N·m, shape (N, 3).
        z_gripper_valve: Gripper axis z_G in {V} (unit vectors), shape (N, 3), or ``None``
            when the recording has no kinematics.
        comments: Free-text lines kept from (and written to) the file's ``#`` preamble.
    """

    t: NDArray[np.float64]
    theta: NDArray[np.float64]
    force_valve: NDArray[np.float64]
    tau_valve: NDArray[np.float64]
    z_gripper_valve: NDArray[np.float64] | None = None
    comments: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "t", _frozen_array("t", self.t, ()))
        n = self.t.shape[0]
        for name, tail in (("theta", ()), ("force_valve", (3,)), ("tau_valve", (3,))):
            set_(self, name, _frozen_array(name, getattr(self, name), tail))
        if self.z_gripper_valve is not None:
            set_(
                self,
                "z_gripper_valve",
                _frozen_array("z_gripper_valve", self.z_gripper_valve, (3,)),
            )
        for name in ("theta", "force_valve", "tau_valve", "z_gripper_valve"):
            value = getattr(self, name)
            if value is not None and value.shape[0] != n:
                raise RunFileError(
                    f"RunRecord.{name} has {value.shape[0]} samples but t has {n}; "
                    "all arrays must have one row per sample"
                )
        comments = tuple(str(c) for c in self.comments)
        for c in comments:
            if c.splitlines() not in ([], [c]):  # also \x85, \u2028, … end a line
                raise RunFileError(f"RunRecord.comments: one line per entry; got {c!r}")
        set_(self, "comments", comments)

    @property
    def samples(self) -> int:
        """Number of samples N."""
        return int(self.t.shape[0])


def _where(path: Path, row: int, line: int) -> str:
    return f"{path}: data row {row} (file line {line})"


def _parse_cell(path: Path, text: str, row: int, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise RunFileError(
            f"{_where(path, row, line)}, column {column!r}: {text.strip()!r} is not a number",
            row=row,
            line=line,
            column=column,
        ) from None
    if not math.isfinite(value):
        raise RunFileError(
            f"{_where(path, row, line)}, column {column!r}: {text.strip()!r} is not finite;"
            " repair or remove the sample",
            row=row,
            line=line,
            column=column,
        )
    return value


def read_run(path: str | Path) -> RunRecord:
    """Read and validate a run file (format in the module docstring).

    Raises:
        RunFileError: the file is missing, empty, lacks a column, has a non-numeric or
            non-finite cell, a non-increasing ``t``, a z_G that is not a unit vector (within
            :data:`UNIT_NORM_TOLERANCE`), or fewer than :data:`MIN_ROWS` data rows.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RunFileError(f"run file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as error:
        raise RunFileError(f"cannot read run file {path}: {error}") from None
    lines_all = text.splitlines()
    comments: list[str] = []
    first = 0  # 0-based index of the header line
    while first < len(lines_all) and (
        not lines_all[first].strip() or lines_all[first].lstrip().startswith("#")
    ):
        body = lines_all[first].lstrip()
        if body:
            body = body[1:]
            comments.append(body[1:] if body.startswith(" ") else body)
        first += 1
    if first == len(lines_all):
        raise RunFileError(
            f"run file {path} is empty: expected a header line "
            f"{','.join(REQUIRED_COLUMNS)}[,{','.join(OPTIONAL_COLUMNS)}] and data rows"
        )
    reader = csv.reader(lines_all[first:])
    header = [c.strip() for c in next(reader)]
    header_line = first + 1
    duplicates = sorted({c for c in header if header.count(c) > 1})
    if duplicates:
        raise RunFileError(
            f"{path}: header (file line {header_line}) repeats column(s) {duplicates}",
            line=header_line,
            column=duplicates[0],
        )
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise RunFileError(
            f"{path}: header (file line {header_line}) lacks column(s) {missing}; required:"
            f" {', '.join(REQUIRED_COLUMNS)} (optional: {', '.join(OPTIONAL_COLUMNS)})",
            line=header_line,
            column=missing[0],
        )
    present_z = [c for c in OPTIONAL_COLUMNS if c in header]
    if present_z and len(present_z) != len(OPTIONAL_COLUMNS):
        absent = [c for c in OPTIONAL_COLUMNS if c not in header]
        raise RunFileError(
            f"{path}: header (file line {header_line}) has {present_z} but lacks {absent};"
            " give all three z_G columns or none",
            line=header_line,
            column=absent[0],
        )
    wanted = list(REQUIRED_COLUMNS) + present_z
    index = [header.index(c) for c in wanted]

    values: list[list[float]] = []
    lines: list[int] = []
    for cells in reader:
        if not cells or all(not c.strip() for c in cells):
            continue
        row, line = len(values) + 1, first + reader.line_num
        if len(cells) != len(header):
            raise RunFileError(
                f"{_where(path, row, line)}: {len(cells)} cells but the header has"
                f" {len(header)} columns",
                row=row,
                line=line,
            )
        values.append(
            [_parse_cell(path, cells[i], row, line, c) for i, c in zip(index, wanted, strict=True)]
        )
        lines.append(line)

    if len(values) < MIN_ROWS:
        raise RunFileError(
            f"{path}: only {len(values)} data row(s) after the header; a run needs at least"
            f" {MIN_ROWS} samples",
            row=len(values) or None,
        )
    data = np.array(values)
    t = data[:, 0]
    steps = np.diff(t)
    if np.any(steps <= 0.0):
        k = int(np.flatnonzero(steps <= 0.0)[0]) + 1  # 0-based index of the offending sample
        raise RunFileError(
            f"{_where(path, k + 1, lines[k])}, column 't': t = {float(t[k])!r} s is not greater"
            f" than the previous row's {float(t[k - 1])!r} s; t must be strictly increasing",
            row=k + 1,
            line=lines[k],
            column="t",
        )
    z = None
    if present_z:
        z = data[:, 8:11]
        norm_error = np.abs(np.linalg.norm(z, axis=1) - 1.0)
        if np.any(norm_error > UNIT_NORM_TOLERANCE):
            k = int(np.flatnonzero(norm_error > UNIT_NORM_TOLERANCE)[0])
            raise RunFileError(
                f"{_where(path, k + 1, lines[k])}, columns 'zgx', 'zgy', 'zgz': |z_G| ="
                f" {np.linalg.norm(z[k]):.6g}, but z_G must be a unit vector in {{V}} (within"
                f" {UNIT_NORM_TOLERANCE:g})",
                row=k + 1,
                line=lines[k],
                column="zgx",
            )
    return RunRecord(
        t=t,
        theta=data[:, 1],
        force_valve=data[:, 2:5],
        tau_valve=data[:, 5:8],
        z_gripper_valve=z,
        comments=tuple(comments),
    )


def write_run(path: str | Path, record: RunRecord) -> None:
    """Write ``record`` as a run file; floats in shortest exact form (``read_run`` inverts it)."""
    columns = list(REQUIRED_COLUMNS)
    blocks = [record.t[:, None], record.theta[:, None], record.force_valve, record.tau_valve]
    if record.z_gripper_valve is not None:
        columns += OPTIONAL_COLUMNS
        blocks.append(record.z_gripper_valve)
    table = np.hstack(blocks).tolist()  # Python floats: repr is the shortest exact form
    with open(path, "w", newline="", encoding="utf-8") as handle:
        for comment in record.comments:
            handle.write(f"# {comment}\n")
        handle.write(",".join(columns) + "\n")
        handle.writelines(",".join(map(repr, row)) + "\n" for row in table)
