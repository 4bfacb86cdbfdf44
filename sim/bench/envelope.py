"""The envelope benchmark: the estimator controller against the best-tuned torque
admittance over misalignment × direction × grasp offset × k belief.

Every run is one configuration: the base configuration (``--config``/``--set``) with the
point's keys on top (:func:`point_overrides`): ``world.misalignment_deg``,
``world.misalignment_direction_deg``, ``world.offset``, ``contact.k`` = k factor ×
``world.contact.k`` (the controller's belief), ``controller.mode`` and, for the admittance,
``controller.admittance_gain``. A run is :func:`sim.closed_loop.run_closed_loop` (truth
recorded every tick, as in ``align-ctrl sim``) reduced by
:func:`align_ctrl.metrics.closed_loop_metrics`: final misalignment, final lateral force,
convergence time to 0.1° (the first time after which the true tilt stays below it).

"Best admittance": for each misalignment, every gain of the grid runs at the tuning point
(the first direction and offset, k factor 1 when it is in the grid, else the first); the gain
with the smallest final misalignment among the runs that completed the turn is chosen (among
those that ran at all when none completed; the configuration's own gain when none ran) and
then runs at every point of that misalignment.

Outcome of a run (``status``):

* ``completed``: the turn ran to its end (no supervisor stop);
* ``stopped``: the supervisor stopped it (``reason``; the figures are those at the stop);
* ``refused``: the configuration or the construction of the loop raised a ``ValueError`` or
  an ``align_ctrl.errors`` error before the control loop started, or the supervisor's wrench
  check stopped it on the first sample, before any motion (``refused before servoing``: the
  start is beyond the sensor's range, with the fix);
* ``error``: any other exception (or one raised inside the loop): reported in its row.

Runs go to a process pool (:func:`sim.study.runner._executor`, spawned processes, as the
studies), ``workers`` at a time (0: in this process).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from align_ctrl.config import AlignConfig
from align_ctrl.configure import robot_kinematics
from align_ctrl.metrics import TILT_TOLERANCE_RAD, closed_loop_metrics
from sim.closed_loop import run_closed_loop, to_record

__all__ = [
    "DEFAULT_ADMITTANCE_GAINS",
    "DEFAULT_DIRECTIONS_DEG",
    "DEFAULT_K_FACTORS",
    "DEFAULT_MISALIGNMENTS_DEG",
    "OUTPUT_STEM",
    "SECOND_OFFSET_M",
    "TARGET_FINAL_DEG",
    "TARGET_LATERAL_N",
    "TARGET_SPEEDUP",
    "VERDICTS",
    "EnvelopeConfig",
    "Point",
    "default_offsets",
    "format_report",
    "output_paths",
    "point_overrides",
    "quick_grid",
    "run_envelope",
    "run_point",
    "usable_cpus",
    "write_outputs",
]

DEFAULT_MISALIGNMENTS_DEG = (0.0, 0.3, 2.0, 5.0, 7.5, 10.0, 12.0, 15.0)
# Four directions 90° apart, turned by an odd 10° so that none lies on an axis of the valve
# frame (along which the default 5 mm offset and the sensor axes lie).
DEFAULT_DIRECTIONS_DEG = (10.0, 100.0, 190.0, 280.0)
SECOND_OFFSET_M = (-0.004, 0.003, -0.0015)  # a grasp offset off every axis, m
DEFAULT_K_FACTORS = (1.0,)
DEFAULT_ADMITTANCE_GAINS = (0.005, 0.01, 0.02, 0.04, 0.08)  # rad/s per N·m

TARGET_FINAL_DEG = 0.005  # the estimator's final misalignment, deg
TARGET_LATERAL_N = 0.05  # its final lateral force, N
TARGET_SPEEDUP = 2.0  # converges (0.1°) at least this many times faster than the admittance

# Verdict keys of a row, with their labels (table header, summary).
VERDICTS = {
    "final": f"final ≤ {TARGET_FINAL_DEG:g}°",
    "lateral": f"lateral ≤ {TARGET_LATERAL_N:g} N",
    "not_worse": "final not worse than admittance",
    "faster": f"converged (0.1°) ≥ {TARGET_SPEEDUP:g}× faster",
    "completed": "completed (or refused before servoing)",
}
OUTPUT_STEM = "envelope_benchmark"
_REFUSAL_MODULE = "align_ctrl.errors"


def usable_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def default_offsets(base: AlignConfig) -> tuple[tuple[float, float, float], ...]:
    """The base configuration's ``world.offset`` and :data:`SECOND_OFFSET_M` (once if equal), m."""
    own = tuple(float(v) for v in base.world.offset)
    if all(math.isclose(a, b, abs_tol=1e-12) for a, b in zip(own, SECOND_OFFSET_M, strict=True)):
        return (own,)
    return (own, SECOND_OFFSET_M)


