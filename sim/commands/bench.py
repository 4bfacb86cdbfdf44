"""``align-ctrl bench …``: the benchmarks of :mod:`sim.bench` (estimator, controller, sim,
runner, envelope, sensing), each its options checked before it runs, its report on stdout (on
stderr with ``--json``) and its files in ``--out-dir`` (docs/benchmarks.md, docs/sensing.md).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from pathlib import Path

from align_ctrl.cli.common import (
    UsageError,
    add_config_arguments,
    add_force_argument,
    load_effective,
    output_folder,
    usable_cpus,
)

# Limits of the command line, not parameters of a benchmark: no grid axis of the envelope has
# a reason for more than 64 values, and 10,000 seeds (80,000 trials) take about a day.
MAX_LIST = 64
MAX_SEEDS = 10_000


def _add_out_dir(parser, files: str) -> None:
    parser.add_argument("--out-dir", help=f"write {files} into this directory")
    add_force_argument(parser, "the files in --out-dir")


def _add_workers(parser, help: str) -> None:
    parser.add_argument("--workers", type=int, default=None, help=help)


def add_parser(sub) -> None:
    bench = sub.add_parser(
        "bench",
        help="benchmarks: estimator accuracy vs the Cramér–Rao bound, controller tick cost, "
        "simulation speed, the closed loop's envelope",
        description="the benchmarks, each against its bounds or targets (docs/benchmarks.md)",
    )
    names = bench.add_subparsers(dest="name", metavar="NAME", required=True)

    def benchmark(name: str, handler, help: str, description: str):
        parser = names.add_parser(name, help=help, description=description)
        parser.add_argument(
            "--json",
            action="store_true",
            help="print the JSON result to stdout (the table then goes to stderr)",
        )
        parser.set_defaults(handler=handler)
        return parser

    estimator = benchmark(
        "estimator",
        run,
        "the estimator against a circle fit, the kinematic average and the CRLB",
        "the online estimator against a θ-blind circle fit, the mean kinematic ñ(z_G) and the"
        " Cramér–Rao bound on simulated turns, a z_G-noise sweep and the cost per update"
        " (docs/benchmarks.md)",
    )
    estimator.add_argument(
        "--quick", action="store_true", help="one seed, shorter timing stream (~15 s)"
    )
    _add_out_dir(estimator, "estimator_benchmark.json, .csv and .png")
    estimator.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="random seeds, each with 8 directions (default 8, or 1 with --quick)",
    )

    controller = benchmark(
        "controller",
        run_controller,
        "cost of estimator, QP controller and Ruckig per 1 kHz tick, per QP backend",
        "one closed loop of `align-ctrl sim` per QP backend, in lockstep on the spring plant;"
        " each piece of the tick timed: median, p90, p99, max in µs (docs/benchmarks.md)",
    )
    controller.add_argument(
        "--ticks",
        type=int,
        default=10_000,
        help="ticks counted per backend, after 200 warm-up ticks (default 10000 = 10 s)",
    )
    _add_out_dir(controller, "controller_benchmark.json (summary) and .csv (every tick)")

    sim = benchmark(
        "sim",
        run_sim,
        "real-time factor of the closed-loop simulation per world (with/without recording,"
        " MCAP log), world-step and controller-tick cost",
        "the real-time factor of `align-ctrl sim` as shipped and with one change at a time, on"
        " each world of --worlds, and the world step and controller tick per world"
        " (docs/benchmarks.md)",
    )
    sim.add_argument(
        "--worlds",
        default="paper,mujoco",
        help="comma-separated worlds ([world] engine) to measure side by side"
        " (default paper,mujoco)",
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

    runner = benchmark(
        "runner",
        run_runner,
        "deadline misses and lateness of the real-time 1 kHz runner, alone and under load",
        "the closed loop with the sim drivers in real time for --seconds, alone and under"
        " load: deadline misses, lateness and compute time (docs/benchmarks.md)",
    )
    runner.add_argument("--seconds", type=float, default=60.0, help="per condition (60)")
    runner.add_argument(
        "--condition",
        choices=("alone", "cpu load", "both"),
        default="both",
        help="which conditions to run (default both)",
    )

    envelope = benchmark(
        "envelope",
        run_envelope,
        "estimator vs best-tuned admittance over misalignment × direction × offset × k",
        "one turn of the estimator controller and one of the best-tuned torque admittance at"
        " every point of the grid, with the verdicts per row; the exit code is 0 whatever the"
        " verdicts (docs/benchmarks.md)",
    )
    add_config_arguments(envelope, "the base configuration every point is an overlay on")
    envelope.add_argument(
        "--misalignments-deg",
        help="comma-separated initial tilts, deg (default 0,0.3,2,5,7.5,10,12,15)",
    )
    envelope.add_argument(
        "--directions-deg",
        help="comma-separated tilt directions in the valve frame, deg (default 10,100,190,280)",
    )
    envelope.add_argument(
        "--offsets-mm",
        help="grasp offsets, mm: X,Y,Z triples separated by ';', 'config' for the"
        " configuration's world.offset (default 'config;-4,3,-1.5'); a value that starts"
        " with '-' needs --offsets-mm=...",
    )
    envelope.add_argument(
        "--k-factors",
        help="comma-separated beliefs contact.k = factor × world.contact.k (default 1;"
        " ±40 %%: 0.6,1,1.4)",
    )
    envelope.add_argument(
        "--admittance-gains",
        help="comma-separated admittance gains to tune over, rad/s per N·m"
        " (default 0.005,0.01,0.02,0.04,0.08)",
    )
    envelope.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: 5° and 12° × 1 direction × the offset (-4, 3, -1.5) mm, gains"
        " 0.01,0.04 (6 runs); the options above still override it",
    )
    _add_workers(
        envelope,
        "processes running points at a time (default: one per usable CPU, never more;"
        " 0: in this process)",
    )
    _add_out_dir(envelope, "envelope_benchmark.json and .csv")

    sensing = benchmark(
        "sensing",
        run_sensing,
        "the closed loop from the valve F/T, the wrist F/T and the joint torques (MuJoCo)",
        "the closed loop on the MuJoCo world from each [sensing] source, the wrist's baselines"
        " beside it, and the joints source over joint-torque noise × drift; the exit code is 0"
        " whatever the figures (docs/sensing.md)",
    )
    add_config_arguments(sensing, "the base configuration every run is an overlay on")
    sensing.add_argument(
        "--directions-deg",
        help="comma-separated tilt directions in the valve frame, deg (default every 45°)",
    )
    sensing.add_argument(
        "--noises-nm",
        dest="noises_Nm",
        help="comma-separated joint-torque noise stds to sweep, N·m (default"
        " 0.01,0.03,0.05,0.1,0.3)",
    )
    sensing.add_argument(
        "--drift-factors",
        help="comma-separated factors on [world.joint_torque] drift_Nm_per_s (default 0,1,5)",
    )
    _add_workers(
        sensing, "processes running at a time (default: one per usable CPU; 0: in this process)"
    )


def _progress(line: str) -> None:
    print(line, file=sys.stderr)  # looked up at each call: redirect_stderr applies


def _out_dir(args: argparse.Namespace, paths) -> Path | None:
    """--out-dir checked before the benchmark runs: writable, without the benchmark's files
    ``paths(folder)`` unless --force."""
    if args.out_dir is None:
        return None
    out_dir = output_folder(args.out_dir, "--out-dir")
    existing = ", ".join(str(p) for p in paths(out_dir) if p.exists())
    if existing and not args.force:
        raise UsageError(
            f"--out-dir {args.out_dir!r}: {existing} exist(s); give another directory or --force"
        )
    return out_dir


def _finish(args, text: str, result: dict, out_dir=None, write=None, **dumps) -> int:
    """The report on stdout (stderr with --json, the JSON on stdout) and the files written."""
    report = sys.stderr if args.json else sys.stdout
    print(text, file=report)
    if out_dir is not None:
        print("wrote " + ", ".join(str(p) for p in write(result, out_dir)), file=report)
    if args.json:
        print(json.dumps(result, indent=2, **dumps))
    return 0


def run(args: argparse.Namespace) -> int:
    if args.seeds is not None and not 1 <= args.seeds <= MAX_SEEDS:
        raise UsageError(f"--seeds {args.seeds}: use 1 to {MAX_SEEDS} seeds")
    from sim.bench import estimator, estimator_report

    out_dir = _out_dir(args, estimator_report.output_paths)
    seeds = {} if args.seeds is None else {"seeds": args.seeds}
    config = estimator.quick_config(args.seeds) if args.quick else estimator.BenchConfig(**seeds)
    mode = "quick" if args.quick else "full"
    _progress(f"bench estimator: {config.seeds * config.directions} trials ({mode} mode)")
    result = estimator.run_benchmark(config, progress=_progress)
    text = estimator_report.format_report(result)
    return _finish(args, text, result, out_dir, estimator_report.write_outputs)


def run_controller(args: argparse.Namespace) -> int:
    if not (1 <= args.ticks <= 1_000_000):
        raise UsageError(f"--ticks {args.ticks}: give 1 to 1000000 ticks")
    from sim.bench import closed_loop

    out_dir = _out_dir(args, closed_loop.output_paths)
    config = closed_loop.ControllerBenchConfig(ticks=args.ticks)
    _progress(
        f"bench controller: {config.warmup_ticks} + {config.ticks} ticks per backend,"
        f" backends {', '.join(config.backends)}"
    )
    result = closed_loop.run_controller_benchmark(config, progress=_progress)
    summary = {k: v for k, v in result.items() if k != "samples"}
    text = closed_loop.format_controller_report(result)
    write = closed_loop.write_controller_outputs
    return _finish(args, text, summary, out_dir, lambda _, folder: write(result, folder))


def run_sim(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.turns) and 0 < args.turns <= 20):
        raise UsageError(f"--turns {args.turns}: give a number of turns in (0, 20]")
    if not 1 <= args.repeats <= 50:
        raise UsageError(f"--repeats {args.repeats}: give a number of rounds in [1, 50]")
    worlds = _worlds(args.worlds)
    from sim.bench import sim_speed

    config = sim_speed.SimBenchConfig(turns=args.turns, repeats=args.repeats, worlds=worlds)
    _progress(
        f"bench sim: {config.turns:g} turn(s) per run, {len(sim_speed.sim_variants(config))}"
        f" variants × worlds {', '.join(config.worlds)}, {config.repeats} rounds"
    )
    result = sim_speed.run_sim_benchmark(config, progress=_progress)
    return _finish(args, sim_speed.format_sim_report(result), result)


def _worlds(value: str) -> tuple[str, ...]:
    """--worlds checked before anything runs: registered worlds, each once, and MuJoCo
    importable if asked for."""
    from align_ctrl import registry

    known = registry.names("world")
    items = tuple(v.strip() for v in value.split(","))
    if any(not v for v in items):
        raise UsageError(
            f"--worlds {value!r}: an empty item; give comma-separated worlds from"
            f" {', '.join(known)}, e.g. paper,mujoco"
        )
    unknown = [v for v in items if v not in known]
    if unknown:
        raise UsageError(
            f"--worlds {value!r}: unknown world(s) {', '.join(map(repr, unknown))}; the worlds"
            f" are {', '.join(known)}"
        )
    if len(set(items)) != len(items):
        raise UsageError(f"--worlds {value!r}: a world is given twice; give each once")
    if "mujoco" in items:
        try:
            import mujoco  # noqa: F401
        except ImportError as error:
            raise UsageError(
                f"--worlds {value!r}: the mujoco world needs the mujoco package ({error});"
                " install it (python3 -m pip install -e .) or leave mujoco out of --worlds"
            ) from None
    return items


def run_runner(args: argparse.Namespace) -> int:
    from sim.bench import runner

    conditions = ("alone", "cpu load") if args.condition == "both" else (args.condition,)
    try:
        config = runner.RunnerBenchConfig(seconds=args.seconds, conditions=conditions)
    except ValueError as error:
        raise UsageError(f"--seconds {args.seconds}: {error}") from None
    _progress(f"bench runner: {', '.join(conditions)}; {config.seconds:g} s each")
    result = runner.run_runner_benchmark(config, progress=_progress)
    return _finish(args, runner.format_runner_report(result), result, default=str)


def _floats(value: str | None, flag: str, unique: bool = True) -> tuple[float, ...] | None:
    if value is None:
        return None
    items = value.replace(" ", "").split(",")
    numbers = "give comma-separated numbers, e.g. 0,2.5,5"
    if any(not v for v in items):
        raise UsageError(f"{flag} {value!r}: an empty item; {numbers}")
    try:
        out = tuple(float(v) for v in items)
    except ValueError:
        raise UsageError(f"{flag} {value!r}: {numbers}") from None
    if not out or not all(math.isfinite(v) for v in out):
        raise UsageError(f"{flag} {value!r}: give at least one finite number")
    if unique and len(set(out)) != len(out):
        raise UsageError(f"{flag} {value!r}: a value is given twice; give each once")
    if len(out) > MAX_LIST:
        raise UsageError(f"{flag}: {len(out)} values; give at most {MAX_LIST}")
    return out


def _offsets(value: str | None, base) -> dict[str, tuple[tuple[float, float, float], ...]]:
    """--offsets-mm as the grid's ``offsets_m`` (m), empty when not given."""
    if value is None:
        return {}
    out = []
    for item in [v.strip() for v in value.split(";") if v.strip()]:
        if item == "config":
            out.append(tuple(float(v) for v in base.world.offset))
            continue
        mm = _floats(item, "--offsets-mm", unique=False)
        if len(mm) != 3:
            raise UsageError(
                f"--offsets-mm {value!r}: each offset is X,Y,Z in mm (or 'config'); got {item!r}"
            )
        out.append(tuple(v * 1e-3 for v in mm))
    if not out:
        raise UsageError(f"--offsets-mm {value!r}: give at least one offset")
    return {"offsets_m": tuple(out)}


