"""How well the real-time runner keeps 1 kHz from Python (``align-ctrl bench runner``).

The closed loop of ``align-ctrl sim`` run in real time (absolute deadlines, sleep then spin,
``gc.freeze()``, SCHED_FIFO when permitted), alone and with one busy process per CPU, at two
spins before the deadline. Per condition: deadline misses, late ticks, lateness and compute
time (median / p99 / max, µs) and what the OS granted (docs/benchmarks.md).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from dataclasses import dataclass, replace
from typing import Any

from sim.bench.report import machine_info, report_header


@dataclass(frozen=True)
class RunnerBenchConfig:
    """``seconds`` of real-time loop per condition; ``conditions`` from ("alone", "cpu load")."""

    seconds: float = 60.0
    conditions: tuple[str, ...] = ("alone", "cpu load")
    spins_s: tuple[float, ...] = (2.0e-4, 8.0e-4)  # busy-wait before each deadline, s

    def __post_init__(self) -> None:
        if not (math.isfinite(self.seconds) and 0 < self.seconds <= 3600):
            raise ValueError("RunnerBenchConfig.seconds must be in (0, 3600]")
        for c in self.conditions:
            if c not in ("alone", "cpu load"):
                raise ValueError(f"unknown condition {c!r}; use 'alone' or 'cpu load'")


def _burn(stop_at: float) -> None:  # a competing CPU-bound process
    x = 0
    while time.monotonic() < stop_at:
        for i in range(10_000):
            x = (x + i * i) % 1_000_003


def _one_run(seconds: float, spin_s: float) -> dict[str, Any]:
    from align_ctrl.config import AlignConfig
    from align_ctrl.deadlines import runner_settings
    from sim.closed_loop import prepare_closed_loop

    config = AlignConfig()
    parts = prepare_closed_loop(config)
    try:
        for driver in (parts.arm, parts.sensor):
            driver.configure()
            driver.activate()
        settings = replace(runner_settings(config, realtime=True), spin_s=spin_s)
        result = parts.loop.run(seconds, settings)
    finally:
        parts.close()
    deadlines = max(result.ticks + result.deadline_misses, 1)
    summary = {"stop_reason": result.stop_reason, "realtime": result.realtime}
    return result.timing_summary() | summary | {"miss_fraction": result.deadline_misses / deadlines}


def run_runner_benchmark(config: RunnerBenchConfig, progress=None) -> dict:
    """Run each condition; a JSON-ready dict."""
    say = progress or (lambda _line: None)
    results: dict[str, Any] = {}
    started = time.perf_counter()
    for condition in config.conditions:
        for spin in config.spins_s:
            key = f"{condition}, spin {1e3 * spin:g} ms"
            say(f"  {key}: {config.seconds:g} s at 1 kHz ...")
            n = mp.cpu_count() if condition == "cpu load" else 0  # one load process per CPU
            stop_at = time.monotonic() + config.seconds + 10.0
            spawn = mp.get_context("spawn")
            burners = [spawn.Process(target=_burn, args=(stop_at,), daemon=True) for _ in range(n)]
            for b in burners:
                b.start()
            if burners:
                time.sleep(0.5)  # let them get going
            try:
                run = _one_run(config.seconds, spin)
                results[key] = run | {"load_processes": n, "spin_s": spin}
            finally:
                for b in burners:
                    b.terminate()
                for b in burners:
                    b.join(timeout=5)
    return {
        "benchmark": "runner",
        "seconds": config.seconds,
        "machine": machine_info(),
        "conditions": results,
        "wall_time_s": time.perf_counter() - started,
    }


def format_runner_report(result: dict) -> str:
    title = "runner benchmark: closed loop with sim drivers in real time, "
    title += f"{result['seconds']:g} s per condition at 1 kHz"
    lines = [
        *report_header(title, result["machine"]),
        "",
        f"  {'condition':<24} {'ticks':>7} {'misses':>7} {'late':>8}  "
        f"{'lateness med/p99/max µs':>24}  {'compute med/p99/max µs':>24}  SCHED_FIFO",
    ]
    for name, r in result["conditions"].items():
        late, comp = r["lateness"], r["compute"]
        fifo = "yes" if r["realtime"].get("sched_fifo") else "no (not permitted)"
        lines.append(
            f"  {name:<24} {r['ticks']:>7} {r['deadline_misses']:>7} {r['late_ticks']:>8}  "
            f"{late['median_us']:>7.0f}/{late['p99_us']:>6.0f}/{late['max_us']:>8.0f}  "
            f"{comp['median_us']:>7.0f}/{comp['p99_us']:>6.0f}/{comp['max_us']:>8.0f}  {fifo}"
        )
        if r["stop_reason"]:
            lines.append(f"  {'':<24} stopped early: {r['stop_reason']}")
    return "\n".join(lines)