def quick_grid() -> dict[str, tuple]:
    """``--quick``: 2 misalignments × 1 direction × the issue's offset, 2 admittance gains."""
    return {
        "misalignments_deg": (5.0, 12.0),
        "directions_deg": DEFAULT_DIRECTIONS_DEG[:1],
        "offsets_m": (SECOND_OFFSET_M,),
        "k_factors": (1.0,),
        "admittance_gains": (0.01, 0.04),
    }


def _unique(values: Sequence) -> tuple:
    out: list = []
    for value in values:
        if value not in out:
            out.append(value)
    return tuple(out)


@dataclass(frozen=True)
class EnvelopeConfig:
    """What the benchmark runs: the base configuration and the grid (SI: offsets in m)."""

    base: AlignConfig
    misalignments_deg: tuple[float, ...] = DEFAULT_MISALIGNMENTS_DEG
    directions_deg: tuple[float, ...] = DEFAULT_DIRECTIONS_DEG
    offsets_m: tuple[tuple[float, float, float], ...] | None = None  # None: default_offsets
    k_factors: tuple[float, ...] = DEFAULT_K_FACTORS
    admittance_gains: tuple[float, ...] = DEFAULT_ADMITTANCE_GAINS
    workers: int | None = None  # None: one per usable CPU; 0: in this process

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        offsets = default_offsets(self.base) if self.offsets_m is None else self.offsets_m
        set_(self, "offsets_m", _unique(tuple(tuple(float(v) for v in o) for o in offsets)))
        for name in ("misalignments_deg", "directions_deg", "k_factors", "admittance_gains"):
            set_(self, name, _unique(tuple(float(v) for v in getattr(self, name))))
        for name in (
            "misalignments_deg",
            "directions_deg",
            "offsets_m",
            "k_factors",
            "admittance_gains",
        ):
            if not getattr(self, name):
                raise ValueError(f"EnvelopeConfig.{name} needs at least one value")
        values = [v for o in self.offsets_m for v in o]
        for v in (*self.misalignments_deg, *self.directions_deg, *values, *self.k_factors):
            if not math.isfinite(v):
                raise ValueError(f"EnvelopeConfig: every grid value must be finite; got {v}")
        if any(len(o) != 3 for o in self.offsets_m):
            raise ValueError("EnvelopeConfig.offsets_m: each offset has 3 components (m)")
        if any(not 0.0 <= m <= 15.0 for m in self.misalignments_deg):
            raise ValueError("EnvelopeConfig.misalignments_deg: use 0 to 15 degrees")
        if any(k <= 0.0 for k in self.k_factors):
            raise ValueError("EnvelopeConfig.k_factors must be > 0")
        if any(not (math.isfinite(g) and g >= 0.0) for g in self.admittance_gains):
            raise ValueError("EnvelopeConfig.admittance_gains must be finite and >= 0")
        if self.workers is not None and self.workers < 0:
            raise ValueError("EnvelopeConfig.workers must be >= 0")

    def points(self) -> list[Point]:
        """Every point, misalignment slowest, then direction, offset, k factor."""
        return [
            Point(m, d, o, k)
            for m in self.misalignments_deg
            for d in self.directions_deg
            for o in self.offsets_m
            for k in self.k_factors
        ]

    def tuning_point(self, misalignment_deg: float) -> Point:
        """Where the admittance gains of ``misalignment_deg`` are compared."""
        k = 1.0 if 1.0 in self.k_factors else self.k_factors[0]
        return Point(misalignment_deg, self.directions_deg[0], self.offsets_m[0], k)

    def describe(self) -> dict[str, Any]:
        from sim.study.output import base_changes

        return {
            "misalignments_deg": list(self.misalignments_deg),
            "directions_deg": list(self.directions_deg),
            "offsets_mm": [_mm(o) for o in self.offsets_m],
            "k_factors": list(self.k_factors),
            "admittance_gains": list(self.admittance_gains),
            "turns": self.base.runner.turns,
            "seed": self.base.world.seed,
            "world_contact_k": self.base.world.contact.k,
            "base_changes": base_changes(self.base),
            "targets": {
                "final_deg": TARGET_FINAL_DEG,
                "lateral_N": TARGET_LATERAL_N,
                "speedup": TARGET_SPEEDUP,
                "convergence_tolerance_deg": math.degrees(TILT_TOLERANCE_RAD),
            },
        }


