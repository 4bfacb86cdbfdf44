"""``align-ctrl tune --config study.toml``: Optuna over the study file's [random] ranges."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from align_ctrl.cli.common import UsageError
from sim.commands.study import add_base_set_argument, load_study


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
            "trials.csv and best.json to --out."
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
    p.add_argument("--workers", type=int, default=None, help="local processes (0: in process)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="a Dask scheduler")
    p.add_argument("--out", help="output folder (default: studies/<name>-tune)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from sim.study.runner import StudyInputError
    from sim.study.tune import tune

    if not 1 <= args.trials <= 100_000:
        raise UsageError(f"--trials {args.trials}: give 1 to 100000")
    if args.workers is not None and args.workers < 0:
        raise UsageError(f"--workers {args.workers}: give 0 (this process) or more")
    spec, base = load_study(args)
    out = Path(args.out) if args.out else Path("studies") / f"{spec.study.name}-tune"
    try:
        best = tune(
            spec,
            args.objective,
            args.trials,
            out,
            workers=args.workers,
            scheduler=args.scheduler,
            echo=lambda line: print(line, file=sys.stderr, flush=True),
            base=base,
        )
    except StudyInputError as error:
        raise UsageError(str(error)) from None
    print(json.dumps(best, indent=2))
    return 0
