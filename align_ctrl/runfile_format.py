"""The run file's columns and records (format: docs/analysis.md, "Run file"): a whole turn
(:class:`RunRecord`, checked) or consecutive samples (:class:`RunChunk`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

REQUIRED_COLUMNS = ("t", "theta", "fx", "fy", "fz", "tx", "ty", "tz")  # a valve recording's
OPTIONAL_COLUMNS = ("zgx", "zgy", "zgz")
# The record's arrays (after t, theta) and their columns: each group is all or none, in the
# order a row is parsed and written.
GROUPS = {
    "force_valve": ("fx", "fy", "fz"),
    "tau_valve": ("tx", "ty", "tz"),
    "z_gripper_valve": OPTIONAL_COLUMNS,
    "q_joints": tuple(f"q{i}" for i in range(1, 8)),
    "tau_joints": tuple(f"tau{i}" for i in range(1, 8)),
    "wrench_wrist": ("wfx", "wfy", "wfz", "wtx", "wty", "wtz"),
}
# What each sensing source ([sensing] source) reads, ``t`` aside.
SOURCE_COLUMNS = {
    "valve": REQUIRED_COLUMNS[1:],
    "wrist": GROUPS["q_joints"] + GROUPS["wrench_wrist"],
    "joints": GROUPS["q_joints"] + GROUPS["tau_joints"],
}


class RunFileError(ValueError):
    """A malformed run file or record; ``row`` (1-based data row), ``line`` (1-based file
    line) and ``column`` are None when the problem is tied to none of them."""

    def __init__(self, message: str, row=None, line=None, column: str | None = None) -> None:
        super().__init__(message)
        self.row, self.line, self.column = row, line, column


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
    """One valve turn, sample by sample (read-only arrays, SI units, frames in the names)."""

    t: NDArray[np.float64]  # sample times, s, (N,), strictly increasing
    theta: NDArray[np.float64]  # gripper contact parameter θ (eq. 4), rad, unwrapped, (N,)
    force_valve: NDArray[np.float64]  # force f_V in {V}, N, (N, 3)
    tau_valve: NDArray[np.float64]  # torque τ_V about p_V in {V}, N·m, (N, 3)
    # Gripper axis z_G in {V} (unit vectors), (N, 3); None: the recording has no kinematics.
    z_gripper_valve: NDArray[np.float64] | None = None
    comments: tuple[str, ...] = field(default=())  # the file's ``#`` preamble, line by line
    q_joints: NDArray[np.float64] | None = None  # the arm's joint positions, rad, (N, 7)
    tau_joints: NDArray[np.float64] | None = None  # joint torques the arm reports, N·m, (N, 7)
    # The wrist F/T (f N, then τ N·m about the flange; wrist-sensor axes; untared), (N, 6).
    wrench_wrist: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "t", _frozen_array("t", self.t, ()))
        n = self.t.shape[0]
        for name in ("theta", *GROUPS):
            if getattr(self, name) is None and name not in ("theta", "force_valve", "tau_valve"):
                continue
            tail = (len(GROUPS[name]),) if name in GROUPS else ()
            value = _frozen_array(name, getattr(self, name), tail)
            set_(self, name, value)
            if value.shape[0] != n:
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
        return int(self.t.shape[0])


@dataclass(frozen=True, eq=False)
class RunChunk:
    """Consecutive samples as :class:`RunStream` yields them: :class:`RunRecord`'s arrays, None
    for columns the file lacks (``theta`` and the valve wrench too)."""

    start: int  # 0-based index of the first sample
    t: NDArray[np.float64]
    lines: NDArray[np.int64]  # 1-based file lines
    theta: NDArray[np.float64] | None = None
    force_valve: NDArray[np.float64] | None = None
    tau_valve: NDArray[np.float64] | None = None
    z_gripper_valve: NDArray[np.float64] | None = None
    q_joints: NDArray[np.float64] | None = None
    tau_joints: NDArray[np.float64] | None = None
    wrench_wrist: NDArray[np.float64] | None = None

    @property
    def samples(self) -> int:
        return int(self.t.shape[0])