@dataclass(frozen=True)
class Point:
    """One point of the grid: the world's tilt and grasp, the controller's k belief."""

    misalignment_deg: float
    direction_deg: float
    offset_m: tuple[float, float, float]
    k_factor: float

    def describe(self) -> dict[str, Any]:
        return {
            "misalignment_deg": self.misalignment_deg,
            "direction_deg": self.direction_deg,
            "offset_mm": _mm(self.offset_m),
            "k_factor": self.k_factor,
        }

    def label(self) -> str:
        return (
            f"{self.misalignment_deg:g}° at {self.direction_deg:g}°, offset"
            f" {_mm_text(self.offset_m)} mm, k×{self.k_factor:g}"
        )


def _mm(offset_m: Sequence[float]) -> list[float]:
    return [round(v * 1e3, 6) for v in offset_m]


def _mm_text(offset_m: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v:g}" for v in _mm(offset_m)) + ")"


def point_overrides(
    point: Point, base: AlignConfig, mode: str, gain: float | None = None
) -> dict[str, Any]:
    """The dotted keys one run of ``point`` sets on ``base``."""
    keys: dict[str, Any] = {
        "world.misalignment_deg": point.misalignment_deg,
        "world.misalignment_direction_deg": point.direction_deg,
        "world.offset": list(point.offset_m),
        "contact.k": point.k_factor * base.world.contact.k,
        "controller.mode": mode,
    }
    if gain is not None:
        keys["controller.admittance_gain"] = gain
    return keys


# -- one run (in a worker) ---------------------------------------------------------------------


def _one_line(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}".replace("\r", " ").replace("\n", " ")[:500]


def _raised_in_loop(error: BaseException) -> bool:
    """Whether ``error`` came out of the control loop (``align_ctrl.loop.run_control_loop``)."""
    tb = error.__traceback__
    while tb is not None:
        code = tb.tb_frame.f_code
        if code.co_name == "run_control_loop" and tb.tb_frame.f_globals.get("__name__") == (
            "align_ctrl.loop"
        ):
            return True
        tb = tb.tb_next
    return False


def _is_refusal(error: BaseException) -> bool:
    """A check that refuses the configuration before servoing: a ``ValueError`` (a
    :class:`align_ctrl.config.ConfigError` among them) or an ``align_ctrl.errors`` error,
    raised before the control loop started."""
    kinds = type(error).__mro__
    refusal = isinstance(error, ValueError) or any(k.__module__ == _REFUSAL_MODULE for k in kinds)
    return refusal and not _raised_in_loop(error)


_KEPT = (
    "misalignment_initial_deg",
    "misalignment_final_deg",
    "lateral_force_final_N",
    "convergence_time_s",
    "turns",
    "duration_s",
    "peak_torque_Nm",
    "joint_limit_violations",
    "qp_failures",
    "ticks",
)


# How the supervisor words a wrench stop on the first sample, before any motion was commanded
# (align_ctrl.supervisor): a refusal to start, not a stopped run.
REFUSED_PREFIX = "refused before servoing"


