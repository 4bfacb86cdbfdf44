"""``align-ctrl bench …``: benchmarks (accuracy against bounds, cost per call).

``bench estimator`` runs the online estimator, a θ-blind circle fit, the paper's kinematic
average and the Cramér–Rao bound side by side on simulated turns (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from align_ctrl.cli.common import UsageError


def add_parser(sub) -> None:
    bench = sub.add_parser(
        "bench",
        help="benchmark the estimator against simpler methods and the Cramér–Rao bound",
        description=(
            "estimator: |n| = tan 5° in 8 directions per seed, paper contact model, 2.5e-4 N·m "
            "torque noise, 0.05 N·m untared bias, 1 kHz, 10 s per turn, random start angle. "
            "Prints the direction and magnitude errors at fractions of a turn for the online "
            "estimator, a θ-blind circle fit and the mean kinematic ñ(z_G), the Cramér–Rao "
            "bound, a z_G-noise sweep and the cost per update (see docs/benchmarks.md)."
        ),
    )
    bench.add_argument("name", choices=["estimator"])
    bench.add_argument(
        "--quick", action="store_true", help="one seed, shorter timing stream (~15 s)"
    )
    bench.add_argument(
        "--out-dir",
        help="write estimator_benchmark.json, .csv and .png into this directory",
    )
    bench.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="random seeds, each with 8 directions (default 8, or 1 with --quick)",
    )
    bench.add_argument(
        "--json",
        action="store_true",
        help="print the JSON result to stdout (the table then goes to stderr)",
    )
    bench.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.seeds is not None and args.seeds < 1:
        raise UsageError(f"--seeds {args.seeds}: use at least 1 seed")
    out_dir = None
    if args.out_dir is not None:
        out_dir = Path(args.out_dir)
        if out_dir.exists() and not out_dir.is_dir():
            raise UsageError(f"--out-dir {args.out_dir!r} is a file; give a directory")

    from benchmarks import estimator

    config = estimator.quick_config(args.seeds) if args.quick else estimator.full_config(args.seeds)
    report = sys.stderr if args.json else sys.stdout
    print(
        f"bench estimator: {config.seeds * config.directions} trials"
        f" ({'quick' if args.quick else 'full'} mode)",
        file=sys.stderr,
    )
    result = estimator.run_benchmark(config, progress=lambda line: print(line, file=sys.stderr))
    print(estimator.format_report(result), file=report)
    if out_dir is not None:
        paths = estimator.write_outputs(result, out_dir)
        print("wrote " + ", ".join(str(p) for p in paths), file=report)
    if args.json:
        print(json.dumps(result, indent=2))
    return 0
