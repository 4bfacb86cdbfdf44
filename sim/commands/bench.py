"""``align-ctrl bench …``: benchmarks (accuracy against bounds, cost per call).

``bench estimator`` runs the online estimator, a θ-blind circle fit, the paper's kinematic
average and the Cramér–Rao bound side by side on simulated turns; ``bench controller`` times the
pieces of the 1 kHz tick (estimator, QP controller, Ruckig) inside the closed loop on the spring
plant, for every QP backend installed; ``bench sim`` measures the real-time factor of the whole
closed-loop simulation (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from align_ctrl.cli.common import UsageError


def add_parser(sub) -> None:
    bench = sub.add_parser(
        "bench",
        help="benchmarks: estimator accuracy vs the Cramér–Rao bound, controller tick cost, "
        "simulation speed",
        description=(
            "estimator: accuracy of the online estimator against simpler methods and the "
            "Cramér–Rao bound, and its cost per update. controller: cost of each piece of the "
            "1 kHz tick inside the closed loop, per QP backend. sim: real-time factor of the "
            "closed-loop simulation (see docs/benchmarks.md)."
        ),
    )
    names = bench.add_subparsers(dest="name", metavar="NAME", required=True)

    estimator = names.add_parser(
        "estimator",
        help="the estimator against a circle fit, the kinematic average and the CRLB",
        description=(
            "|n| = tan 5° in 8 directions per seed, paper contact model, 2.5e-4 N·m "
            "torque noise, 0.05 N·m untared bias, 1 kHz, 10 s per turn, random start angle. "
            "Prints the direction and magnitude errors at fractions of a turn for the online "
            "estimator, a θ-blind circle fit and the mean kinematic ñ(z_G), the Cramér–Rao "
            "bound, a z_G-noise sweep and the cost per update (see docs/benchmarks.md)."
        ),
    )
    estimator.add_argument(
        "--quick", action="store_true", help="one seed, shorter timing stream (~15 s)"
    )
    estimator.add_argument(
        "--out-dir",
        help="write estimator_benchmark.json, .csv and .png into this directory",
    )
    estimator.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="random seeds, each with 8 directions (default 8, or 1 with --quick)",
    )
    estimator.add_argument(
        "--json",
        action="store_true",
        help="print the JSON result to stdout (the table then goes to stderr)",
    )
    estimator.set_defaults(handler=run)

    controller = names.add_parser(
        "controller",
        help="cost of estimator, QP controller and Ruckig per 1 kHz tick, per QP backend",
        description=(
            "One closed loop per controller backend ('osqp' and every installed "
            "'qpsolvers:<name>'), built as in `align-ctrl sim` (estimator controller, 5° tilt, "
            "5 mm offset), run in lockstep on the spring plant. Each tick is timed piece by "
            "piece with perf_counter_ns: estimator update, controller update, Ruckig step, "
            "their sum (the tick), the glue (I/O, kinematics) and the plant's own tick; "
            "median, p90, p99 and max in µs (see docs/benchmarks.md)."
        ),
    )
    controller.add_argument(
        "--ticks",
        type=int,
        default=10_000,
        help="ticks counted per backend, after 200 warm-up ticks (default 10000 = 10 s)",
    )
    controller.add_argument(
        "--out-dir",
        help="write controller_benchmark.json (summary) and .csv (every tick) into this directory",
    )
    controller.add_argument(
        "--json",
        action="store_true",
        help="print the JSON summary to stdout (the table then goes to stderr)",
    )
    controller.set_defaults(handler=run_controller)

    sim = names.add_parser(
        "sim",
        help="real-time factor of the closed-loop simulation (with/without recording, MCAP log)",
        description=(
            "Runs the closed loop of `align-ctrl sim` (estimator controller, default scenario) "
            "as shipped, then with the estimator's refit in process, truth recorded every 10th "
            "tick, and an MCAP run log to a temporary file, round robin; prints the median "
            "simulated seconds / wall seconds for each (see docs/benchmarks.md)."
        ),
    )
    sim.add_argument(
        "--turns",
        type=float,
        default=1.0,
        help="valve turns per variant, 10 simulated seconds each (default 1)",
    )
    sim.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="rounds over all variants; the report gives medians (default 3)",
    )
    sim.add_argument(
        "--json",
        action="store_true",
        help="print the JSON result to stdout (the table then goes to stderr)",
    )
    sim.set_defaults(handler=run_sim)

    runner = names.add_parser(
        "runner",
        help="deadline misses and lateness of the real-time 1 kHz runner, alone and under load",
        description=(
            "Runs the closed loop with the sim drivers in real time (absolute deadlines, "
            "gc.freeze, SCHED_FIFO if permitted) for --seconds, alone and with one busy "
            "process per CPU; prints deadline misses and lateness / compute time median, p99 "
            "and max (see docs/benchmarks.md)."
        ),
    )
    runner.add_argument("--seconds", type=float, default=60.0, help="per condition (60)")
    runner.add_argument(
        "--condition",
        choices=("alone", "cpu load", "both"),
        default="both",
        help="which conditions to run (default both)",
    )
    runner.add_argument("--json", action="store_true", help="JSON to stdout, table to stderr")
    runner.set_defaults(handler=run_runner)


def _out_dir(value: str | None) -> Path | None:
    if value is None:
        return None
    out_dir = Path(value)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out-dir {value!r} is a file; give a directory")
    return out_dir


def run(args: argparse.Namespace) -> int:
    if args.seeds is not None and args.seeds < 1:
        raise UsageError(f"--seeds {args.seeds}: use at least 1 seed")
    out_dir = _out_dir(args.out_dir)

    from sim.bench import estimator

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


def run_controller(args: argparse.Namespace) -> int:
    if not (1 <= args.ticks <= 1_000_000):
        raise UsageError(f"--ticks {args.ticks}: give 1 to 1000000 ticks")
    out_dir = _out_dir(args.out_dir)

    from sim.bench import closed_loop

    config = closed_loop.ControllerBenchConfig(ticks=args.ticks)
    report = sys.stderr if args.json else sys.stdout
    print(
        f"bench controller: {config.warmup_ticks} + {config.ticks} ticks per backend,"
        f" backends {', '.join(config.backends)}",
        file=sys.stderr,
    )
    result = closed_loop.run_controller_benchmark(
        config, progress=lambda line: print(line, file=sys.stderr)
    )
    print(closed_loop.format_controller_report(result), file=report)
    if out_dir is not None:
        paths = closed_loop.write_controller_outputs(result, out_dir)
        print("wrote " + ", ".join(str(p) for p in paths), file=report)
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "samples"}, indent=2))
    return 0


def run_sim(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.turns) and 0 < args.turns <= 20):
        raise UsageError(f"--turns {args.turns}: give a number of turns in (0, 20]")

    if not 1 <= args.repeats <= 50:
        raise UsageError(f"--repeats {args.repeats}: give a number of rounds in [1, 50]")

    from sim.bench import closed_loop

    config = closed_loop.SimBenchConfig(turns=args.turns, repeats=args.repeats)
    report = sys.stderr if args.json else sys.stdout
    count = len(closed_loop._sim_variants(config))
    print(
        f"bench sim: {config.turns:g} turn(s) per run, {count} variants, {config.repeats} rounds",
        file=sys.stderr,
    )
    result = closed_loop.run_sim_benchmark(
        config, progress=lambda line: print(line, file=sys.stderr)
    )
    print(closed_loop.format_sim_report(result), file=report)
    if args.json:
        print(json.dumps(result, indent=2))
    return 0


def run_runner(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.seconds) and 0 < args.seconds <= 3600):
        raise UsageError(f"--seconds {args.seconds}: give seconds in (0, 3600]")

    from sim.bench import runner

    conditions = ("alone", "cpu load") if args.condition == "both" else (args.condition,)
    config = runner.RunnerBenchConfig(seconds=args.seconds, conditions=conditions)
    report = sys.stderr if args.json else sys.stdout
    print(f"bench runner: {', '.join(conditions)}; {config.seconds:g} s each", file=sys.stderr)
    result = runner.run_runner_benchmark(config, progress=lambda line: print(line, file=sys.stderr))
    print(runner.format_runner_report(result), file=report)
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    return 0
