"""Cost of the 1 kHz control tick inside the closed loop (``align-ctrl bench controller``).

One :class:`TimedLoop` per controller backend, built as the closed loop builds its
``"estimator"`` controller; the loops take turns in blocks of ticks, each tick cut into the
:data:`PIECES` timed with ``perf_counter_ns``. Warm-up ticks are not counted; the garbage
collector stays enabled, as in a real run (docs/benchmarks.md).
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import qpsolvers

from align_ctrl.assembly import assemble, open_devices
from align_ctrl.config import AlignConfig
from sim.bench.floor import FLOOR_PIECES, LibraryFloor
from sim.bench.report import (
    bench_files,
    machine_info,
    met,
    report_header,
    timing_stats,
    write_csv,
    write_json,
)

TARGET_TICK_MEDIAN_US = 150.0  # the median tick cost aimed at
TARGET_OVER_FLOOR = 3.0  # the median tick aimed at, in multiples of the library floor
TARGET_P99_OVER_MEDIAN = 3.0  # the tick's p99 aimed at, in multiples of its median
DEADLINE_US = 1000.0  # one 1 kHz period
BLOCK_TICKS = 500  # backends alternate in blocks of this many ticks
PIECES = ("estimator", "controller", "smoother", "tick", "glue", "plant", "qp_solve", *FLOOR_PIECES)


def available_backends() -> list[str]:
    """``"osqp"`` (persistent workspace) and ``"qpsolvers:<name>"`` for every solver installed."""
    return ["osqp", *(f"qpsolvers:{name}" for name in qpsolvers.available_solvers)]


def bench_config(config) -> dict[str, Any]:
    """A bench configuration as JSON-ready data (the AlignConfig as its model dump)."""
    out = {f.name: getattr(config, f.name) for f in fields(config) if f.name != "config"}
    return out | {"config": config.config.model_dump(mode="json")}


@dataclass(frozen=True)
class ControllerBenchConfig:
    """What ``bench controller`` runs (``config``: mode forced to estimator, each backend)."""

    ticks: int = 10_000  # counted per backend, after the warm-up
    warmup_ticks: int = 200
    backends: tuple[str, ...] = ()  # empty: "osqp" and every importable qpsolvers one
    config: AlignConfig = field(default_factory=AlignConfig)

    def __post_init__(self) -> None:
        if int(self.ticks) < 1 or int(self.warmup_ticks) < 0:
            raise ValueError("ControllerBenchConfig: ticks >= 1 and warmup_ticks >= 0")
        object.__setattr__(self, "backends", tuple(self.backends) or tuple(available_backends()))


class TimedLoop:
    """The closed loop's assembly (``"estimator"`` controller), tick by tick, each piece timed."""

    def __init__(self, config: AlignConfig, backend: str, *, floor: bool = True) -> None:
        config = config.overlay({"controller.mode": "estimator", "controller.backend": backend})
        self.loop = loop = assemble(config, open_devices(config, transport="sim"))
        self.world = world = loop.devices.world
        self.plant = plant = world.plant
        self.arm, self.sensor, self.pipeline = loop.arm, loop.sensor, loop.pipeline
        self.arm.start_servoing()
        self.sensor.start()
        self.tilt_start_deg = math.degrees(plant.truth().tilt_rad)
        self.qp_failures = 0
        self.estimate_ready_tick: int | None = None
        self.ticks = 0
        self.floor = LibraryFloor(self.pipeline) if floor else None  # bench sim: not timed

    def step(self) -> tuple[float, ...]:
        """One tick: ns of (sense, decide, smooth, I/O, plant), the backend-reported QP solve
        time (s, NaN if none), its iterations (−1 if not reported), then ns of the library
        floor's kinematics, QP solve and Ruckig update on the tick's data (zeros without one)."""
        clock = time.perf_counter_ns
        pipeline = self.pipeline
        t0 = clock()
        state = self.arm.read()
        reading = self.sensor.read()
        t1 = clock()
        sensed = pipeline.sense(state, reading)
        t2 = clock()
        out = pipeline.decide(state.t, state.q, sensed)
        t3 = clock()
        command = pipeline.smooth(state.t, out)
        t4 = clock()
        self.arm.write(command)
        t5 = clock()
        self.world.step()
        t6 = clock()
        if not out.ok:
            self.qp_failures += 1
        if sensed[2].ready and self.estimate_ready_tick is None:
            self.estimate_ready_tick = self.ticks
        self.ticks += 1
        d = out.diagnostics
        floor = (0, 0, 0) if self.floor is None else self.floor.step(state.q, out.dq)
        pieces = t2 - t1, t3 - t2, t4 - t3, t1 - t0 + t5 - t4, t6 - t5
        return *pieces, d.solve_time_s, d.iterations, *floor

    def close(self) -> None:
        """Stop the estimator's refit worker and release the world's devices."""
        self.loop.close()


