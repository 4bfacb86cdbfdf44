"""Wall time of the reduced (vectorised) closed loop, sim/study/reduced.py, on many study points.

:func:`bench_reduced` runs ``points`` seeded one-turn points in ``processes`` equal batches on
spawned workers (one BLAS thread each) and reports each batch's wall time, the total (worker
start-up included) and the machine. Target: 1000 points in at most 60 s on 2 cores.
Run: ``python -m sim.bench.reduced [points] [processes]``.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any
from unittest import mock

import numpy as np

from sim.bench.report import machine_info

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def bench_points(count: int, seed: int = 0) -> list[dict[str, Any]]:
    """``count`` seeded study points spread over a realistic gain × scenario grid."""
    rng = np.random.default_rng(seed)
    points = []
    for i in range(count):
        bias = rng.uniform(0.0, 0.05)
        angle = rng.uniform(0.0, 2.0 * math.pi)
        points.append(
            {
                "controller": "admittance" if i % 10 == 0 else "estimator",
                "tilt_gain_per_s": float(rng.uniform(0.5, 5.0)),
                "max_tilt_rate_deg_s": float(rng.uniform(1.0, 6.0)),
                "force_gain_m_per_Ns": float(rng.uniform(1e-4, 4e-4)),
                "misalignment_deg": float(rng.uniform(2.0, 8.0)),
                "direction_deg": float(rng.uniform(0.0, 360.0)),
                "k_factor": float(rng.uniform(0.7, 1.3)),
                "torque_bias_x_Nm": float(bias * math.cos(angle)),
                "torque_bias_y_Nm": float(bias * math.sin(angle)),
                "seed": i,
            }
        )
    return points


def _run_batch(points: list[dict[str, Any]]) -> float:
    """Worker: the wall time of simulate_reduced on ``points``, s."""
    from align_ctrl.config import AlignConfig
    from sim.study.reduced import simulate_reduced

    base = AlignConfig().overlay({"runner.turns": 1.0})
    start = time.perf_counter()
    simulate_reduced(points, base)
    return time.perf_counter() - start


def bench_reduced(points: int = 1000, processes: int = 2, seed: int = 0) -> dict[str, Any]:
    """Time ``points`` one-turn points in ``processes`` spawned batches; prints and returns."""
    if points < 1 or processes < 1:
        raise ValueError("points and processes must be >= 1")
    work = bench_points(points, seed)
    size = math.ceil(points / processes)
    batches = [work[i : i + size] for i in range(0, points, size)]
    # One BLAS thread per worker (small solves gain nothing, and would oversubscribe the
    # cores); the spawned workers inherit the environment, restored afterwards.
    with mock.patch.dict(os.environ, dict.fromkeys(_THREAD_VARIABLES, "1")):
        start, spawn = time.perf_counter(), multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=processes, mp_context=spawn) as pool:
            batch_s = list(pool.map(_run_batch, batches))
        total = time.perf_counter() - start
    result = {
        "points": points,
        "processes": processes,
        "batch_points": [len(b) for b in batches],
        "batch_wall_s": batch_s,
        "median_batch_wall_s": statistics.median(batch_s),
        "total_wall_s": total,
        "per_point_ms": 1e3 * total / points,
        "acceptance_total_s": 60.0,
        "machine": machine_info(),
    }
    print(
        f"reduced path: {points} one-turn points in {len(batches)} batches on {processes}"
        f" processes: median batch {result['median_batch_wall_s']:.1f} s, total"
        f" {total:.1f} s ({result['per_point_ms']:.1f} ms/point; acceptance <= 60 s)"
    )
    print(json.dumps(result["machine"], indent=1, default=str))
    return result


if __name__ == "__main__":
    bench_reduced(*(int(a) for a in sys.argv[1:3]))
