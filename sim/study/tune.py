"""Gain tuning with Optuna against one objective, on the study machinery (``align-ctrl tune``).

The search space is the study file's ``[random]`` ranges, the fixed gains its ``[grid]`` (one
value each), the scenarios its ``[scenarios]`` product. A trial is one gain set (an overlay on
the base configuration) run on every scenario by the study's path; its value is the median of
``objective`` over the scenarios, a scenario that did not converge (or was stopped) scoring
``penalty``, so fragile gains lose. Trials run ``workers`` at a time with Optuna's ask/tell
and a seeded TPE sampler.

Resumable: the trials live in a journal in the output folder, keyed by what it tunes (another
tuning's folder is refused), and ``trials.csv`` is rewritten from it after each batch; trials
left running by a kill are marked failed. A resumed sampler is seeded with the study seed plus
the trials done: reproducible, but not the same search as an unbroken run.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from align_ctrl.cli.common import write_atomic
from align_ctrl.config import AlignConfig
from sim.study.output import (
    LOCK_NAME,
    StudyInputError,
    base_changes,
    check_regular,
    listed,
    locked_output,
)
from sim.study.runner import default_evaluate, open_executor
from sim.study.spec import (
    StudySpec,
    base_config,
    check_values,
    config_digest,
    grid_product,
    json_sha256,
    study_seed,
)

JOURNAL_NAME = "optuna.journal"  # Optuna's storage: every trial, the source of trials.csv
TRIALS_NAME = "trials.csv"
BEST_NAME = "best.json"
_STUDY_NAME = "align-ctrl-tune"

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


def _fixed_gains(spec: StudySpec, objective: str) -> dict[str, Any]:
    """The [grid] gains, one value each, that tune keeps fixed; the request checked."""
    if objective not in MINIMISED:
        raise StudyInputError(f"objective {objective!r}: use one of {', '.join(MINIMISED)}")
    if spec.random is None:
        raise StudyInputError(
            "tune searches the [random] ranges of the study file; add e.g. [random] n = 1 and"
            " tilt_gain_per_s = {low = 0.5, high = 8, log = true}"
        )
    for name, values in spec.grid.items():
        if len(values) != 1:
            raise StudyInputError(
                f"grid.{name}: tune keeps [grid] gains fixed; give one value, or move it to"
                " [random] as a range"
            )
    return {name: values[0] for name, values in spec.grid.items()}


def _trial_points(trial: Any, spec: StudySpec, fixed: dict, scenarios: list, seed: int) -> list:
    """The points of one trial: the gains it suggests on every scenario."""
    ranges = spec.random.ranges
    gains = {n: trial.suggest_float(n, r.low, r.high, log=r.log) for n, r in ranges.items()}
    return [{**fixed, **gains, **s, "seed": s.get("seed", seed)} for s in scenarios]


def _tuning_key(spec: StudySpec, objective: str, penalty: float, fixed: dict, base) -> str:
    """What a tuning's trials depend on, hashed."""
    body = {
        "ranges": {k: v.model_dump() for k, v in sorted(spec.random.ranges.items())},
        "fixed": fixed,
        "scenarios": spec.scenarios,
        "path": spec.study.path,
        "turns": float(spec.study.turns),
        "objective": objective,
        "penalty": repr(float(penalty)),
        "base": config_digest(base),
        "seed": study_seed(spec, base),
    }
    return json_sha256(body, default=repr)


def _check_folder(out: Path) -> None:
    """A tuning folder: new, empty, or one with the journal (nothing else is overwritten)."""
    journal = out / JOURNAL_NAME
    if journal.exists() or journal.is_symlink():
        check_regular(journal, "Fix: give another --out folder.")
        check_outputs(out)
        check_journal(journal)
        return
    names = (entry.name for entry in out.iterdir())
    if foreign := sorted(n for n in names if n != LOCK_NAME and not n.startswith(".")):
        raise StudyInputError(
            f"--out {str(out)!r} is not a tuning folder (no {JOURNAL_NAME}) and holds other"
            f" files ({listed(foreign, 4)}); tune would replace {TRIALS_NAME} and {BEST_NAME}."
            " Fix: give a new or empty --out folder."
        )


def _optuna() -> Any:
    try:
        import optuna
    except ImportError:
        raise StudyInputError(
            'align-ctrl tune needs optuna: pip install "align-ctrl[tune]" (or pip install optuna)'
        ) from None
    return optuna


