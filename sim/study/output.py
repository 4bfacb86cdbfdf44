"""The output folder of a study: its manifest, its base configuration and its results.

* ``study.json``: name, :func:`~sim.study.spec.spec_hash`, the validated spec and the keys in
  which the base differs from the embedded defaults; a rerun checks the hash and refuses a
  different study (also the same file on another base).
* ``base_config.toml``: the whole base configuration, as a configuration file.
* ``results.csv``: one row per finished point, :data:`COLUMNS` (``None`` an empty cell;
  ``wall_s`` the point's share of its chunk; ``error`` empty or what the point raised).

Crash safety: results.csv is append-only; each chunk's rows go out in one write, then flush
and fsync, so a kill loses only the chunks in flight and at worst leaves a torn last line,
which the next run drops. When a point has several rows (failed, then retried) the last counts.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import numbers
import os
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from align_ctrl import __version__
from align_ctrl.cli.common import write_atomic
from align_ctrl.config import AlignConfig, flatten, load_config
from align_ctrl.config_toml import to_toml
from sim.study.spec import PARAMETER_NAMES, StudySpec, config_digest

# closed_loop_metrics' keys less "controller" (a parameter) and "wall_s" (the runner's), plus
# the stop reason.
METRIC_COLUMNS: tuple[str, ...] = (
    "ticks",
    "duration_s",
    "real_time_factor",
    "turns",
    "misalignment_initial_deg",
    "misalignment_final_deg",
    "convergence_time_s",
    "tilt_tolerance_deg",
    "lateral_force_final_N",
    "lateral_force_peak_N",
    "peak_torque_Nm",
    "torque_rms_first_half_turn_Nm",
    "torque_rms_last_half_turn_Nm",
    "settled_torque_Nm",
    "joint_limit_violations",
    "qp_failures",
    "supervisor_stops",
    "stop_reason",
)
COLUMNS = ("point_id", *PARAMETER_NAMES, *METRIC_COLUMNS, "path", "wall_s", "error")
TIMING_COLUMNS: tuple[str, ...] = ("wall_s", "real_time_factor")  # differ from run to run
_STR_COLUMNS = {"point_id", "controller", "stop_reason", "path", "error"}
_INT_COLUMNS = {"seed", "ticks", "joint_limit_violations", "qp_failures", "supervisor_stops"}

RESULTS_NAME = "results.csv"
STUDY_NAME = "study.json"
BASE_CONFIG_NAME = "base_config.toml"
LOCK_NAME = ".lock"


def listed(items: list[str], most: int) -> str:
    """The first ``most`` of ``items``, comma-separated, with "…" when there are more."""
    return ", ".join(items[:most]) + (", …" if len(items) > most else "")


class StudyError(RuntimeError):
    """A study could not run to the end; the message says why and what to do."""


class StudyInputError(StudyError):
    """What was asked cannot be done; the message names the input and the fix."""


def one_line(error: BaseException) -> str:
    """An exception as one line (its type and message, at most 500 characters)."""
    return f"{type(error).__name__}: {error}".replace("\r", " ").replace("\n", " ")[:500]


def _cell(value: Any) -> str:
    """One CSV cell: exact float repr, plain ints, '' for None, one-line strings."""
    if value is None:
        return ""
    if isinstance(value, (numbers.Integral, np.bool_)):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))  # numpy scalars too; repr round-trips exactly
    return str(value).replace("\r", " ").replace("\n", " ")  # "\n" only ever ends a row


def _parse(name: str, text: str) -> Any:
    """One cell of column ``name``; ValueError when it is not of the column's type."""
    if text == "" or name in _STR_COLUMNS:
        return text or None
    if name in _INT_COLUMNS:
        return int(text)
    try:
        return float(text)
    except ValueError:
        if name in COLUMNS:
            raise
        return text  # a column this version does not write: kept as it is, not a number


_FIX_LINE = (
    " Fix: delete that line (its point is then recomputed on the next run), or give another"
    " --out folder."
)


def _typed_row(header: list[str], cells: list[str], source: Path, line_no: int) -> dict:
    if len(cells) != len(header):
        raise StudyInputError(
            f"{source}, line {line_no}: {len(cells)} fields where the header has"
            f" {len(header)}; the file was edited or written by another program.{_FIX_LINE}"
        )
    row = {}
    for name, cell in zip(header, cells, strict=True):
        try:
            row[name] = _parse(name, cell)
        except ValueError:
            kind = "an integer" if name in _INT_COLUMNS else "a number"
            raise StudyInputError(
                f"{source}, line {line_no}, column {name}: {cell[:40]!r} is not {kind}; the"
                f" file was edited or written by another program.{_FIX_LINE}"
            ) from None
    return row