def run_point(base: AlignConfig, overrides: dict[str, Any]) -> dict[str, Any]:
    """One run of ``base`` with ``overrides``; never raises an ``Exception``: the outcome is
    ``{"status", "reason", "metrics" (the kept keys of closed_loop_metrics, or None),
    "events", "wall_s"}``."""
    start = time.perf_counter()
    out: dict[str, Any] = {"status": "error", "reason": None, "metrics": None, "events": []}
    try:
        config = base.overlay(overrides)
        run = run_closed_loop(config)
    except Exception as error:
        out["status"] = "refused" if _is_refusal(error) else "error"
        out["reason"] = _one_line(error) if out["status"] == "error" else str(error)
        if out["status"] == "error":
            out["traceback"] = traceback.format_exc(limit=-8)
        out["wall_s"] = time.perf_counter() - start
        return out
    if (run.stop_reason or "").startswith("interrupted"):
        # Ctrl-C stopped this run smoothly; it ends the benchmark too (a run cut short must
        # not be judged, nor pick the admittance's gain).
        raise KeyboardInterrupt
    out["status"] = "completed" if run.stop_reason is None else "stopped"
    if run.stop_reason is not None and run.stop_reason.startswith(REFUSED_PREFIX):
        out["status"] = "refused"  # the supervisor's first-sample stop: before any motion
    out["reason"] = run.stop_reason
    out["events"] = list(run.events)
    if len(run.t):  # (a run records at least the tick it stopped at)
        try:
            limits = robot_kinematics(config)
            record = to_record(run, limits.lower_limits, limits.upper_limits)
            metrics = closed_loop_metrics(record, config.controller.mode, wall_s=run.wall_s)
            out["metrics"] = {key: metrics[key] for key in _KEPT}
        except Exception as error:
            out["status"], out["reason"] = "error", f"metrics: {_one_line(error)}"
    out["wall_s"] = time.perf_counter() - start
    return out


# -- the grid ----------------------------------------------------------------------------------


class _NowExecutor(Executor):
    """workers=0: each run in this process, when it is submitted."""

    def submit(self, fn, /, *args, **kwargs):
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as error:
            future.set_exception(error)
        return future


def _final(outcome: dict[str, Any] | None, key: str = "misalignment_final_deg") -> float | None:
    if outcome is None or outcome.get("metrics") is None:
        return None
    return outcome["metrics"][key]


def _choose_gain(
    runs: list[tuple[float, dict[str, Any]]], fallback: float
) -> tuple[float, str, dict[str, Any] | None]:
    """(gain, why, its outcome at the tuning point or None)."""
    completed = [(g, o) for g, o in runs if o["status"] == "completed" and _final(o) is not None]
    if completed:
        g, o = min(completed, key=lambda pair: pair[1]["metrics"]["misalignment_final_deg"])
        return g, "smallest final misalignment among completed runs", o
    ran = [(g, o) for g, o in runs if _final(o) is not None]
    if ran:
        g, o = min(ran, key=lambda pair: pair[1]["metrics"]["misalignment_final_deg"])
        return g, "no gain completed the turn: smallest final misalignment of those that ran", o
    return fallback, "no gain ran at the tuning point: the configuration's gain", None


def _verdicts(est: dict[str, Any], adm: dict[str, Any]) -> dict[str, bool | None]:
    """True / False, or None where it cannot be judged (a refused estimator run; no
    convergence to beat)."""
    if est["status"] == "refused":
        return {key: (True if key == "completed" else None) for key in VERDICTS}
    final, lateral = _final(est), _final(est, "lateral_force_final_N")
    completed = est["status"] == "completed"
    adm_final = _final(adm) if adm["status"] == "completed" else None
    # The estimator must complete; it is not worse than an admittance that did not.
    not_worse = completed and final is not None and (adm_final is None or final <= adm_final)
    t_est = _final(est, "convergence_time_s")
    t_adm = _final(adm, "convergence_time_s") if adm["status"] == "completed" else None
    if t_est is None or not completed:
        faster = False
    elif t_adm is None:
        faster = True  # the admittance never converged (or did not complete)
    elif t_adm == 0.0:
        faster = None  # both aligned from the start: no time to beat
    else:
        faster = TARGET_SPEEDUP * t_est <= t_adm
    return {
        "final": final is not None and final <= TARGET_FINAL_DEG,
        "lateral": lateral is not None and lateral <= TARGET_LATERAL_N,
        "not_worse": not_worse,
        "faster": faster,
        "completed": completed,
    }