def _write_trials(path: Path, study: Any, spec: StudySpec) -> None:
    """trials.csv from the storage: one row per completed trial, by number."""
    import optuna

    names = ["trial", "value", "failed", *spec.random.ranges]
    lines = [",".join(names)]
    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    for t in sorted(complete, key=lambda t: t.number):
        row = {"trial": t.number, "value": t.value, "failed": t.user_attrs.get("failed", 0)}
        row.update(t.params)
        lines.append(",".join(repr(row.get(n, "")) for n in names))
    write_atomic(path, "\n".join(lines) + "\n")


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
    security: Any = None,
) -> dict[str, Any]:
    """Run (or resume) ``trials`` trials in total on ``base``; writes ``trials.csv`` and
    ``best.json`` in ``out_dir``. ``penalty``: a failed scenario's score (default: the
    episode's duration for ``convergence_time_s``, else infinity); ``security``: for tls://."""
    optuna = _optuna()
    fixed = _fixed_gains(spec, objective)
    base = base_config(spec) if base is None else base
    check_values(spec, base)
    seed = study_seed(spec, base)
    scenarios = grid_product(spec.scenarios) or [{}]
    turns = float(spec.study.turns)
    if penalty is None:
        turn_s = 2.0 * math.pi / abs(base.controller.turn_rate_rad_s)
        penalty = turns * turn_s if objective == "convergence_time_s" else math.inf
    evaluate = default_evaluate(spec.study.path, base)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    key = _tuning_key(spec, objective, penalty, fixed, base)
    with locked_output(out):
        _check_folder(out)
        study, done = _open_study(optuna, out / JOURNAL_NAME, key, int(seed))
        if done:
            echo(f"tune: resuming {out / JOURNAL_NAME}: {done} trial(s) already done")
        _write_trials(out / TRIALS_NAME, study, spec)
        opened = open_executor(workers, scheduler, max(1, trials - done), security)
        with opened as (executor, where):
            # As many trials in flight as the executor has workers.
            local = (os.cpu_count() or 1) if workers is None else workers
            width = 4 if scheduler is not None else max(1, local)
            echo(
                f"tune: {trials} trials × {len(scenarios)} scenarios on {where}, minimising"
                f" {objective}"
            )
            while done < trials:
                batch = [study.ask() for _ in range(min(width, trials - done))]
                points = [_trial_points(t, spec, fixed, scenarios, seed) for t in batch]
                futures = [executor.submit(evaluate, p, turns, base) for p in points]
                for trial, future in zip(batch, futures, strict=True):
                    results = future.result()
                    trial.set_user_attr("failed", sum(_failed(m) for m in results))
                    study.tell(trial, trial_value(results, objective, penalty))
                    done += 1
                _write_trials(out / TRIALS_NAME, study, spec)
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
        "trials_done": done,
        "scenarios": len(scenarios),
        "path": spec.study.path,
        "base_config": {"digest": config_digest(base), "changes": base_changes(base)},
    }
    write_atomic(out / BEST_NAME, json.dumps(best, indent=2) + "\n")
    return best


def check_outputs(out: Path) -> None:
    """The files tune rewrites must be regular files, checked before the trials run."""
    for name in (TRIALS_NAME, BEST_NAME):
        check_regular(out / name, "tune rewrites it. Fix: remove it, or give another --out folder.")


def check_journal(journal: Path) -> None:
    """Every line of Optuna's journal is one JSON record; a damaged line is refused before
    Optuna reads (it raises mid-run) or appends to it (nothing is added to a damaged file)."""
    with open(journal, "rb") as handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except ValueError:
                record = None
            if not isinstance(record, dict):
                raise StudyInputError(
                    f"{journal}, line {number}: not a journal record (damaged, cut short or"
                    " written by another program). Fix: restore the file, or give another --out"
                    " folder; nothing was added to it."
                )


def _open_study(optuna, journal: Path, key: str, seed: int):
    """(Optuna study in the journal at ``journal``, trials completed), created if new; trials
    left running by a killed run are marked failed; another tuning's journal is refused."""
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    state = optuna.trial.TrialState
    try:
        storage = JournalStorage(JournalFileBackend(str(journal)))
        try:
            study_id = storage.get_study_id_from_name(_STUDY_NAME)
        except KeyError:  # a new journal (or one cut short before its study was created)
            trials, recorded = [], None
        else:
            trials = storage.get_all_trials(study_id, deepcopy=False)
            recorded = storage.get_study_user_attrs(study_id).get("key")
    except Exception as error:  # a damaged journal: Optuna's own errors vary by version
        raise StudyInputError(
            f"{journal} cannot be read as an Optuna journal ({type(error).__name__}:"
            f" {str(error)[:200]}); it was damaged or written by another program. Fix: give"
            " another --out folder, or restore the file."
        ) from None
    if recorded != key and (recorded is not None or trials):
        raise StudyInputError(
            f"{journal.parent} holds another tuning (other ranges, scenarios, objective, path,"
            " turns or base configuration). Fix: give another --out folder, or delete"
            f" {journal.parent} to start this tuning over."
        )
    for trial in trials:
        if trial.state == state.RUNNING:  # its run was killed: it never reported
            storage.set_trial_state_values(trial._trial_id, state=state.FAIL)
    done = sum(t.state == state.COMPLETE for t in trials)
    study = optuna.create_study(
        study_name=_STUDY_NAME,
        storage=storage,
        sampler=optuna.samplers.TPESampler(seed=seed + done),
        direction="minimize",
        load_if_exists=True,
    )
    if recorded is None:
        study.set_user_attr("key", key)
    return study, done
