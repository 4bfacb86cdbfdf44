"""Run files: one valve turn as CSV (format: docs/analysis.md, "Run file"), read and checked
(errors name the data row, the file line and the column) and written exactly (shortest repr)."""

from __future__ import annotations

import csv
import math
import os
import stat
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from align_ctrl.runfile_format import (
    GROUPS,
    OPTIONAL_COLUMNS,
    REQUIRED_COLUMNS,
    SOURCE_COLUMNS,
    RunChunk,
    RunFileError,
    RunRecord,
)

_GROUP_WHAT = {
    "force_valve": "the valve F/T columns",
    "tau_valve": "the valve F/T columns",
    "z_gripper_valve": "the three z_G columns",
    "q_joints": "the seven joint positions",
    "tau_joints": "the seven joint torques",
    "wrench_wrist": "the six wrist F/T columns",
}
MIN_ROWS = 8  # fewer samples than this cannot describe a turn
UNIT_NORM_TOLERANCE = 1e-3  # allowed | |z_G| − 1 |
# Guards against what cannot be one contact phase (not physical limits): 1e8 samples are 28 h
# at 1 kHz; 16 GiB is ~90 million rows of 11 columns.
MAX_SAMPLES = 100_000_000
MAX_FILE_BYTES = 16 * 2**30
MAX_LINE_BYTES = 2**20  # a longer line is binary data, not a CSV row
MAX_COMMENT_LINES = 100_000
CHUNK_ROWS = 65_536  # samples per RunChunk (RunStream)
_BLOCK_BYTES = 4 * 2**20
_BOM = b"\xef\xbb\xbf"  # UTF-8 byte order mark (Excel writes one)
_MCAP_MAGIC = b"\x89MCAP"
SOURCES_HELP = (  # what each sensing source needs, for the messages
    "valve: theta, fx, fy, fz, tx, ty, tz (optional: zgx, zgy, zgz);"
    " wrist: q1 … q7, wfx, wfy, wfz, wtx, wty, wtz; joints: q1 … q7, tau1 … tau7"
)


def _row_error(path: Path, row: int, line: int, column: str | None, what: str, shown=None):
    """The error at data row ``row``, file line ``line`` and ``column`` (None: the whole row)."""
    where = f"{path}: data row {row} (file line {line})"
    if column is not None:
        where += f", {shown or f'column {column!r}'}"
    return RunFileError(f"{where}: {what}", row=row, line=line, column=column)