def _progress_text(kind: str, point: Point, gain: float | None, o: dict[str, Any]) -> str:
    what = "estimator" if kind == "est" else f"admittance {gain:g}"
    if kind == "tune":
        what = f"tuning: admittance {gain:g}"
    final = _final(o)
    figure = f", final {final:.5f}°" if final is not None else ""
    reason = f" ({o['reason']})" if o.get("reason") else ""
    return f"{what}, {point.label()}: {o['status']}{reason}{figure}, {o['wall_s']:.1f} s"


def run_envelope(
    config: EnvelopeConfig, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run the grid; the JSON-ready result (rows, tuning, summary, machine)."""
    from sim.bench.closed_loop import machine_info

    say = progress or (lambda line: None)
    start = time.perf_counter()
    base = config.base
    points = config.points()
    misalignments = config.misalignments_deg
    gains = config.admittance_gains
    fallback = float(base.controller.admittance_gain)
    tuning_points = {m: config.tuning_point(m) for m in misalignments}
    tune_runs: dict[float, dict[float, dict[str, Any]]] = {m: {} for m in misalignments}
    est: dict[int, dict[str, Any]] = {}
    adm: dict[int, dict[str, Any]] = {}
    chosen: dict[float, tuple[float, str, dict[str, Any] | None]] = {}
    total = len(misalignments) * len(gains) + 2 * len(points)
    total -= sum(1 for p in points if p == tuning_points[p.misalignment_deg])  # reused
    done = 0
    requested = usable_cpus() if config.workers is None else config.workers
    workers = min(requested, usable_cpus())

    def tasks():
        for m in misalignments:
            for g in gains:
                yield ("tune", m, g), point_overrides(tuning_points[m], base, "admittance", g)
        for i, p in enumerate(points):
            yield ("est", i, None), point_overrides(p, base, "estimator")

    def admittance_tasks(m: float):
        gain, _, outcome = chosen[m]
        for i, p in enumerate(points):
            if p.misalignment_deg != m:
                continue
            if p == tuning_points[m] and outcome is not None and gain in tune_runs[m]:
                adm[i] = {**outcome, "gain": gain}
                continue
            yield ("adm", i, gain), point_overrides(p, base, "admittance", gain)

    if workers == 0:
        from contextlib import nullcontext

        context = nullcontext((_NowExecutor(), "this process"))
    else:
        from sim.study.runner import open_executor

        context = open_executor(workers, None, total)
    with context as (executor, where):
        say(f"bench envelope: {total} runs on {where}")
        pending: dict[Future, tuple] = {}
        for key, overrides in tasks():
            pending[executor.submit(run_point, base, overrides)] = key
        while pending:
            finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for future in finished:
                kind, index, gain = pending.pop(future)
                try:
                    outcome = future.result()
                except Exception as error:  # the worker died (BrokenProcessPool, ...)
                    outcome = {
                        "status": "error",
                        "reason": _one_line(error),
                        "metrics": None,
                        "events": [],
                        "wall_s": 0.0,
                    }
                done += 1
                if kind == "tune":
                    point = tuning_points[index]
                    tune_runs[index][gain] = outcome
                elif kind == "est":
                    point = points[index]
                    est[index] = outcome
                else:
                    point = points[index]
                    adm[index] = {**outcome, "gain": gain}
                elapsed = time.perf_counter() - start
                text = _progress_text(kind, point, gain, outcome)
                say(f"[{done}/{total} {elapsed / 60:.1f} min] {text}")
                if kind == "tune" and len(tune_runs[index]) == len(gains):
                    m = index
                    runs = [(g, tune_runs[m][g]) for g in gains]
                    chosen[m] = _choose_gain(runs, fallback)
                    say(f"admittance gain for {m:g}°: {chosen[m][0]:g} ({chosen[m][1]})")
                    extra = list(admittance_tasks(m))
                    if chosen[m][2] is None:
                        total += 1  # the tuning point is not reused
                    for key, overrides in extra:
                        pending[executor.submit(run_point, base, overrides)] = key
    rows = []
    for i, p in enumerate(points):
        e, a = est[i], adm[i]
        rows.append({**p.describe(), "estimator": e, "admittance": a, "verdicts": _verdicts(e, a)})
    tuning = []
    for m in misalignments:
        gain, why, _ = chosen[m]
        tuning.append(
            {
                "misalignment_deg": m,
                "point": tuning_points[m].describe(),
                "runs": [
                    {
                        "gain": g,
                        "status": tune_runs[m][g]["status"],
                        "reason": tune_runs[m][g]["reason"],
                        "final_deg": _final(tune_runs[m][g]),
                    }
                    for g in gains
                ],
                "chosen_gain": gain,
                "why": why,
            }
        )
    return {
        "config": config.describe(),
        "machine": machine_info(),
        "executor": where,
        "runs": done,
        "tuning": tuning,
        "rows": rows,
        "summary": _summary(rows),
        "wall_time_s": time.perf_counter() - start,
    }


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    counts = {}
    for key in VERDICTS:
        values = [r["verdicts"][key] for r in rows]
        counts[key] = {
            "passed": sum(v is True for v in values),
            "failed": sum(v is False for v in values),
            "not_applicable": sum(v is None for v in values),
        }

    def worst(key: str) -> dict[str, Any] | None:
        # Over the runs that servoed: a start refused before servoing keeps its initial
        # figures, which say nothing of the controller.
        judged = [
            (r["estimator"]["metrics"][key], r)
            for r in rows
            if r["estimator"]["status"] != "refused" and _final(r["estimator"], key) is not None
        ]
        if not judged:
            return None
        value, r = max(judged, key=lambda pair: pair[0])
        return {
            "value": value,
            "at": {k: r[k] for k in ("misalignment_deg", "direction_deg", "offset_mm", "k_factor")},
        }

    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["estimator"]["status"]] = statuses.get(r["estimator"]["status"], 0) + 1
    return {
        "rows": len(rows),
        "counts": counts,
        "all_passed": all(all(v is not False for v in r["verdicts"].values()) for r in rows),
        "estimator_status": statuses,
        "worst_final_deg": worst("misalignment_final_deg"),
        "worst_lateral_N": worst("lateral_force_final_N"),
    }


# -- report ------------------------------------------------------------------------------------


def _num(value: float | None, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def _short(text: str | None, width: int) -> str:
    text = text or ""
    return text if len(text) <= width else text[: width - 1] + "…"


def _stop_cell(o: dict[str, Any], width: int) -> str:
    status = o["status"]
    if status == "completed":
        return "no"
    prefix = {"stopped": "yes: ", "refused": "refused: ", "error": "error: "}.get(status, "")
    return _short(prefix + (o.get("reason") or status), width)


def _mark(value: bool | None) -> str:
    return "n/a" if value is None else ("ok" if value else "FAIL")


_STOP_WIDTH = 30


def _run_cells(o: dict[str, Any]) -> str:
    return (
        f"{_num(_final(o), '.5f'):>9} {_num(_final(o, 'lateral_force_final_N'), '.4f'):>7}"
        f" {_num(_final(o, 'convergence_time_s'), '.2f'):>6}"
        f"  {_stop_cell(o, _STOP_WIDTH):<{_STOP_WIDTH}}"
    )


def _where(at: dict[str, Any]) -> str:
    offset = "(" + ", ".join(f"{v:g}" for v in at["offset_mm"]) + ")"
    return (
        f"{at['misalignment_deg']:g}° at {at['direction_deg']:g}°, offset {offset} mm,"
        f" k×{at['k_factor']:g}"
    )


def format_report(result: dict[str, Any]) -> str:
    """Header (scenario, machine, versions), the gain tuning, the table, FAIL lines, summary."""
    from sim.bench.closed_loop import report_header

    cfg = result["config"]
    rows = result["rows"]
    n = (len(cfg["misalignments_deg"]), len(cfg["directions_deg"]), len(cfg["offsets_mm"]))
    changes = cfg["base_changes"]
    changed = ", ".join(f"{k} = {v!r}" for k, v in changes.items()) if changes else "none"
    lines = report_header(
        f"envelope benchmark: {n[0]} misalignment(s) × {n[1]} direction(s) ×"
        f" {n[2]} offset(s) × {len(cfg['k_factors'])} k factor(s) = {len(rows)} points;"
        f" estimator vs best admittance (gain tuned per misalignment over"
        f" {len(cfg['admittance_gains'])} gains); {cfg['turns']:g} turn(s) per run,"
        f" seed {cfg['seed']}",
        result["machine"],
    )
    lines.append(f"base configuration: changes from the embedded defaults: {changed}")
    lines.append(
        f"k factor: contact.k = factor × world.contact.k ({cfg['world_contact_k']:g} N/m);"
        f" {result['runs']} runs on {result['executor']}"
    )
    lines += ["", "admittance gain per misalignment (rad/s per N·m), final misalignment per gain"]
    for t in result["tuning"]:
        runs = ", ".join(
            f"{r['gain']:g}: "
            + (
                _num(r["final_deg"], ".5f") + "°"
                if r["status"] == "completed"
                else f"{r['status']} {_num(r['final_deg'], '.5f')}°"
            )
            for r in t["runs"]
        )
        lines.append(
            f"  {t['misalignment_deg']:>5g}° (at {_where(t['point'])}): {runs}"
            f" → {t['chosen_gain']:g} ({t['why']})"
        )
    lines.append("")
    run_head = f"{'final°':>9} {'lat N':>7} {'t0.1 s':>6}  {'stopped':<{_STOP_WIDTH}}"
    width = len(run_head)
    checks = ("≤0.005°", "≤0.05N", "≤adm", "2×fast", "done")
    lines.append(
        f"{'':<35} | {'estimator':<{width}} | {'admittance (best gain)':<{width + 7}} |"
        " verdicts (estimator row)"
    )
    lines.append(
        f"{'mis°':>5} {'dir°':>5} {'offset mm':<18} {'k×':>4} | {run_head} |"
        f" {'gain':>6} {run_head} | " + " ".join(f"{c:>7}" for c in checks)
    )
    for r in rows:
        offset = "(" + ", ".join(f"{v:g}" for v in r["offset_mm"]) + ")"
        v = r["verdicts"]
        marks = " ".join(f"{_mark(v[key]):>7}" for key in VERDICTS)
        lines.append(
            f"{r['misalignment_deg']:>5g} {r['direction_deg']:>5g} {offset:<18}"
            f" {r['k_factor']:>4g} | {_run_cells(r['estimator'])} |"
            f" {r['admittance']['gain']:>6g} {_run_cells(r['admittance'])} | {marks}"
        )
    fails = []
    for r in rows:
        v, e, a = r["verdicts"], r["estimator"], r["admittance"]
        why = []
        if v["completed"] is False:
            why.append(f"estimator did not complete ({e['status']}: {e.get('reason')})")
        if v["final"] is False:
            why.append(f"final {_num(_final(e), '.5f')}° > {TARGET_FINAL_DEG:g}°")
        if v["lateral"] is False:
            lat = _final(e, "lateral_force_final_N")
            why.append(f"lateral {_num(lat, '.4f')} N > {TARGET_LATERAL_N:g} N")
        completed = e["status"] == "completed"
        if v["not_worse"] is False and completed:
            why.append(
                f"final {_num(_final(e), '.5f')}° worse than admittance"
                f" {_num(_final(a), '.5f')}° ({a['status']})"
            )
        t_est = _final(e, "convergence_time_s")
        t_adm = _num(_final(a, "convergence_time_s"), ".2f")
        if v["faster"] is False and completed and t_est is None:
            why.append(f"did not converge (0.1°); admittance {t_adm} s ({a['status']})")
        elif v["faster"] is False and completed:
            why.append(
                f"converged at {t_est:.2f} s, admittance {t_adm} s ({a['status']}): not"
                f" {TARGET_SPEEDUP:g}× faster"
            )
        if not completed and e["status"] != "refused":
            why.append("not compared with the admittance (the estimator did not complete)")
        if why:
            fails.append(f"FAIL {_where(r)}: " + "; ".join(why))
    notes = [
        f"note {_where(r)}: {mode} {o['status']}: {o.get('reason')}"
        for r in rows
        for mode, o in (("estimator", r["estimator"]), ("admittance", r["admittance"]))
        if o["status"] in ("refused", "error")
    ]
    if fails or notes:
        lines.append("")
        lines += fails + notes
    s = result["summary"]
    lines.append("")
    statuses = ", ".join(f"{k} {v}" for k, v in sorted(s["estimator_status"].items()))
    lines.append(f"summary: {s['rows']} estimator rows ({statuses})")
    for key, label in VERDICTS.items():
        c = s["counts"][key]
        na = f" ({c['not_applicable']} n/a)" if c["not_applicable"] else ""
        lines.append(f"  {label}: {c['passed']}/{s['rows'] - c['not_applicable']} pass{na}")
    for key, label, spec, unit in (
        ("worst_final_deg", "worst estimator final misalignment (runs that servoed)", ".5f", "°"),
        ("worst_lateral_N", "worst estimator final lateral force (runs that servoed)", ".4f", " N"),
    ):
        w = s[key]
        text = "n/a" if w is None else f"{format(w['value'], spec)}{unit} ({_where(w['at'])})"
        lines.append(f"  {label}: {text}")
    verdict = "every row passes" if s["all_passed"] else "FAIL: not every row passes"
    lines.append(f"  {verdict}")
    lines.append(f"benchmark wall time {result['wall_time_s']:.1f} s")
    return "\n".join(lines)


# -- files -------------------------------------------------------------------------------------

CSV_RUN_KEYS = (
    "status",
    "reason",
    "misalignment_initial_deg",
    "misalignment_final_deg",
    "lateral_force_final_N",
    "convergence_time_s",
    "turns",
    "peak_torque_Nm",
    "joint_limit_violations",
    "qp_failures",
    "wall_s",
)


def output_paths(out_dir: str | Path) -> list[Path]:
    """The files :func:`write_outputs` writes into ``out_dir``."""
    out = Path(out_dir)
    return [out / f"{OUTPUT_STEM}.json", out / f"{OUTPUT_STEM}.csv"]


def _csv_row(r: dict[str, Any]) -> dict[str, Any]:
    row: dict[str, Any] = {
        "misalignment_deg": r["misalignment_deg"],
        "direction_deg": r["direction_deg"],
        "offset_x_mm": r["offset_mm"][0],
        "offset_y_mm": r["offset_mm"][1],
        "offset_z_mm": r["offset_mm"][2],
        "k_factor": r["k_factor"],
        "admittance_gain": r["admittance"]["gain"],
    }
    for prefix, o in (("est", r["estimator"]), ("adm", r["admittance"])):
        metrics = o.get("metrics") or {}
        for key in CSV_RUN_KEYS:
            row[f"{prefix}_{key}"] = o.get(key) if key in o else metrics.get(key)
    for key, value in r["verdicts"].items():
        row[f"ok_{key}"] = "" if value is None else value
    return row


def write_outputs(result: dict[str, Any], out_dir: str | Path, force: bool = False) -> list[Path]:
    """Write ``envelope_benchmark.json`` (the whole result) and ``.csv`` (one row per point)
    into ``out_dir`` (created); refuses to overwrite an existing file unless ``force``."""
    paths = output_paths(out_dir)
    existing = [p for p in paths if p.exists()]
    if existing and not force:
        raise FileExistsError(
            f"{', '.join(map(str, existing))} exist(s); give another directory or --force"
        )
    paths[0].parent.mkdir(parents=True, exist_ok=True)
    paths[0].write_text(json.dumps(result, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    rows = [_csv_row(r) for r in result["rows"]]
    with open(paths[1], "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return paths
