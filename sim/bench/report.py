"""What every benchmark reports the same way: the machine, timing statistics, the header lines
of a report and the JSON / CSV files."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import platform
from collections.abc import Iterable
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import qpsolvers
from numpy.typing import ArrayLike

from align_ctrl.cli.common import usable_cpus

# The distributions whose versions a result records (None where not installed).
LIBRARIES = (
    "align-ctrl",
    "numpy",
    "scipy",
    "matplotlib",
    "osqp",
    "qpsolvers",
    "ruckig",
    "pin",
    "mcap",
)


def _cpu_name() -> str | None:
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8") as handle:
        for line in handle:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or None


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine_info(mujoco: bool = False) -> dict[str, Any]:
    """Platform, CPU, Python, the versions of :data:`LIBRARIES` (and MuJoCo's with ``mujoco``)
    and the solvers qpsolvers can use here."""
    versions = {dist: _version(dist) for dist in LIBRARIES + (("mujoco",) if mujoco else ())}
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "cpu_usable": usable_cpus(),
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "versions": versions,
        "qpsolvers_available": list(qpsolvers.available_solvers),
    }


def report_header(title: str, machine: dict[str, Any]) -> list[str]:
    """The first lines of every report: the title, the machine, the versions, the solvers."""
    m = machine
    versions = ", ".join(f"{k} {v}" for k, v in m["versions"].items() if v is not None)
    missing = [k for k, v in m["versions"].items() if v is None]
    return [
        title,
        f"machine: {m['platform']}, {m['cpu']}, {m['cpu_count']} CPUs"
        f" ({m['cpu_usable']} usable), {m['python']}",
        f"versions: {versions}" + (f" (not installed: {', '.join(missing)})" if missing else ""),
        f"qpsolvers solvers available: {', '.join(m['qpsolvers_available']) or 'none'}",
    ]


def met(ok: bool) -> str:
    """A target's verdict, as the reports print it."""
    return "MET" if ok else "NOT MET"


def timing_stats(values_us: ArrayLike) -> dict[str, float] | None:
    """Calls, median, p90, p99, max and mean of durations in µs (finite ones; None if none)."""
    us = np.asarray(values_us, dtype=float)
    us = us[np.isfinite(us)]
    if us.size == 0:
        return None
    p50, p90, p99 = np.percentile(us, [50, 90, 99])
    return {
        "calls": int(us.size),
        "median_us": float(p50),
        "p90_us": float(p90),
        "p99_us": float(p99),
        "max_us": float(us.max()),
        "mean_us": float(us.mean()),
    }


def bench_files(stem: str, suffixes: tuple[str, ...] = (".json", ".csv")):
    """``paths(out_dir)``: the files ``stem`` + each of ``suffixes`` in ``out_dir``."""
    return lambda out_dir: [Path(out_dir) / f"{stem}{suffix}" for suffix in suffixes]


def write_json(path: Path, data: Any, allow_nan: bool = True) -> Path:
    """``data`` as indented JSON (``allow_nan=False``: strict JSON, a NaN raises); ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, allow_nan=allow_nan) + "\n", encoding="utf-8")
    return path


def write_csv(path: Path, rows: Iterable[dict[str, Any]]) -> Path:
    """One CSV row per dict (the first one's keys are the header); ``path``."""
    rows = list(rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path