def _parse_cell(path: Path, text: str, row: int, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _row_error(path, row, line, column, f"{text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        what = f"{text.strip()!r} is not finite; repair or remove the sample"
        raise _row_error(path, row, line, column, what)
    return value


def _describe_mcap(head: bytes) -> str:
    """What an MCAP file is, from its header record's library string."""
    from align_ctrl.runlog import LIBRARY

    # magic (8), opcode 0x01, record length (8), profile (uint32 length + bytes), library (same)
    try:
        at = 8 + 1 + 8
        size = int.from_bytes(head[at : at + 4], "little")
        at += 4 + size
        size = int.from_bytes(head[at : at + 4], "little")
        library = head[at + 4 : at + 4 + size].decode("utf-8")
    except (IndexError, UnicodeDecodeError):
        library = ""
    if library.startswith(LIBRARY):
        return (
            "is a closed-loop run log (MCAP, from `--log`), not a run file: it has no θ column"
            " and its wrench is in the sensor frame"
        )
    return "is an MCAP file, not a run file"


class RunStream:
    """A run file read as :class:`RunChunk` s of at most ``chunk_rows`` samples, in memory
    bounded by the chunk; the header is checked on construction (a context manager).

    :attr:`progress`, if set, is called as ``progress(bytes_read, size_bytes)`` after every
    block. ``source`` (``[sensing] source``) is required of the header and only its columns are
    read; None: every known column present (:attr:`sources` says which sources are complete)."""

    def __init__(
        self, path: str | Path, chunk_rows: int = CHUNK_ROWS, *, source: str | None = None
    ) -> None:
        self.path = path = Path(path)
        self.chunk_rows = max(1, int(chunk_rows))
        self.progress: Callable[[int, int], None] | None = None
        try:
            self._handle = open(path, "rb")  # noqa: SIM115 - closed by close()
        except FileNotFoundError:
            raise RunFileError(f"run file {path} does not exist") from None
        except IsADirectoryError:
            raise RunFileError(f"run file {path} is a directory; give a run file (.csv)") from None
        except OSError as error:
            raise RunFileError(f"cannot read run file {path}: {error.strerror or error}") from None
        try:
            info = os.fstat(self._handle.fileno())
            self.size_bytes = int(info.st_size) if stat.S_ISREG(info.st_mode) else 0
            if self.size_bytes > MAX_FILE_BYTES:
                raise RunFileError(
                    f"run file {path} has {self.size_bytes / 2**30:.1f} GiB, more than the"
                    f" {MAX_FILE_BYTES / 2**30:.0f} GiB one contact phase can take; split it"
                    " into contact phases (one per turn direction)"
                )
            self.bytes_read = self.samples = 0  # samples: yielded so far
            self._carry, self._next_line = b"", 1  # the file line of the next line handed out
            self._eof = self._done = False
            self._first_block = True
            self._last_t: float | None = None
            self._read_header(source)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> RunStream:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._handle.close()

    def require(self, source: str) -> None:
        """Refuse a file without the columns ``source`` reads, naming them and the fix."""
        if source not in SOURCE_COLUMNS:
            raise RunFileError(
                f"unknown sensing source {source!r}; one of {', '.join(SOURCE_COLUMNS)}"
            )
        if source in self.sources:
            return
        missing = [c for c in SOURCE_COLUMNS[source] if c not in self.header]
        why = {
            "valve": "the valve F/T's θ and wrench",
            "wrist": "the joint positions (the gripper's pose) and the wrist F/T",
            "joints": "the joint positions (J(q) and the gravity g(q) need them) and the"
            " joint torques",
        }[source]
        shown = ", ".join(missing) if len(missing) <= 8 else f"{missing[0]} … {missing[-1]}"
        if self.sources:
            fix = (
                f"this file has the columns of sensing.source ="
                f" {' / '.join(repr(s) for s in self.sources)}. Fix: analyse it as that"
                f" (--sensing {self.sources[0]}, or [sensing] source in --config), or record"
                f" the missing columns ({SOURCES_HELP})"
            )
        else:
            fix = f"nor has it the columns of another source. Fix: record {SOURCES_HELP}"
        raise RunFileError(
            f"{self.path}: sensing.source = {source!r} reads {why}, but the header (file line"
            f" {self.header_line}) lacks column(s) {shown}; {fix}",
            line=self.header_line,
            column=missing[0],
        )

    def _read_block(self) -> tuple[int, list[str]] | None:
        """The next whole lines (first file line, decoded lines), or None at the end."""
        while True:
            if self._eof:
                if not self._carry:
                    return None
                data, self._carry = self._carry, b""
            else:
                try:
                    more = self._handle.read(_BLOCK_BYTES)
                except OSError as error:
                    raise RunFileError(
                        f"cannot read run file {self.path}: {error.strerror or error}"
                    ) from None
                self.bytes_read += len(more)
                if self.progress is not None and more:
                    self.progress(self.bytes_read, self.size_bytes)
                if self._first_block:
                    self._first_block = False
                    if more.startswith(_MCAP_MAGIC):
                        raise RunFileError(
                            f"run file {self.path} {_describe_mcap(more)}; analyze reads CSV"
                            " run files (columns t, theta, fx, fy, fz, tx, ty, tz; see"
                            " docs/analysis.md)"
                        )
                    if more.startswith(_BOM):
                        more = more[len(_BOM) :]
                if not more:
                    self._eof = True
                    continue
                data = self._carry + more
                cut = data.rfind(b"\n")
                if cut < 0:
                    cut = data.rfind(b"\r")
                if cut < 0:
                    self._carry = data
                    if len(data) > MAX_LINE_BYTES:
                        raise RunFileError(
                            f"{self.path}: file line {self._next_line} is longer than"
                            f" {MAX_LINE_BYTES // 2**20} MiB: not a run file (binary data?)",
                            line=self._next_line,
                        )
                    continue
                data, self._carry = data[: cut + 1], data[cut + 1 :]
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError as error:
                line = self._next_line + data.count(b"\n", 0, error.start)
                raise RunFileError(
                    f"{self.path}: file line {line} is not UTF-8 text (byte"
                    f" 0x{data[error.start]:02x}); a run file is UTF-8 CSV: save it as UTF-8",
                    line=line,
                ) from None
            lines = text.splitlines()
            first = self._next_line
            self._next_line += len(lines)
            return first, lines

    def _read_header(self, source: str | None) -> None:
        header_line, lines = self._read_preamble()
        header = [c.strip() for c in next(csv.reader([lines[0]]))]
        self.header, self.header_line = header, header_line
        self._check_groups()
        need = {name: ("t", *cols) for name, cols in SOURCE_COLUMNS.items()}
        lacking = {name: [c for c in cols if c not in header] for name, cols in need.items()}
        self.sources = tuple(name for name, lack in lacking.items() if not lack)
        if source is not None and "t" in header:
            self.require(source)
        if not self.sources:
            missing = min(lacking.values(), key=len)
            shown = ",".join(header)
            shown = shown if len(shown) <= 80 and shown.isprintable() else repr(shown[:80])
            raise self._header_error(
                f"lacks column(s) {missing}; required: t and the columns of one sensing source:"
                f" {SOURCES_HELP}; the header reads {shown}",
                missing[0],
            )
        # With a source, only its columns are read (the others may hold anything).
        wanted = set(header) if source is None else set(SOURCE_COLUMNS[source])
        if source == "valve":
            wanted.update(OPTIONAL_COLUMNS)
        wanted &= set(header)
        self.has_z = OPTIONAL_COLUMNS[0] in wanted
        self.columns = ("t",) + (("theta",) if "theta" in wanted else ())
        self._slices: dict[str, slice] = {}
        for group, columns in GROUPS.items():
            if columns[0] in wanted:
                self._slices[group] = slice(len(self.columns), len(self.columns) + len(columns))
                self.columns += columns
        self._index = [header.index(c) for c in self.columns]
        self._pending: tuple[int, list[str]] | None = (header_line + 1, lines[1:])

    def _read_preamble(self) -> tuple[int, list[str]]:
        """Read the ``#`` comments (into :attr:`comments`) before the header: the header's
        file line and the lines of its block from it on."""
        comments: list[str] = []
        while True:
            block = self._read_block()
            if block is None:
                raise RunFileError(
                    f"run file {self.path} is empty: expected a header line "
                    f"{','.join(REQUIRED_COLUMNS)}[,{','.join(OPTIONAL_COLUMNS)}] and data rows"
                )
            first, lines = block
            for k, text in enumerate(lines):
                body = text.lstrip()
                if body and not body.startswith("#"):
                    self.comments = tuple(comments)
                    return first + k, lines[k:]
                if body:  # "# text" or "#text": "text"
                    comments.append(body[1:].removeprefix(" "))
                    if len(comments) > MAX_COMMENT_LINES:
                        raise RunFileError(
                            f"{self.path}: more than {MAX_COMMENT_LINES} comment lines before"
                            " the header: not a run file",
                            line=first + k,
                        )

    def _check_groups(self) -> None:
        """Refuse a header with a repeated column, or with part of a group of columns."""
        header = self.header
        duplicates = sorted({c for c in header if header.count(c) > 1})
        if duplicates:
            raise self._header_error(f"repeats column(s) {duplicates}", duplicates[0])
        for group, columns in GROUPS.items():
            present = [c for c in columns if c in header]
            if present and len(present) != len(columns):
                absent = [c for c in columns if c not in header]
                lacks = "lacks" if group == "z_gripper_valve" else "lacks column(s)"
                what = f"has {present} but {lacks} {absent}; give {_GROUP_WHAT[group]} all or none"
                raise self._header_error(what, absent[0])

    def _header_error(self, what: str, column: str) -> RunFileError:
        """The error in the header, at ``column``."""
        line = self.header_line
        return RunFileError(
            f"{self.path}: header (file line {line}) {what}", line=line, column=column
        )

    def _parse_slow(self, first: int, lines: list[str]) -> tuple[list[list[float]], list[int]]:
        """Cell by cell, to name the first bad one exactly (the fast path's fallback)."""
        values: list[list[float]] = []
        numbers: list[int] = []
        reader = csv.reader(lines)
        width = len(self.header)
        for cells in reader:
            if not cells or all(not c.strip() for c in cells):
                continue
            row, line = self.samples + len(values) + 1, first + reader.line_num - 1
            if len(cells) != width:
                what = f"{len(cells)} cells but the header has {width} columns"
                raise _row_error(self.path, row, line, None, what)
            pairs = zip(self._index, self.columns, strict=True)
            values.append([_parse_cell(self.path, cells[i], row, line, c) for i, c in pairs])
            numbers.append(line)
        return values, numbers

    def _parse(self, first: int, lines: list[str]) -> tuple[NDArray, NDArray]:
        """(values (m, columns), file lines (m,)) of the data rows among ``lines``."""
        keep = [i for i, text in enumerate(lines) if text and not text.isspace()]
        width = len(self.header)
        try:
            cells = [lines[i].split(",") for i in keep]
            if any(len(c) != width for c in cells):
                raise ValueError("ragged rows")
            table = np.array(cells, dtype=float).reshape(len(keep), width)[:, self._index]
            if not np.isfinite(table).all():
                raise ValueError("non-finite cells")
            numbers = first + np.asarray(keep, dtype=np.int64)
        except ValueError:
            values, kept = self._parse_slow(first, lines)
            table = np.array(values, dtype=float).reshape(len(values), len(self.columns))
            numbers = np.asarray(kept, dtype=np.int64)
        return table, numbers

    def _check(self, table: NDArray, numbers: NDArray) -> None:
        """Refuse a ``t`` that does not increase, or a z_G that is not a unit vector."""
        t = table[:, 0]
        last = -math.inf if self._last_t is None else self._last_t
        previous = np.concatenate([[last], t[:-1]])
        bad = np.flatnonzero(~(t > previous))
        if bad.size:
            k = int(bad[0])
            what = (
                f"t = {float(t[k])!r} s is not greater than the previous row's"
                f" {float(previous[k])!r} s; t must be strictly increasing"
            )
            raise _row_error(self.path, self.samples + k + 1, int(numbers[k]), "t", what)
        if self.has_z:
            z = table[:, self._slices["z_gripper_valve"]]
            bad = np.flatnonzero(~(np.abs(np.linalg.norm(z, axis=1) - 1.0) <= UNIT_NORM_TOLERANCE))
            if bad.size:
                k = int(bad[0])
                what = (
                    f"|z_G| = {np.linalg.norm(z[k]):.6g}, but z_G must be a unit vector in {{V}}"
                    f" (within {UNIT_NORM_TOLERANCE:g})"
                )
                shown = "columns 'zgx', 'zgy', 'zgz'"
                row, line = self.samples + k + 1, int(numbers[k])
                raise _row_error(self.path, row, line, "zgx", what, shown)

    def _chunk(self, table: NDArray, numbers: NDArray) -> RunChunk:
        self._check(table, numbers)
        if self.samples + table.shape[0] > MAX_SAMPLES:
            raise RunFileError(
                f"{self.path}: more than {MAX_SAMPLES:,} samples (file line"
                f" {int(numbers[-1])}): not one contact phase; split the file into runs"
                " of one turn direction each",
                line=int(numbers[-1]),
            )
        arrays = {name: table[:, cut] for name, cut in self._slices.items()}
        if "theta" in self.columns:
            arrays["theta"] = table[:, 1]
        chunk = RunChunk(self.samples, table[:, 0], numbers, **arrays)
        self.samples += table.shape[0]
        self._last_t = float(table[-1, 0])
        return chunk

    def __iter__(self) -> Iterator[RunChunk]:
        if self._done:
            raise RuntimeError(f"{self.path} was already read; open a new RunStream")
        self._done = True
        tables, numbers, held = [], [], 0  # parsed rows not yet yielded
        while True:
            block = self._pending if self._pending is not None else self._read_block()
            self._pending = None
            if block is None:
                break
            table, lines = self._parse(*block)
            tables.append(table)
            numbers.append(lines)
            held += table.shape[0]
            while held >= self.chunk_rows:
                table, lines = np.concatenate(tables), np.concatenate(numbers)
                n = self.chunk_rows
                yield self._chunk(table[:n], lines[:n])
                tables, numbers, held = [table[n:]], [lines[n:]], table.shape[0] - n
        if held:
            yield self._chunk(np.concatenate(tables), np.concatenate(numbers))
        if self.samples < MIN_ROWS:
            raise RunFileError(
                f"{self.path}: only {self.samples} data row(s) after the header; a run needs at"
                f" least {MIN_ROWS} samples",
                row=self.samples or None,
            )


def read_run(path: str | Path) -> RunRecord:
    """Read and check a whole valve recording into memory (large files: :class:`RunStream`)."""
    with RunStream(path) as stream:  # every column: a RunRecord keeps them all
        stream.require("valve")
        chunks = list(stream)
    arrays = {}
    for name in ("t", "theta", *GROUPS):
        parts = [getattr(c, name) for c in chunks]
        arrays[name] = None if parts[0] is None else np.concatenate(parts)
    return RunRecord(**arrays, comments=stream.comments)


def write_run(path: str | Path, record: RunRecord) -> None:
    """Write ``record`` as a run file; floats in shortest exact form (``read_run`` inverts it)."""
    columns, blocks = ["t", "theta"], [record.t[:, None], record.theta[:, None]]
    for name, group in GROUPS.items():
        if getattr(record, name) is not None:
            columns += group
            blocks.append(getattr(record, name))
    table = np.hstack(blocks).tolist()  # Python floats: repr is the shortest exact form
    with open(path, "w", newline="", encoding="utf-8") as handle:
        for comment in record.comments:
            handle.write(f"# {comment}\n")
        handle.write(",".join(columns) + "\n")
        handle.writelines(",".join(map(repr, row)) + "\n" for row in table)
