"""The envelope benchmark (``align-ctrl bench envelope``): the estimator controller against the
best-tuned torque admittance over misalignment × direction × grasp offset × k belief.

A run is the base configuration with a point's keys on top, one closed loop reduced to its
metrics (:func:`run_point`); the admittance's gain is tuned per misalignment at the tuning
point. A run is ``completed``, ``stopped`` (by the supervisor), ``refused`` (before servoing)
or ``error``: a row, never a crash. Runs go to the studies' process pool (0 workers: this
process). Grid, verdicts and results: docs/benchmarks.md.
"""

from __future__ import annotations

import itertools
import math
import time
import traceback
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

from align_ctrl.cli.common import usable_cpus
from align_ctrl.config import AlignConfig
from align_ctrl.configure import robot_kinematics
from align_ctrl.metrics import TILT_TOLERANCE_RAD, closed_loop_metrics
from sim.bench.report import machine_info
from sim.closed_loop import run_closed_loop, to_record
from sim.study.output import one_line

# 90° apart, turned 10° so that none lies on an axis of the valve frame (offset, sensor axes).
DEFAULT_DIRECTIONS_DEG = (10.0, 100.0, 190.0, 280.0)
SECOND_OFFSET_M = (-0.004, 0.003, -0.0015)  # a grasp offset off every axis, m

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
_REFUSAL_MODULE = "align_ctrl.errors"


# ``--quick``: 2 misalignments × 1 direction × the offset, 2 admittance gains.
QUICK_GRID = {
    "misalignments_deg": (5.0, 12.0),
    "directions_deg": DEFAULT_DIRECTIONS_DEG[:1],
    "offsets_m": (SECOND_OFFSET_M,),
    "k_factors": (1.0,),
    "admittance_gains": (0.01, 0.04),
}


@dataclass(frozen=True)
class EnvelopeConfig:
    """What the benchmark runs: the base configuration and the grid (SI: offsets in m)."""

    base: AlignConfig
    misalignments_deg: tuple[float, ...] = (0.0, 0.3, 2.0, 5.0, 7.5, 10.0, 12.0, 15.0)
    directions_deg: tuple[float, ...] = DEFAULT_DIRECTIONS_DEG
    # None: the base's world.offset and SECOND_OFFSET_M (once if equal)
    offsets_m: tuple[tuple[float, float, float], ...] | None = None
    k_factors: tuple[float, ...] = (1.0,)
    admittance_gains: tuple[float, ...] = (0.005, 0.01, 0.02, 0.04, 0.08)  # rad/s per N·m
    workers: int | None = None  # None: one per usable CPU; 0: in this process

    def __post_init__(self) -> None:
        offsets = self.offsets_m
        if offsets is None:
            own = tuple(float(v) for v in self.base.world.offset)
            pairs = zip(own, SECOND_OFFSET_M, strict=True)
            same = all(math.isclose(a, b, abs_tol=1e-12) for a, b in pairs)
            offsets = (own,) if same else (own, SECOND_OFFSET_M)
        grid = {"offsets_m": tuple(tuple(float(v) for v in o) for o in offsets)}
        for name in ("misalignments_deg", "directions_deg", "k_factors", "admittance_gains"):
            grid[name] = tuple(float(v) for v in getattr(self, name))
        for name, values in grid.items():
            if not values:
                raise ValueError(f"EnvelopeConfig.{name} needs at least one value")
            object.__setattr__(self, name, tuple(dict.fromkeys(values)))  # each value once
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
        grid = (self.misalignments_deg, self.directions_deg, self.offsets_m, self.k_factors)
        return [Point(*values) for values in itertools.product(*grid)]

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
        return point_text(self.describe())


def _mm(offset_m: Sequence[float]) -> list[float]:
    return [round(v * 1e3, 6) for v in offset_m]


def point_text(at: dict[str, Any]) -> str:
    """A point as the reports name it: "15° at 280°, offset (-4, 3, -1.5) mm, k×1.4"."""
    offset = "(" + ", ".join(f"{v:g}" for v in at["offset_mm"]) + ")"
    return (
        f"{at['misalignment_deg']:g}° at {at['direction_deg']:g}°, offset {offset} mm,"
        f" k×{at['k_factor']:g}"
    )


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


def _is_refusal(error: BaseException) -> bool:
    """A ``ValueError`` or an ``align_ctrl.errors`` error raised before the control loop (not
    out of ``align_ctrl.loop.run_control_loop``)."""
    kinds = type(error).__mro__
    if not (isinstance(error, ValueError) or any(k.__module__ == _REFUSAL_MODULE for k in kinds)):
        return False
    return not any(
        frame.f_code.co_name == "run_control_loop"
        and frame.f_globals.get("__name__") == "align_ctrl.loop"
        for frame, _ in traceback.walk_tb(error.__traceback__)
    )


