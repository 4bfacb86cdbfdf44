"""Real-time factor of the closed-loop simulation (``align-ctrl bench sim``).

:func:`run_closed_loop` as ``align-ctrl sim`` runs it and with one thing changed at a time, on
each world, round robin so every variant and world sees the same stretches of machine time;
medians over the rounds ("loop": the loop's wall time, "total": also building it). The loop
does not time its world step, so each round also steps a :class:`~sim.bench.closed_loop.TimedLoop`
per world (docs/benchmarks.md).
"""

from __future__ import annotations

import gc
import math
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.config import AlignConfig
from align_ctrl.estimator import refit_worker_available
from sim.bench.closed_loop import TimedLoop, bench_config
from sim.bench.report import machine_info, met, report_header, timing_stats
from sim.closed_loop import run_closed_loop, turn_ticks

TARGET_SIM_REAL_TIME_FACTOR = 5.0  # the target for the full-stack simulation
# The MuJoCo world step at most this fraction of the quasi-static plant's tick (medians).
TARGET_WORLD_STEP_RATIO = 0.25


@dataclass(frozen=True)
class SimBenchConfig:
    """What ``bench sim`` runs: ``turns`` of the default scenario per variant and world
    (``[world] engine`` names), ``repeats`` rounds; the timed loop after
    ``timing_warmup_ticks`` uncounted ticks."""

    turns: float = 1.0
    sparse_record_every: int = 10
    repeats: int = 3
    worlds: tuple[str, ...] = ("paper", "mujoco")  # both, side by side
    timing_warmup_ticks: int = 200
    config: AlignConfig = field(default_factory=AlignConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.turns) and self.turns > 0):
            raise ValueError("SimBenchConfig.turns must be > 0")
        for name, low in (("sparse_record_every", 1), ("repeats", 1), ("timing_warmup_ticks", 0)):
            if int(getattr(self, name)) < low:
                raise ValueError(f"SimBenchConfig.{name} must be >= {low}")
        worlds = tuple(self.worlds)
        if not worlds or len(set(worlds)) != len(worlds):
            raise ValueError("SimBenchConfig.worlds: at least one world, each once")
        object.__setattr__(self, "worlds", worlds)


@dataclass(frozen=True)
class _SimVariant:
    name: str
    record_every: int
    with_log: bool
    refit_worker: bool  # the shipped closed loop solves the estimator's refits in a worker


def sim_variants(config: SimBenchConfig) -> tuple[_SimVariant, ...]:
    every = config.sparse_record_every
    return (
        _SimVariant("shipped (align-ctrl sim)", 1, False, True),
        _SimVariant("refit in process", 1, False, False),
        _SimVariant(f"record every {every}th tick", every, False, True),
        _SimVariant("+ MCAP log", 1, True, True),
    )


def _sim_run(config: AlignConfig, variant: _SimVariant, tmp: Path) -> dict[str, Any]:
    from align_ctrl.runlog import open_closed_loop_log

    log_path = tmp / "run.mcap"
    worker = {"closed_loop.estimator.refit_worker": variant.refit_worker}
    config = config.overlay({"controller.mode": "estimator", **worker})
    t0, cpu0 = time.perf_counter(), time.process_time()
    log = nullcontext()
    if variant.with_log:
        dump = {"config": config.model_dump(mode="json"), "controller": "estimator"}
        log = open_closed_loop_log(log_path, config=dump)
    with log as writer:
        run = run_closed_loop(config, record_every=variant.record_every, log=writer)
    total, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    # The control ticks only: the smooth stop's cheap ticks would weigh on a short run.
    compute_us = 1e6 * np.asarray(run.loop.compute_s[: run.loop.control_ticks])
    ticks = max(int(run.loop.ticks), 1)
    return {
        "loop_wall_s": run.wall_s,
        "total_wall_s": total,
        "total_cpu_s": cpu,
        "log_bytes": log_path.stat().st_size if variant.with_log else None,
        "qp_failures": int(np.sum(~run.qp_ok)),
        "tilt_end_deg": math.degrees(float(run.tilt_true_rad[-1])),
        "refits_in_worker": run.refits_in_worker,
        # The loop's compute per control tick, and its wall time beyond that per tick.
        "compute_median_us": float(np.median(compute_us)) if compute_us.size else math.nan,
        "compute_p99_us": float(np.percentile(compute_us, 99)) if compute_us.size else math.nan,
        "outside_compute_mean_us": 1e6 * (run.wall_s - float(np.sum(run.loop.compute_s))) / ticks,
    }


