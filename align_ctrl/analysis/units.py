"""Unit mistakes and corrupt samples: errors for values no valve turn has, warnings for what
looks like ms, degrees, N·mm or two joined recordings."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.analysis.errors import AnalysisError, where_sample

# A median sample spacing above this is not seconds (no F/T logger is this slow), and a step
# this many times the median is a pause or two joined runs.
MAX_SAMPLE_SPACING_S = 1.0
GAP_FACTOR = 100.0
# Values no valve turn has (errors, before they overflow the arithmetic): 1e9 N or N·m is six
# orders of magnitude beyond any F/T sensor, 1e9 rad 160 million turns, 1e9 s 31 years.
MAX_WRENCH = 1e9
MAX_THETA_RAD = 1e9
MAX_DURATION_S = 1e9
_TIME_UNITS = (("ms", 1e-3), ("µs", 1e-6), ("ns", 1e-9))

LineOf = Callable[[int], "int | None"]


def _time_unit(spacing: float, span: float = 0.0) -> str | None:
    """The fix if a sample spacing ``spacing`` (and ``span``) looks like ms, µs or ns."""
    for name, factor in _TIME_UNITS:
        if spacing * factor <= MAX_SAMPLE_SPACING_S / 10.0 and span * factor <= MAX_DURATION_S:
            return f"it looks like {name}: convert t to s (× {factor:g})"
    return None


def check_magnitudes(start: int, t0: float, t, theta, force, tau, line_of: LineOf) -> None:
    """Refuse values no valve turn has (``t0``: the run's first time), naming row and column."""
    _check_duration(start, t0, t, line_of)
    for columns, values, bound, unit in (
        (("theta",), theta[:, None], MAX_THETA_RAD, "rad"),
        (("fx", "fy", "fz"), force, MAX_WRENCH, "N"),
        (("tx", "ty", "tz"), tau, MAX_WRENCH, "N·m"),
    ):
        bad = np.argwhere(~(np.abs(values) <= bound))  # NaN too
        if bad.size:
            j, col = (int(v) for v in bad[0])
            raise AnalysisError(
                f"{where_sample(start + j, line=line_of(start + j))}, column {columns[col]!r}:"
                f" {float(values[j, col]):.6g} {unit} is not a physical value (beyond"
                f" ±{bound:g} {unit}): a corrupt sample or a unit mistake; repair or remove it"
            )


def _check_duration(start: int, t0: float, t: NDArray, line_of: LineOf) -> None:
    """A sample more than :data:`MAX_DURATION_S` after the first: t is not in seconds."""
    span = np.abs(t - t0)
    far = np.flatnonzero(~(span <= MAX_DURATION_S))
    if not far.size:
        return
    j = int(far[0])
    steps = np.diff(t[: j + 1])
    spacing = float(np.median(steps)) if steps.size else math.nan
    guess = _time_unit(spacing, span[j]) or (
        f"convert t to seconds (samples are {spacing:.3g} apart: scaled by"
        f" ~{spacing / 1e-3:.0e} if sampled at 1 kHz)"
    )
    raise AnalysisError(
        f"{where_sample(start + j, line=line_of(start + j))}, column 't': t = {float(t[j]):.6g}"
        f" is {float(span[j]):.3g} after the first sample, more than"
        f" {MAX_DURATION_S:g} s: t is not in seconds (or the sample is corrupt); {guess}"
    )


def time_warnings(dt: float, gap: tuple[float, int, int | None]) -> list[str]:
    """``t`` not in seconds (median spacing ``dt``), or a ``gap`` (Δt, row, line) joining runs."""
    found = []
    if dt > MAX_SAMPLE_SPACING_S:
        fix = _time_unit(dt) or f"it looks scaled by ~{dt / 1e-3:.0e} (at 1 kHz): convert t to s"
        found.append(
            f"column 't' does not look like seconds: samples are {dt:.3g} s apart (median),"
            f" {1.0 / dt:.3g} Hz, slower than any F/T recording; {fix}"
        )
    step, k, line = gap
    if step > max(GAP_FACTOR * dt, MAX_SAMPLE_SPACING_S):
        where = f"data rows {k} and {k + 1}" + ("" if line is None else f" (file line {line})")
        found.append(
            f"column 't': a gap of {step:.6g} s between {where}, {step / dt:.3g} × the median"
            f" sample spacing {dt:.3g} s: the recording paused or two runs were joined;"
            " analyse one contact phase (split the file at the gap)"
        )
    return found


def theta_warnings(ratio: float | None, turns: float) -> list[str]:
    """θ in degrees, turns or gradians, seen in the torque's period (``ratio``: its order in
    θ, cycles per 2π units of theta; the model's is 2)."""
    if ratio is None or not ratio > 0.0:
        return []
    period = 2.0 * math.pi / ratio  # units of theta per torque cycle
    for unit, half_turn, fix in (
        ("degrees", 180.0, "× π/180"),
        ("turns (revolutions)", 0.5, "× 2π"),
        ("gradians", 200.0, "× π/200"),
    ):
        if abs(period / half_turn - 1.0) < 0.1:
            return [
                f"column 'theta' looks like {unit}, not rad: the torque repeats every"
                f" {period:.4g} units of theta (the contact model: every π rad, 2 cycles"
                f" per turn), which makes the run {abs(turns):.4g} turns and"
                f" the torque {ratio:.4g} cycles per turn; convert theta to rad ({fix})"
            ]
    return []


def torque_warnings(
    largest: tuple[float, int, int | None],
    columns: tuple[str, ...],
    ceiling: float,
    predicted: float | None,
    noise: float,
) -> list[str]:
    """Torques in N·mm or corrupt: the ``largest`` |τ_xy| (its value, data sample, file line)
    against the model's ``ceiling`` (N·m at any tilt) and the ``predicted`` loop size."""
    peak, k, line = largest
    where = f" at data row {k + 1}" + ("" if line is None else f" (file line {line})")
    named = ", ".join(repr(c) for c in columns)
    nmm = f"columns {named} look like N·mm, not N·m: |τ_xy| reaches {peak:.4g}{where}"
    if peak > ceiling and peak / 1000.0 <= ceiling:
        return [
            f"{nmm}, beyond the {ceiling:.3g} N·m the contact model can produce at any"
            " tilt; convert the torques to N·m (÷ 1000)"
        ]
    if peak > ceiling:
        return [
            f"columns {named}: |τ_xy| reaches {peak:.4g} N·m{where}, beyond the"
            f" {ceiling:.3g} N·m the contact model can produce at any tilt, and beyond any"
            " F/T sensor a gripper carries: a corrupt sample or a unit mistake; repair it"
        ]
    if predicted is not None and predicted > 10.0 * noise and 300.0 <= peak / predicted <= 3000.0:
        return [
            f"{nmm}, but the contact model predicts {predicted:.4g} N·m at the kinematic n̂;"
            " convert the torques to N·m (÷ 1000)"
        ]
    return []


def replace_nonfinite(value: Any, where: str = "") -> list[str]:
    """Set every non-finite float in the dict/list ``value`` to None; return their keys."""
    found: list[str] = []
    items = value.items() if isinstance(value, dict) else enumerate(value)
    for key, item in list(items):
        name = f"{where}.{key}" if where and isinstance(value, dict) else where or str(key)
        if isinstance(item, float) and not math.isfinite(item):
            value[key] = None
            if name not in found:
                found.append(name)
        elif isinstance(item, dict | list):
            found += [f for f in replace_nonfinite(item, name) if f not in found]
    return found
