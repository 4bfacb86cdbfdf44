"""The pose file of a kinematic calibration: a CSV of ``q1..q7`` (rad), ``px, py, pz`` (m) and
``qx, qy, qz, qw`` (R_base_tool, scalar last), read into :class:`PoseData`."""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.data_file import DataFile
from align_ctrl.kinematics import N_JOINTS

POSE_CSV_COLUMNS = (*(f"q{i}" for i in range(1, N_JOINTS + 1)), "px", "py", "pz")
POSE_CSV_COLUMNS += ("qx", "qy", "qz", "qw")


class PoseFileError(ValueError):
    """A pose CSV is malformed; the message names the row and column."""


POSE_FILE = DataFile(
    PoseFileError,
    label="pose file ",
    fix="; give the pose CSV",
    max_bytes=64 * 2**20,
    too_big="a pose file can need (~250,000 poses). Fix: give the pose CSV (a calibration"
    " records tens to hundreds of poses)",
    row="data row",
    row_fix="one value per column",
)


@dataclass(frozen=True)
class PoseData:
    """Joint readings ``q`` (N, 7; rad) and measured tool poses (N, 3; m and N, 3, 3), base."""

    q: NDArray[np.float64]
    p_base_tool: NDArray[np.float64]
    R_base_tool: NDArray[np.float64]

    def __post_init__(self) -> None:
        n = len(self.q)
        shapes = {"q": (n, N_JOINTS), "p_base_tool": (n, 3), "R_base_tool": (n, 3, 3)}
        for name, want in shapes.items():
            if (got := getattr(self, name).shape) != want:
                raise ValueError(f"PoseData.{name} must have shape {want}; got {got}")


def read_pose_csv(path: str | Path) -> PoseData:
    """Read a pose file (other columns ignored); errors name the file, data row and column."""
    path = Path(path)
    with POSE_FILE.reader(path) as reader:
        records = list(reader)
    width, columns = _pose_header(path, records)
    rows = [_pose_row(path, i, record, width, columns) for i, record in enumerate(records[1:], 1)]
    if not rows:
        raise PoseFileError(f"{path} has a header but no data rows; record one row per pose")
    if len(rows) < 2:
        raise PoseFileError(f"{path}: needs at least 2 data rows, found {len(rows)}")
    data = np.array(rows)
    rotations = np.array([pin.Quaternion(r[13], r[10], r[11], r[12]).matrix() for r in data])
    return PoseData(q=data[:, :7], p_base_tool=data[:, 7:10], R_base_tool=rotations)


def _pose_header(path: Path, records: list[list[str]]) -> tuple[int, list[int]]:
    """The header's width and the index of each of :data:`POSE_CSV_COLUMNS` in it."""
    if not records:
        raise PoseFileError(
            f"{path} is empty; it needs a header ({', '.join(POSE_CSV_COLUMNS)}) and one row"
            " per pose"
        )
    header = [name.strip() for name in records[0]]
    if missing := [c for c in POSE_CSV_COLUMNS if c not in header]:
        raise PoseFileError(
            f"{path}: missing column(s) {', '.join(missing)}; the header needs "
            f"{', '.join(POSE_CSV_COLUMNS)}"
        )
    if doubled := [c for c in POSE_CSV_COLUMNS if header.count(c) > 1]:
        raise PoseFileError(f"{path}: column {doubled[0]} appears more than once in the header")
    return len(header), [header.index(c) for c in POSE_CSV_COLUMNS]


def _pose_row(path: Path, index: int, record: list[str], width: int, columns: list[int]) -> list:
    """Data row ``index`` as q1..q7, px..pz and the normalised quaternion qx..qw."""
    POSE_FILE.check_row(path, index, record, width)
    values = []
    for column, k in zip(POSE_CSV_COLUMNS, columns, strict=True):
        cell = record[k].strip()
        try:
            value = float(cell)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise PoseFileError(
                f"{path}: data row {index} (line {index + 1}), column {column}:"
                f" {cell!r} is not a finite number"
            )
        values.append(value)
    quat = np.array(values[10:14])
    norm = float(np.linalg.norm(quat))
    if not abs(norm - 1.0) <= 1e-3:
        raise PoseFileError(
            f"{path}: data row {index} (line {index + 1}), columns qx..qw: quaternion"
            f" norm {norm:.6g} is not 1 (tolerance 1e-3)"
        )
    return values[:10] + list(quat / norm)


def write_pose_csv(path: str | Path | io.TextIOBase, data: PoseData) -> None:
    """Write :class:`PoseData` as :func:`read_pose_csv` reads it (to a path or a text stream)."""
    if not isinstance(path, io.TextIOBase):
        with open(path, "w", newline="", encoding="utf-8") as handle:
            return write_pose_csv(handle, data)
    writer = csv.writer(path)
    writer.writerow(POSE_CSV_COLUMNS)
    for q, p, R in zip(data.q, data.p_base_tool, data.R_base_tool, strict=True):
        xyzw = pin.Quaternion(np.asarray(R)).normalized().coeffs()
        writer.writerow([repr(float(v)) for v in (*q, *p, *xyzw)])