def _parse_csv(data: bytes, source: Path) -> tuple[list[str], list[dict[str, Any]]]:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        line_no = data.count(b"\n", 0, error.start) + 1
        raise StudyInputError(
            f"{source}, line {line_no}: not UTF-8 text (byte {data[error.start]:#04x}); the"
            f" file was damaged or written by another program.{_FIX_LINE}"
        ) from None
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        header = next(reader, [])
        rows = [_typed_row(header, cells, source, reader.line_num) for cells in reader]
    except csv.Error as error:
        raise StudyInputError(
            f"{source}, line {reader.line_num}: not a CSV row ({error}).{_FIX_LINE}"
        ) from None
    return header, rows


def _split(data: bytes, source: Path) -> tuple[bytes, bytes]:
    """(the complete rows, with the newline added to a whole last row that lacks it; the last
    line if a write was cut short there, else b"")."""
    cut = data.rfind(b"\n") + 1
    complete, tail = data[:cut], data[cut:]
    with contextlib.suppress(StudyInputError):  # the header line, then the tail as a row
        header, rows = _parse_csv(complete.split(b"\n", 1)[0] + b"\n" + tail, source)
        if tail and header and len(rows) == 1:
            return complete + tail + b"\n", b""
    return complete, tail


def check_regular(path: Path, fix: str) -> None:
    """StudyInputError when ``path`` is there but not a regular file; ``fix`` ends the message."""
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise StudyInputError(f"{path} is not a regular file (a folder, a link or a device); {fix}")


_FIX_RESULTS = "a study writes its rows there. Fix: move it away, or give another --out folder."


def read_results(results_csv: str | Path) -> list[dict[str, Any]]:
    """The rows of a results.csv as typed dicts, the last one per point; a torn last line is
    ignored. A damaged file raises :class:`StudyInputError` naming the file and the line."""
    path = Path(results_csv)
    check_regular(path, _FIX_RESULTS)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise StudyInputError(f"{path}: cannot be read ({error.strerror or error})") from None
    header, rows = _parse_csv(_split(data, path)[0], path)
    if header and "point_id" not in header:
        raise StudyInputError(
            f"{path} is not the results of a study: its columns ({listed(header, 4)}) lack"
            " point_id. Fix: give the --out folder of a study."
        )
    last = {row.get("point_id"): i for i, row in enumerate(rows)}  # each point's last row
    return [rows[i] for i in sorted(last.values())]


class ResultsFile:
    """The append-only results.csv of one run (created with its header if missing)."""

    def __init__(self, path: Path, echo: Callable[[str], None]) -> None:
        self.path = path
        check_regular(path, _FIX_RESULTS)
        data = path.read_bytes() if path.exists() else b""
        complete, torn = _split(data, path)
        if len(complete) > len(data):  # a whole row that only lacks its newline: kept
            with open(path, "ab") as handle:
                _write_synced(handle, b"\n")
            echo(f"added the missing newline at the end of {path} (its last row is kept)")
        if torn:
            # The last chunk's write was cut off by a kill: that chunk is recomputed.
            with open(path, "r+b") as handle:
                handle.truncate(len(complete))
                _write_synced(handle, b"")
            echo(f"dropped a truncated last line of {path} ({len(torn)} bytes cut off by a kill)")
        header, rows = _parse_csv(complete, path)
        if not header:  # a new or empty file; atomic: the header is never half there
            write_atomic(path, csv_bytes([list(COLUMNS)]))
            header = list(COLUMNS)
        if tuple(header) != COLUMNS:
            raise StudyInputError(
                f"{path} has other columns than this version writes ({len(header)} vs"
                f" {len(COLUMNS)}). Fix: give another --out folder (the old results stay"
                " readable by `align-ctrl study report`)."
            )
        latest = {row["point_id"]: row for row in rows}
        self.done = {pid for pid, row in latest.items() if not row["error"]}
        self.failed_before = {pid for pid, row in latest.items() if row["error"]}
        self._handle = open(path, "ab")  # noqa: SIM115 (kept open for the whole run)

    def append(self, rows: list[list[Any]]) -> None:
        _write_synced(self._handle, csv_bytes(rows))

    def close(self) -> None:
        self._handle.close()


def _write_synced(handle: Any, data: bytes) -> None:
    handle.write(data)
    handle.flush()
    os.fsync(handle.fileno())


def csv_bytes(rows: list[list[Any]]) -> bytes:
    """``rows`` as UTF-8 CSV, each cell as :func:`_cell` writes it."""
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows([_cell(v) for v in row] for row in rows)
    return buffer.getvalue().encode("utf-8")


def result_row(point: dict, metrics: dict | None, error: str, wall: float, path: str) -> list:
    """The values of ``point``'s row (``metrics`` None: it raised ``error``)."""
    values = dict(point)  # its point_id and every parameter
    if metrics is not None:
        values.update({key: metrics[key] for key in METRIC_COLUMNS})
        path = metrics.get("path") or path
    values.update(path=path, wall_s=wall, error=error)
    return [values.get(name) for name in COLUMNS]