def _backend_result(loop: TimedLoop, r: np.ndarray) -> tuple[dict[str, Any], dict[str, list]]:
    """One backend's statistics and per-tick samples (µs) from :meth:`TimedLoop.step` rows."""
    est, ctl, smo, glue, plant = (r[:, i] / 1e3 for i in range(5))
    tick = est + ctl + smo
    fk, qp, ruckig = (r[:, i] / 1e3 for i in range(7, 10))
    floor = fk + qp + ruckig
    values = (est, ctl, smo, tick, glue, plant, r[:, 5] * 1e6, fk, qp, ruckig, floor)
    series = dict(zip(PIECES, values, strict=True))
    tick_median = float(np.median(tick))
    over_floor = tick_median / float(np.median(floor))
    p99_over_median = float(np.percentile(tick, 99)) / tick_median
    iterations = r[:, 6]
    reported = iterations[iterations >= 0]
    truth = loop.plant.truth()
    stats = {
        "stats": {name: timing_stats(values) for name, values in series.items()},
        "tick_over_deadline_fraction": float(np.mean(tick > DEADLINE_US)),
        "tick_and_glue_over_deadline_fraction": float(np.mean(tick + glue > DEADLINE_US)),
        "qp_iterations_median": float(np.median(reported)) if reported.size else None,
        "qp_iterations_max": int(reported.max()) if reported.size else None,
        "qp_failures": loop.qp_failures,
        "estimate_ready_tick": loop.estimate_ready_tick,
        "tilt_start_deg": loop.tilt_start_deg,
        "tilt_end_deg": math.degrees(truth.tilt_rad),
        "lateral_force_end_N": float(np.hypot(*truth.force_valve_N[:2])),
        "meets_tick_target": bool(tick_median < TARGET_TICK_MEDIAN_US),
        "floor_osqp_extension": loop.floor.qp.fast_path,
        "tick_over_floor": over_floor,
        "tick_p99_over_median": p99_over_median,
        "meets_floor_target": bool(over_floor <= TARGET_OVER_FLOOR),
        "meets_p99_target": bool(p99_over_median <= TARGET_P99_OVER_MEDIAN),
    }
    per_tick = {name: values.tolist() for name, values in series.items()}
    return stats, per_tick | {"iterations": iterations.astype(int).tolist()}