def _timed_ticks_us(config: AlignConfig, ticks: int, warmup_ticks: int) -> NDArray[np.float64]:
    """``(ticks, 2)``: µs of the world step and of the controller tick (sense + decide +
    smooth) per tick of :class:`TimedLoop` on ``config``'s world, after ``warmup_ticks``."""
    loop = TimedLoop(config, config.controller.backend, floor=False)
    try:
        for _ in range(warmup_ticks):
            loop.step()
        out = np.empty((ticks, 2))
        for k in range(ticks):
            sense, decide, smooth, _io, world_step = loop.step()[:5]
            out[k] = world_step / 1e3, (sense + decide + smooth) / 1e3
    finally:
        loop.close()
    return out


def _load_average() -> list[float] | None:
    """1, 5 and 15 min load averages (``None`` where the OS has none)."""
    try:
        return [float(v) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def _variant_row(
    variant: _SimVariant, done: list[dict[str, Any]], ticks: int, simulated: float
) -> dict[str, Any]:
    """One variant on one world: medians over the rounds, the spread, the verdict."""

    def median(key: str) -> float:
        return float(np.median([r[key] for r in done]))

    loop, total, cpu = median("loop_wall_s"), median("total_wall_s"), median("total_cpu_s")
    rtfs = [simulated / r["total_wall_s"] for r in done]
    return {
        "variant": variant.name,
        "record_every": variant.record_every,
        "mcap_log": variant.with_log,
        "refit_worker": variant.refit_worker,
        "refits_in_worker": done[-1]["refits_in_worker"],
        "ticks": ticks,
        "simulated_s": simulated,
        "repeats": len(done),
        "loop_wall_s": loop,
        "total_wall_s": total,
        "rtf_loop": simulated / loop,
        "rtf_total": simulated / total,
        "rtf_total_min": min(rtfs),
        "rtf_total_max": max(rtfs),
        "total_cpu_s": cpu,
        "rtf_cpu": simulated / cpu,
        **{k: median(k) for k in ("compute_median_us", "compute_p99_us")},
        "outside_compute_mean_us": median("outside_compute_mean_us"),
        **{k: done[-1][k] for k in ("log_bytes", "qp_failures", "tilt_end_deg")},
        "meets_rtf_target": bool(simulated / total >= TARGET_SIM_REAL_TIME_FACTOR),
    }


def _tick_timing(rounds: list[NDArray[np.float64]], warmup_ticks: int) -> dict[str, Any]:
    """The timed loop of one world: pooled over the rounds, and each round's medians."""
    pooled = np.concatenate(rounds)
    return {
        "ticks_per_round": int(rounds[0].shape[0]),
        "rounds": len(rounds),
        "warmup_ticks": warmup_ticks,
        "world_step": timing_stats(pooled[:, 0]),
        "controller_tick": timing_stats(pooled[:, 1]),
        "world_step_round_medians_us": [float(np.median(r[:, 0])) for r in rounds],
        "controller_tick_round_medians_us": [float(np.median(r[:, 1])) for r in rounds],
    }


def _world_step_ratio(worlds: dict[str, Any]) -> dict[str, Any] | None:
    """MuJoCo world step / quasi-static plant tick (median, p99), when both were measured."""
    if "mujoco" not in worlds or "paper" not in worlds:
        return None
    mj, qs = (worlds[w]["timing"]["world_step"] for w in ("mujoco", "paper"))
    median = mj["median_us"] / qs["median_us"]
    return {
        "median": median,
        "p99": mj["p99_us"] / qs["p99_us"],
        "target": TARGET_WORLD_STEP_RATIO,
        "meets_target": bool(median <= TARGET_WORLD_STEP_RATIO),
    }


def run_sim_benchmark(
    config: SimBenchConfig, progress: Callable[[str], None] | None = None
) -> dict[str, Any]:
    """Every variant on every world and the per-tick costs, JSON-ready;
    ``result["worlds"][name]`` holds one world's ``variants`` and ``timing``."""
    say = progress if progress is not None else (lambda _message: None)
    started = time.perf_counter()
    load_before = _load_average()
    base = config.config.overlay({"runner.turns": config.turns})
    scenarios = {world: base.overlay({"world.engine": world}) for world in config.worlds}
    variants = sim_variants(config)
    ticks = turn_ticks(base)
    simulated = (ticks + 1) * base.runner.dt  # run_closed_loop runs ticks + 1 world steps of dt
    warmup = int(config.timing_warmup_ticks)
    runs = {world: [[] for _ in variants] for world in config.worlds}
    timed: dict[str, list[NDArray[np.float64]]] = {world: [] for world in config.worlds}
    with tempfile.TemporaryDirectory(prefix="align-ctrl-bench-") as tmp:
        # Warm-up: first calls into pinocchio, OSQP, Ruckig, the MCAP writer, MuJoCo.
        for scenario in scenarios.values():
            _sim_run(scenario.overlay({"runner.turns": 0.005}), variants[-1], Path(tmp))
        for repeat in range(int(config.repeats)):
            for i, variant in enumerate(variants):
                for world, scenario in scenarios.items():
                    done = runs[world][i]
                    done.append(_sim_run(scenario, variant, Path(tmp)))
                    rtf = simulated / done[-1]["total_wall_s"]
                    say(f"  round {repeat + 1}: {world}: {variant.name}: {rtf:.2f}× real time")
            for world, scenario in scenarios.items():
                timed[world].append(_timed_ticks_us(scenario, ticks + 1, warmup))
                step = float(np.median(timed[world][-1][:, 0]))
                say(f"  round {repeat + 1}: {world}: world step median {step:.1f} µs")
    worlds: dict[str, Any] = {}
    for world in config.worlds:
        rows = zip(variants, runs[world], strict=True)
        worlds[world] = {
            "engine": world,
            "variants": [
                _variant_row(variant, done, ticks + 1, simulated) for variant, done in rows
            ],
            "timing": _tick_timing(timed[world], warmup),
        }
    return {
        "benchmark": "sim",
        "config": bench_config(config),
        "machine": machine_info(mujoco="mujoco" in config.worlds),
        "load_average_before": load_before,
        "load_average_after": _load_average(),
        "gc_enabled": gc.isenabled(),
        "refit_worker_available": refit_worker_available(),
        "target_rtf": TARGET_SIM_REAL_TIME_FACTOR,
        "worlds": worlds,
        "world_step_ratio": _world_step_ratio(worlds),
        "wall_time_s": time.perf_counter() - started,
    }


def _loads(values: list[float] | None) -> str:
    return "n/a" if values is None else "/".join(f"{v:.2f}" for v in values)


def _spread(values: Sequence[float]) -> str:
    return f"{min(values):.1f}-{max(values):.1f}"


def format_sim_report(result: dict[str, Any]) -> str:
    """Machine and load, a row per variant and world, the per-tick costs, the verdicts."""
    cfg = result["config"]
    worlds = result["worlds"]
    m = result["machine"]
    lines = report_header(
        f"sim benchmark: run_closed_loop, 'estimator' controller, default scenario, worlds"
        f" {', '.join(worlds)}, {cfg['turns']:g} turn(s) per run, {cfg['repeats']} round(s);"
        f" RTF = simulated s / wall s (median; min-max over the rounds)",
        m,
    )
    lines += [
        f"gc enabled: {result['gc_enabled']}; refit worker available:"
        f" {result['refit_worker_available']}; RTF cpu = simulated s / CPU s of this process"
        " (leaves out the time the VM's vCPU was taken away, and the worker's CPU)",
        f"machine load: load average 1/5/15 min {_loads(result['load_average_before'])} before,"
        f" {_loads(result['load_average_after'])} after, on {m['cpu_usable']} usable CPUs"
        " (the min-max columns are the rounds' spread)",
    ]
    wname = max(len("world"), *(len(w) for w in worlds))
    lines += ["", *_rtf_lines(worlds, wname), "", *_tick_lines(worlds, wname)]
    ratio = result["world_step_ratio"]
    if ratio is not None:
        lines.append(
            f"  world step mujoco / paper (quasi-static plant tick): median {ratio['median']:.3f},"
            f" p99 {ratio['p99']:.3f}"
        )
    lines.append("")
    for world, w in worlds.items():
        for r in w["variants"]:
            lines.append(
                f"target full-stack sim ≥ {result['target_rtf']:g}× real time, {world},"
                f" {r['variant']}: {r['rtf_total']:.2f}× → {met(r['meets_rtf_target'])}"
            )
    if ratio is not None:
        lines.append(
            f"target MuJoCo world step ≤ {ratio['target']:g} × quasi-static plant tick"
            f" (medians): {ratio['median']:.3f} → {met(ratio['meets_target'])}"
        )
    lines.append(f"benchmark wall time {result['wall_time_s']:.1f} s")
    return "\n".join(lines)


def _rtf_lines(worlds: dict[str, Any], wname: int) -> list[str]:
    """One row per variant and world, the worlds of a variant next to each other."""
    first = next(iter(worlds.values()))["variants"]
    labels = [("  " if i else "") + r["variant"] for i, r in enumerate(first)]
    width = max(len(label) for label in labels)
    lines = [
        f"  {'variant':<{width}}  {'world':<{wname}}  {'sim s':>6}  {'loop s':>7}"
        f"  {'RTF loop':>8}  {'total s':>7}  {'RTF total':>9}  {'min-max':>11}  {'RTF cpu':>7}"
        f"  {'log MB':>6}  {'refits in worker':>16}"
    ]
    for i, label in enumerate(labels):
        for j, (world, w) in enumerate(worlds.items()):
            r = w["variants"][i]
            log_mb = f"{r['log_bytes'] / 1e6:.1f}" if r["log_bytes"] is not None else "-"
            spread = f"{r['rtf_total_min']:.2f}-{r['rtf_total_max']:.2f}"
            name = label if j == 0 else ""
            lines.append(
                f"  {name:<{width}}  {world:<{wname}}  {r['simulated_s']:>6.2f}"
                f"  {r['loop_wall_s']:>7.2f}  {r['rtf_loop']:>8.2f}  {r['total_wall_s']:>7.2f}"
                f"  {r['rtf_total']:>9.2f}  {spread:>11}  {r['rtf_cpu']:>7.2f}  {log_mb:>6}"
                f"  {r['refits_in_worker']:>16}"
            )
    return lines


def _tick_lines(worlds: dict[str, Any], wname: int) -> list[str]:
    """The per-tick costs per world: the timed loop's and the shipped run's."""
    timing = next(iter(worlds.values()))["timing"]
    lines = [
        f"per control tick, µs (the same closed loop stepped tick by tick, perf_counter_ns;"
        f" {timing['ticks_per_round']} ticks per round × {timing['rounds']} round(s) pooled,"
        f" after {timing['warmup_ticks']} warm-up ticks each): world step = world.step()"
        " (the plant's tick), controller tick = sense + decide + smooth; in the shipped"
        " full-stack run: the loop's compute per control tick (read → write → recording) and the"
        " rest of its wall time per tick (world step + loop), mean",
        f"  {'world':<{wname}}  {'world step':>10}  {'p99':>7}  {'rounds':>13}"
        f"  {'ctrl tick':>9}  {'p99':>7}  {'rounds':>13}  {'run tick':>8}  {'p99':>7}"
        f"  {'run rest':>8}",
    ]
    for world, w in worlds.items():
        t, shipped = w["timing"], w["variants"][0]
        step, tick = t["world_step"], t["controller_tick"]
        lines.append(
            f"  {world:<{wname}}  {step['median_us']:>10.1f}  {step['p99_us']:>7.1f}"
            f"  {_spread(t['world_step_round_medians_us']):>13}  {tick['median_us']:>9.1f}"
            f"  {tick['p99_us']:>7.1f}  {_spread(t['controller_tick_round_medians_us']):>13}"
            f"  {shipped['compute_median_us']:>8.1f}  {shipped['compute_p99_us']:>7.1f}"
            f"  {shipped['outside_compute_mean_us']:>8.1f}"
        )
    return lines
