"""Gain tuning with Optuna against one objective, on the study machinery (``align-ctrl tune``).

The search space is the study file's ``[random]`` ranges (gains; ``log = true`` searches
log-uniformly), the fixed gains its ``[grid]`` (one value each), the scenarios its
``[scenarios]`` product. A *trial* is one gain set run on every scenario (one chunk, evaluated
by the study's path: the vectorised reduced model or the full stack); its value is the median
of ``objective`` over the scenarios, with a scenario that did not converge (or was stopped by
the supervisor) scored as ``penalty`` — so "fast but fragile" gains lose. Trials run ``workers``
at a time through the same executor as the studies (spawned local processes or a Dask
cluster), with Optuna's ask/tell interface and a seeded TPE sampler, so a run is reproducible.
``optuna`` is an optional dependency (``pip install "align-ctrl[tune]"``).

Like a study point, a trial is an overlay on a base configuration (``base``: the study file's
``[study] config`` and ``--set``; see :mod:`sim.study.params`): the gains it samples, the
fixed ones and the scenario's parameters replace their keys, every other key is the base's.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from align_ctrl.config import AlignConfig
from sim.study.runner import StudyInputError, _executor, base_changes, default_evaluate
from sim.study.spec import (
    StudySpec,
    _product,
    base_config,
    check_values,
    config_digest,
    study_seed,
)

__all__ = ["MINIMISED", "tune"]

# Metrics a tuner may minimise (a failed scenario scores ``penalty``: see tune()).
MINIMISED = (
    "convergence_time_s",
    "misalignment_final_deg",
    "torque_rms_first_half_turn_Nm",
    "settled_torque_Nm",
    "peak_torque_Nm",
)


def _failed(metrics: dict[str, Any]) -> bool:
    return metrics.get("stop_reason") is not None or metrics.get("convergence_time_s") is None


def trial_value(results: list[dict[str, Any]], objective: str, penalty: float) -> float:
    """Median of ``objective`` over the scenarios; a failed scenario counts as ``penalty``."""
    values = [
        penalty if _failed(m) or m.get(objective) is None else float(m[objective]) for m in results
    ]
    return float(np.median(values))


def _evaluate_trial(evaluate, points, turns, base):
    return evaluate(points, turns, base)


def tune(
    spec: StudySpec,
    objective: str,
    trials: int,
    out_dir: str | Path,
    workers: int | None = None,
    scheduler: Any = None,
    penalty: float | None = None,
    echo=print,
    *,
    base: AlignConfig | None = None,
) -> dict[str, Any]:
    """Run ``trials`` Optuna trials on ``base`` (default: :func:`sim.study.spec.base_config`
    of ``spec``); writes ``trials.csv`` and ``best.json`` in ``out_dir``.

    ``penalty``: what a failed scenario scores (default: the episode's duration for
    ``convergence_time_s``, infinity for the other objectives).
    """
    try:
        import optuna
    except ImportError:
        raise StudyInputError(
            'align-ctrl tune needs optuna: pip install "align-ctrl[tune]" (or pip install optuna)'
        ) from None
    if objective not in MINIMISED:
        raise StudyInputError(f"objective {objective!r}: use one of {', '.join(MINIMISED)}")
    if spec.random is None:
        raise StudyInputError(
            "tune searches the [random] ranges of the study file; add e.g. [random] n = 1 and"
            " tilt_gain_per_s = {low = 0.5, high = 8, log = true}"
        )
    fixed = {}
    for name, values in spec.grid.items():
        if len(values) != 1:
            raise StudyInputError(
                f"grid.{name}: tune keeps [grid] gains fixed; give one value, or move it to"
                " [random] as a range"
            )
        fixed[name] = values[0]
    base = base_config(spec) if base is None else base
    check_values(spec, base)
    seed = study_seed(spec, base)
    scenarios = _product(spec.scenarios) or [{}]
    turns = float(spec.study.turns)
    if penalty is None:
        # A failed scenario scores as if it had taken the whole episode: turns at the base's
        # turn rate.
        turn_s = 2.0 * math.pi / abs(base.controller.turn_rate_rad_s)
        penalty = turns * turn_s if objective == "convergence_time_s" else math.inf
    evaluate = default_evaluate(spec.study.path, base)
    sampler = optuna.samplers.TPESampler(seed=int(seed))
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="minimize", sampler=sampler)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    names = ["trial", "value", "failed", *spec.random.ranges]
    trials_csv = out / "trials.csv"
    # Each trial's row is appended (and flushed) as it finishes: an interrupted tuning keeps
    # every trial already run.
    trials_csv.write_text(",".join(names) + "\n", encoding="utf-8")
    with _executor(workers, scheduler, trials) as (executor, where):
        # As many trials in flight as the executor has workers (TPE then proposes each batch
        # from all the trials told so far).
        if scheduler is not None:
            width = 4
        else:
            width = max(1, os.cpu_count() or 1) if workers is None else max(1, workers)
        echo(
            f"tune: {trials} trials × {len(scenarios)} scenarios on {where}, minimising {objective}"
        )
        done = 0
        while done < trials:
            batch = [study.ask() for _ in range(min(width, trials - done))]
            futures = []
            for trial in batch:
                gains = {
                    name: trial.suggest_float(name, r.low, r.high, log=r.log)
                    for name, r in spec.random.ranges.items()
                }
                points = [{**fixed, **gains, **s, "seed": s.get("seed", seed)} for s in scenarios]
                futures.append(executor.submit(_evaluate_trial, evaluate, points, turns, base))
            for trial, future in zip(batch, futures, strict=True):
                results = future.result()
                value = trial_value(results, objective, penalty)
                study.tell(trial, value)
                failed = sum(_failed(m) for m in results)
                row = {"trial": trial.number, "value": value, "failed": failed, **trial.params}
                rows.append(row)
                with trials_csv.open("a", encoding="utf-8") as f:
                    f.write(",".join(repr(row.get(n, "")) for n in names) + "\n")
                    f.flush()
                done += 1
            best = study.best_trial
            echo(
                f"  {done}/{trials} trials; best {objective} {best.value:.4g} with "
                + ", ".join(f"{k} = {v:.4g}" for k, v in best.params.items())
            )
    best = {
        "objective": objective,
        "value": study.best_value,
        "params": {**fixed, **study.best_params},
        "trials": trials,
        "scenarios": len(scenarios),
        "path": spec.study.path,
        "base_config": {"digest": config_digest(base), "changes": base_changes(base)},
    }
    (out / "best.json").write_text(json.dumps(best, indent=2) + "\n", encoding="utf-8")
    return best