@contextlib.contextmanager
def locked_output(out_dir: Path) -> Iterator[None]:
    """One run at a time per folder: two would compute the same points twice."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock (documented limitation)
        yield
        return
    try:
        handle = open(out_dir / LOCK_NAME, "a+")  # noqa: SIM115 (closed below)
    except OSError as error:
        raise StudyInputError(
            f"{out_dir / LOCK_NAME} cannot be opened ({error.strerror or error}); the folder"
            " was changed by another program. Fix: give another --out folder."
        ) from None
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StudyInputError(
                f"another `align-ctrl study` is writing to {out_dir}; wait for it to finish"
                " (a killed run releases the folder at once), or give another --out folder"
            ) from None
        yield  # closing the handle releases the lock


def _json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as strings, so study.json stays standard JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, list | tuple):
        return [_json_safe(item) for item in value]
    return value


def base_changes(base: AlignConfig) -> dict[str, Any]:
    """The dotted keys in which ``base`` differs from the embedded defaults, with values."""
    defaults = dict(flatten(load_config().model_dump(mode="json")))
    return {
        key: _json_safe(value)
        for key, value in flatten(base.model_dump(mode="json"))
        if key not in defaults or defaults[key] != value
    }


def _base_difference(recorded: dict[str, Any], base: AlignConfig) -> str:
    """Why a recorded study's base configuration is not ``base``, or "" if it is the same."""
    old = recorded.get("base_config")
    if not isinstance(old, dict) or old.get("digest") == config_digest(base):
        return ""
    before, now = old.get("changes", {}), base_changes(base)
    keys = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
    return f" Its base configuration differs in {listed(keys, 6) or 'the embedded defaults'}."


def read_manifest(study_json: Path) -> dict[str, Any]:
    """The study.json of a results folder; StudyInputError naming the file if it is not one."""
    fix = " Fix: give another --out folder, or restore the file."
    check_regular(study_json, fix.lstrip())
    try:
        recorded = json.loads(study_json.read_bytes().decode("utf-8"))
    except (OSError, ValueError) as error:  # UnicodeDecodeError, JSONDecodeError
        reason = error.strerror if isinstance(error, OSError) else str(error)[:120]
        raise StudyInputError(
            f"{study_json} is unreadable ({reason}); it was edited or cut short.{fix}"
        ) from None
    if not isinstance(recorded, dict) or not isinstance(recorded.get("spec_hash"), str):
        raise StudyInputError(
            f"{study_json} is not the manifest of a study (no spec_hash); it was edited or"
            f" written by another program.{fix}"
        )
    return recorded


def _foreign_entries(out_dir: Path, base_toml: bytes) -> list[str]:
    """Entries of a folder without study.json that this study would not have written."""
    names = []
    for entry in out_dir.iterdir():
        name = entry.name
        if name == LOCK_NAME or (name.startswith(".") and ".tmp" in name):
            continue  # the lock, or a temporary file of an interrupted atomic write
        if name == BASE_CONFIG_NAME and entry.is_file() and not entry.is_symlink():
            with contextlib.suppress(OSError):
                if entry.read_bytes() == base_toml:
                    continue
        names.append(name)
    return sorted(names)


def prepare_folder(
    out_dir: Path, spec: StudySpec, base: AlignConfig, digest: str, total: int
) -> None:
    """Check that ``out_dir`` holds this study or nothing of another; a new folder gets the
    base configuration and the manifest."""
    study_json, results = out_dir / STUDY_NAME, out_dir / RESULTS_NAME
    if study_json.exists() or study_json.is_symlink():
        recorded = read_manifest(study_json)
        if (old := recorded["spec_hash"]) != digest:
            raise StudyInputError(
                f"{out_dir} holds results of a different study ({recorded.get('name')!r},"
                f" spec hash {old[:12]}; this one is {spec.study.name!r}, {digest[:12]}):"
                " other points, path, turns or base configuration."
                f"{_base_difference(recorded, base)} Fix: give another --out folder, or delete"
                f" {out_dir} to start this study over."
            )
        return
    if results.exists() or results.is_symlink():
        raise StudyInputError(
            f"{results} exists without {STUDY_NAME}, so it cannot be checked against this"
            " study. Fix: give another --out folder."
        )
    base_toml = to_toml(base).encode("utf-8")
    if foreign := _foreign_entries(out_dir, base_toml):
        raise StudyInputError(
            f"--out {str(out_dir)!r} is not a study folder (no {STUDY_NAME}) and holds other"
            f" files ({listed(foreign, 4)}); a study writes summary.md, results.csv and more"
            " there and would replace them. Fix: give a new or empty --out folder."
        )
    # The base configuration first: a folder with study.json always has its base beside it.
    write_atomic(out_dir / BASE_CONFIG_NAME, base_toml)
    body = {
        "format": 2,
        "name": spec.study.name,
        "spec_hash": digest,
        "path": spec.study.path,
        "turns": spec.study.turns,
        "points": total,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "align_ctrl_version": __version__,
        "spec": spec.model_dump(mode="json"),
        "base_config": {
            "digest": config_digest(base),
            "file": BASE_CONFIG_NAME,
            "changes": base_changes(base),  # from the embedded defaults
        },
    }
    write_atomic(study_json, (json.dumps(body, indent=2) + "\n").encode("utf-8"))