def _workers(args: argparse.Namespace) -> None:
    if args.workers is not None and args.workers < 0:
        raise UsageError(f"--workers {args.workers}: give 0 (this process) or more")


def _grid(args: argparse.Namespace, names) -> dict:
    """The list options given, parsed: {name: values} for each attribute name."""
    flags = {name: "--" + name.replace("_", "-").lower() for name in names}
    grid = {name: _floats(getattr(args, name), flag) for name, flag in flags.items()}
    return {name: values for name, values in grid.items() if values is not None}


def run_envelope(args: argparse.Namespace) -> int:
    from sim.bench import envelope, envelope_report
    from sim.closed_loop import sensor_transport

    _workers(args)
    base = load_effective(args).config
    try:
        sensor_transport(base)
    except ValueError as error:
        raise UsageError(str(error)) from None
    names = ("misalignments_deg", "directions_deg", "k_factors", "admittance_gains")
    grid = (envelope.QUICK_GRID if args.quick else {}) | _grid(args, names)
    grid |= _offsets(args.offsets_mm, base)
    workers = args.workers
    cpus = usable_cpus()
    if workers is not None and workers > cpus:
        _progress(f"bench envelope: --workers {workers} > {cpus} usable CPUs; using {cpus}")
        workers = cpus
    try:
        config = envelope.EnvelopeConfig(base=base, workers=workers, **grid)
    except ValueError as error:  # a grid value out of its bounds
        raise UsageError(str(error)) from None
    out_dir = _out_dir(args, envelope_report.output_paths)
    if not math.isclose(base.contact.k, base.world.contact.k):
        _progress(
            f"bench envelope: note: the base's contact.k = {base.contact.k:g} is replaced by"
            f" factor × world.contact.k = {base.world.contact.k:g} × {config.k_factors}"
        )
    result = envelope.run_envelope(config, progress=_progress)
    write = functools.partial(envelope_report.write_outputs, force=args.force)
    text = envelope_report.format_report(result)
    return _finish(args, text, result, out_dir, write, allow_nan=False)


def run_sensing(args: argparse.Namespace) -> int:
    from sim.bench import sensing

    _workers(args)
    base = load_effective(args).config
    grid = _grid(args, ("directions_deg", "noises_Nm", "drift_factors"))
    if any(not 0 <= v <= 5 for v in grid.get("noises_Nm", ())):
        raise UsageError(f"--noises-nm {args.noises_Nm}: each std in 0 to 5 N·m")
    if any(not 0 <= v <= 50 for v in grid.get("drift_factors", ())):
        raise UsageError(f"--drift-factors {args.drift_factors}: each factor in 0 to 50")
    config = sensing.SensingBenchConfig(base=base, workers=args.workers, **grid)
    result = sensing.run_sensing_benchmark(config, _progress)
    return _finish(args, sensing.format_report(result), result, default=str)
