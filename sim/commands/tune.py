"""``align-ctrl tune --config study.toml``: Optuna over the study file's [random] ranges."""

from __future__ import annotations

import argparse
import functools
import json
import sys

from align_ctrl.cli.common import EXIT_INTERRUPTED, UsageError
from sim.commands.study import add_base_set_argument, add_scheduler_arguments, study_inputs


def add_parser(sub) -> None:
    p = sub.add_parser(
        "tune",
        help="tune the gains with Optuna against one objective (optional extra: tune)",
        description=(
            "Search the [random] ranges of a study file with Optuna's seeded TPE sampler; each "
            "trial runs one gain set on every [scenarios] scenario (the study's path) and scores "
            "the median of --objective over them, a non-converged or stopped scenario counting "
            "as the penalty. Trials run --workers at a time on the study executor. Each trial "
            "is an overlay on the study's base configuration ([study] config, --set). Writes "
            "trials.csv and best.json to --out, the trials in Optuna's journal there"
            " (optuna.journal): rerunning the same command resumes (--trials is the total)."
        ),
    )
    p.add_argument("--config", required=True, help="study TOML file with [random] ranges")
    add_base_set_argument(p)
    p.add_argument("--trials", type=int, default=40, help="number of trials (default 40)")
    p.add_argument(
        "--objective",
        default="convergence_time_s",
        help="metric to minimise: convergence_time_s (default), misalignment_final_deg, "
        "torque_rms_first_half_turn_Nm, settled_torque_Nm, peak_torque_Nm",
    )
    workers_help = "local processes (0: in process; at most 4 per usable CPU)"
    p.add_argument("--workers", type=int, help=workers_help)
    add_scheduler_arguments(p)
    p.add_argument("--out", help="output folder (default: studies/<name>-tune)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from sim.study.output import StudyInputError
    from sim.study.tune import tune

    if not 1 <= args.trials <= 100_000:
        raise UsageError(f"--trials {args.trials}: give 1 to 100000")
    spec, base, out, executor = study_inputs(args, "-tune")
    echo = functools.partial(print, file=sys.stderr, flush=True)
    try:
        best = tune(spec, args.objective, args.trials, out, echo=echo, base=base, **executor)
    except StudyInputError as error:
        raise UsageError(str(error)) from None
    except KeyboardInterrupt:
        print(
            f"\nalign-ctrl tune: interrupted; the finished trials are in {out}. Rerun the same"
            " command to resume.",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    print(json.dumps(best, indent=2))
    return 0