# The figures of closed_loop_metrics a row keeps.
KEPT_METRICS = (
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


# The supervisor's wording of a wrench stop on the first sample: a refusal, not a stopped run.
REFUSED_PREFIX = "refused before servoing"


def _error_outcome(error: BaseException, wall_s: float, status: str = "error") -> dict[str, Any]:
    reason = str(error) if status == "refused" else one_line(error)
    return {"status": status, "reason": reason, "metrics": None, "events": [], "wall_s": wall_s}


def run_point(base: AlignConfig, overrides: dict[str, Any]) -> dict[str, Any]:
    """One run of ``base`` with ``overrides``: ``{"status", "reason", "metrics" (the kept
    keys, or None), "events", "wall_s"}``; never raises an ``Exception``."""
    start = time.perf_counter()
    try:
        config = base.overlay(overrides)
        run = run_closed_loop(config)
    except Exception as error:
        wall_s = time.perf_counter() - start
        if _is_refusal(error):
            return _error_outcome(error, wall_s, "refused")
        return {**_error_outcome(error, wall_s), "traceback": traceback.format_exc(limit=-8)}
    reason = run.stop_reason
    if (reason or "").startswith("interrupted"):
        # Ctrl-C stopped this run smoothly; it ends the benchmark too (a cut run is not judged).
        raise KeyboardInterrupt
    status = "completed" if reason is None else "stopped"
    if reason is not None and reason.startswith(REFUSED_PREFIX):
        status = "refused"  # the supervisor's first-sample stop: before any motion
    out = {"status": status, "reason": reason, "metrics": None, "events": list(run.events)}
    if len(run.t):  # (a run records at least the tick it stopped at)
        try:
            limits = robot_kinematics(config)
            record = to_record(run, limits.lower_limits, limits.upper_limits)
            metrics = closed_loop_metrics(record, config.controller.mode, wall_s=run.wall_s)
            out["metrics"] = {key: metrics[key] for key in KEPT_METRICS}
        except Exception as error:
            out["status"], out["reason"] = "error", f"metrics: {one_line(error)}"
    out["wall_s"] = time.perf_counter() - start
    return out


class _NowExecutor(Executor):
    """workers=0: each run in this process, when it is submitted (the studies' inline executor
    runs a task only when its result is asked for, which ``wait`` never does)."""

    def submit(self, fn, /, *args, **kwargs):
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as error:
            future.set_exception(error)
        return future


def figure(outcome: dict[str, Any] | None, key: str = "misalignment_final_deg") -> float | None:
    """One kept metric of a run's outcome; None when the run left none."""
    metrics = (outcome or {}).get("metrics")
    return None if metrics is None else metrics[key]


def _choose_gain(
    runs: list[tuple[float, dict[str, Any]]], fallback: float
) -> tuple[float, str, dict[str, Any] | None]:
    """(gain, why, its outcome at the tuning point or None)."""
    completed = [(g, o) for g, o in runs if o["status"] == "completed" and figure(o) is not None]
    ran = [(g, o) for g, o in runs if figure(o) is not None]
    for pool, why in (
        (completed, "smallest final misalignment among completed runs"),
        (ran, "no gain completed the turn: smallest final misalignment of those that ran"),
    ):
        if pool:
            g, o = min(pool, key=lambda pair: figure(pair[1]))
            return g, why, o
    return fallback, "no gain ran at the tuning point: the configuration's gain", None


def _verdicts(est: dict[str, Any], adm: dict[str, Any]) -> dict[str, bool | None]:
    """True / False, or None where it cannot be judged."""
    if est["status"] == "refused":
        return {key: (True if key == "completed" else None) for key in VERDICTS}
    final, lateral = figure(est), figure(est, "lateral_force_final_N")
    completed = est["status"] == "completed"
    adm_final = figure(adm) if adm["status"] == "completed" else None
    # The estimator must complete; it is not worse than an admittance that did not.
    not_worse = completed and final is not None and (adm_final is None or final <= adm_final)
    t_est = figure(est, "convergence_time_s")
    t_adm = figure(adm, "convergence_time_s") if adm["status"] == "completed" else None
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
    what = f"tuning: {what}" if kind == "tune" else what
    final = figure(o)
    text = f", final {final:.5f}°" if final is not None else ""
    reason = f" ({o['reason']})" if o.get("reason") else ""
    return f"{what}, {point.label()}: {o['status']}{reason}{text}, {o['wall_s']:.1f} s"


def _tuning_entry(point: Point, runs: dict[float, dict[str, Any]], chosen: tuple) -> dict:
    """One misalignment's gain tuning: every gain's outcome and the choice."""
    return {
        "misalignment_deg": point.misalignment_deg,
        "point": point.describe(),
        "runs": [
            {"gain": g, "status": o["status"], "reason": o["reason"], "final_deg": figure(o)}
            for g, o in runs.items()
        ],
        "chosen_gain": chosen[0],
        "why": chosen[1],
    }


def run_envelope(
    config: EnvelopeConfig, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Run the grid; the JSON-ready result (rows, tuning, summary, machine). Every gain runs at
    a misalignment's tuning point first; its chosen gain then runs at that misalignment's other
    points (its tuning run is reused at the tuning point)."""
    say = progress or (lambda line: None)
    start = time.perf_counter()
    base, points, gains = config.base, config.points(), config.admittance_gains
    fallback = float(base.controller.admittance_gain)
    tuning_points = {m: config.tuning_point(m) for m in config.misalignments_deg}
    # By (kind, misalignment for "tune" or point index, gain): every finished run.
    outcomes: dict[tuple, dict[str, Any]] = {}
    chosen: dict[float, tuple[float, str, dict[str, Any] | None]] = {}
    total = len(tuning_points) * len(gains) + 2 * len(points)
    total -= sum(1 for p in points if p == tuning_points[p.misalignment_deg])  # reused
    requested = usable_cpus() if config.workers is None else config.workers
    from sim.study.runner import open_executor

    pool = (
        nullcontext((_NowExecutor(), "this process"))
        if requested == 0
        else open_executor(min(requested, usable_cpus()), None, total)
    )
    with pool as (executor, where):
        say(f"bench envelope: {total} runs on {where}")
        pending: dict[Future, tuple] = {}

        def submit(key: tuple, point: Point, mode: str, gain: float | None = None) -> None:
            overrides = point_overrides(point, base, mode, gain)
            pending[executor.submit(run_point, base, overrides)] = key

        for m, p in tuning_points.items():
            for g in gains:
                submit(("tune", m, g), p, "admittance", g)
        for i, p in enumerate(points):
            submit(("est", i, None), p, "estimator")
        while pending:
            finished, _ = wait(list(pending), return_when=FIRST_COMPLETED)
            for future in finished:
                key = kind, index, gain = pending.pop(future)
                try:
                    outcomes[key] = outcome = future.result()
                except Exception as error:  # the worker died (BrokenProcessPool, ...)
                    outcomes[key] = outcome = _error_outcome(error, 0.0)
                point = tuning_points[index] if kind == "tune" else points[index]
                elapsed = time.perf_counter() - start
                text = _progress_text(kind, point, gain, outcome)
                say(f"[{len(outcomes)}/{total} {elapsed / 60:.1f} min] {text}")
                if kind != "tune" or any(("tune", index, g) not in outcomes for g in gains):
                    continue
                m = index
                chosen[m] = _choose_gain([(g, outcomes["tune", m, g]) for g in gains], fallback)
                gain, why, tuned = chosen[m]
                say(f"admittance gain for {m:g}°: {gain:g} ({why})")
                total += tuned is None  # the tuning point is not reused
                for i, p in enumerate(points):
                    if p.misalignment_deg == m and (tuned is None or p != tuning_points[m]):
                        submit(("adm", i, gain), p, "admittance", gain)
    rows = []
    for i, p in enumerate(points):
        gain, _, tuned = chosen[p.misalignment_deg]
        e, a = outcomes["est", i, None], {**outcomes.get(("adm", i, gain), tuned), "gain": gain}
        rows.append({**p.describe(), "estimator": e, "admittance": a, "verdicts": _verdicts(e, a)})
    tuning = [
        _tuning_entry(p, {g: outcomes["tune", m, g] for g in gains}, chosen[m])
        for m, p in tuning_points.items()
    ]
    return {
        "config": config.describe(),
        "machine": machine_info(),
        "executor": where,
        "runs": len(outcomes),
        "tuning": tuning,
        "rows": rows,
        "summary": _summary(rows),
        "wall_time_s": time.perf_counter() - start,
    }


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    tallies = {"passed": True, "failed": False, "not_applicable": None}
    counts = {
        key: {name: sum(r["verdicts"][key] is v for r in rows) for name, v in tallies.items()}
        for key in VERDICTS
    }
    # The worst figures are over the runs that servoed: a refused start says nothing of the
    # controller.
    servoed = [r for r in rows if r["estimator"]["status"] != "refused"]

    def worst(key: str) -> dict[str, Any] | None:
        judged = [r for r in servoed if figure(r["estimator"], key) is not None]
        if not judged:
            return None
        r = max(judged, key=lambda r: figure(r["estimator"], key))
        at = {k: r[k] for k in ("misalignment_deg", "direction_deg", "offset_mm", "k_factor")}
        return {"value": figure(r["estimator"], key), "at": at}

    statuses = dict(Counter(r["estimator"]["status"] for r in rows))
    return {
        "rows": len(rows),
        "counts": counts,
        "all_passed": all(all(v is not False for v in r["verdicts"].values()) for r in rows),
        "estimator_status": statuses,
        "worst_final_deg": worst("misalignment_final_deg"),
        "worst_lateral_N": worst("lateral_force_final_N"),
    }