def run_controller_benchmark(
    config: ControllerBenchConfig, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """One closed loop per backend in lockstep, JSON-ready; ``result["samples"][backend]
    [piece]``: the per-tick µs (NaN / −1 where the backend reports none)."""
    say = progress if progress is not None else (lambda _message: None)
    started = time.perf_counter()
    loops = {backend: TimedLoop(config.config, backend) for backend in config.backends}
    total = config.warmup_ticks + config.ticks
    raw = {backend: np.zeros((total, 10)) for backend in loops}
    report_every = max(total // 4, 1)
    # Blocks: close enough in time to share the machine's state, long enough that one loop
    # does not evict the other's caches every tick.
    for first in range(0, total, BLOCK_TICKS):
        block = range(first, min(first + BLOCK_TICKS, total))
        for backend, loop in loops.items():
            for k in block:
                raw[backend][k] = loop.step()
        done = block.stop
        if done % report_every < BLOCK_TICKS or done == total:
            say(f"  ticks {done}/{total} ({time.perf_counter() - started:.1f} s)")
    counted = {b: _backend_result(loop, raw[b][config.warmup_ticks :]) for b, loop in loops.items()}
    return {
        "benchmark": "controller",
        "config": bench_config(config),
        "machine": machine_info(),
        "gc_enabled": gc.isenabled(),
        "deadline_us": DEADLINE_US,
        "target_tick_median_us": TARGET_TICK_MEDIAN_US,
        "target_tick_over_floor": TARGET_OVER_FLOOR,
        "target_tick_p99_over_median": TARGET_P99_OVER_MEDIAN,
        "backends": {backend: stats for backend, (stats, _) in counted.items()},
        "samples": {backend: per_tick for backend, (_, per_tick) in counted.items()},
        "wall_time_s": time.perf_counter() - started,
    }


_PIECE_LABELS = {
    "estimator": "sense: FK+J, θ, estimator",
    "controller": "decide: QP controller",
    "smoother": "smooth: Ruckig step",
    "tick": "tick = sum of the three",
    "glue": "I/O: read + write",
    "plant": "plant tick (sim only)",
    "qp_solve": "  of which QP solve",
    "floor_fk": "floor: Pinocchio FK + J",
    "floor_qp": "floor: one OSQP solve",
    "floor_ruckig": "floor: one Ruckig update",
    "floor": "floor = sum of the three",
}


def format_controller_report(result: dict[str, Any]) -> str:
    """Machine header, one block of per-piece statistics per backend, the target verdicts."""
    cfg = result["config"]
    sc = cfg["config"]["world"]
    lines = report_header(
        f"controller benchmark: closed loop on the spring plant, 'estimator' controller,"
        f" {sc['misalignment_deg']:g}° tilt, offset {tuple(v * 1e3 for v in sc['offset'])} mm;"
        f" {cfg['ticks']} ticks counted per backend after {cfg['warmup_ticks']} warm-up ticks,"
        f" backends run in lockstep",
        result["machine"],
    )
    lines.append(f"times in µs (perf_counter_ns); gc enabled: {result['gc_enabled']}")
    width = max(len(label) for label in _PIECE_LABELS.values())
    columns = (("median", 8), ("p90", 8), ("p99", 8), ("max", 9), ("mean", 8))
    for backend, b in result["backends"].items():
        header = "".join(f"  {name:>{w}}" for name, w in columns)
        lines += ["", f"backend {backend}:", f"  {'piece':<{width}}{header}"]
        for piece in PIECES:
            s = b["stats"][piece]
            cells = "  (not reported by this backend)"
            if s is not None:
                cells = "".join(f"  {s[name + '_us']:>{w}.1f}" for name, w in columns)
            lines.append(f"  {_PIECE_LABELS[piece]:<{width}}{cells}")
        iters, median = "QP iterations not reported", b["qp_iterations_median"]
        if median is not None:
            iters = f"QP iterations median {median:g}, max {b['qp_iterations_max']}"
        over = 100 * b["tick_over_deadline_fraction"]
        lines += [
            f"  ticks > {result['deadline_us']:g} µs: {over:.2f} %"
            f" (with glue {100 * b['tick_and_glue_over_deadline_fraction']:.2f} %); {iters};"
            f" QP failures {b['qp_failures']}",
            f"  sanity: estimate ready at tick {b['estimate_ready_tick']}, true tilt"
            f" {b['tilt_start_deg']:.2f}° → {b['tilt_end_deg']:.3f}°, lateral force at the end"
            f" {b['lateral_force_end_N']:.3f} N",
            f"  tick median / floor median = {b['tick_over_floor']:.2f}; tick p99 / median ="
            f" {b['tick_p99_over_median']:.2f}; the floor's OSQP solve through"
            f" {'its extension' if b['floor_osqp_extension'] else 'the public API'}",
        ]
    lines.append("")
    target = result["target_tick_median_us"]
    for backend, b in result["backends"].items():
        median, verdict = b["stats"]["tick"]["median_us"], met(b["meets_tick_target"])
        lines.append(f"target tick median < {target:g} µs, {backend}: {median:.1f} µs → {verdict}")
        ratio, bound = b["tick_over_floor"], result["target_tick_over_floor"]
        lines.append(
            f"target tick median ≤ {bound:g} × floor, {backend}: {ratio:.2f} ×"
            f" → {met(b['meets_floor_target'])}"
        )
        ratio, bound = b["tick_p99_over_median"], result["target_tick_p99_over_median"]
        lines.append(
            f"target tick p99 ≤ {bound:g} × median, {backend}: {ratio:.2f} ×"
            f" → {met(b['meets_p99_target'])}"
        )
    lines.append(f"benchmark wall time {result['wall_time_s']:.1f} s")
    return "\n".join(lines)


output_paths = bench_files("controller_benchmark")


def write_controller_outputs(result: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """``controller_benchmark.json`` (no samples) and ``.csv`` (a row per tick and backend)."""
    json_path, csv_path = output_paths(out_dir)
    write_json(json_path, {k: v for k, v in result.items() if k != "samples"})
    columns = (*PIECES, "iterations")
    rows = (
        {"backend": backend, "tick": i}
        | {f"{c}_us" if c in PIECES else c: v for c, v in zip(columns, values, strict=True)}
        for backend, series in result["samples"].items()
        for i, values in enumerate(zip(*(series[c] for c in columns), strict=True))
    )
    write_csv(csv_path, rows)
    return [json_path, csv_path]
