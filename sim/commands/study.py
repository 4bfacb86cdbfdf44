"""``align-ctrl study``: a controller gain study (gains × scenarios), then its report.

``study --config study.toml`` computes every point not yet in the output folder (resumable)
and writes the report; ``study report DIR`` redraws it. ``--config`` is the study file; the
points are overlays on its base configuration (``[study] config``, ``--set`` on top).
"""

from __future__ import annotations

import argparse
import functools
import re
import sys
from pathlib import Path

from align_ctrl.cli.common import (
    EXIT_INTERRUPTED,
    UsageError,
    add_set_argument,
    check_workers,
    output_folder,
    set_overrides,
)

_ADDRESS = re.compile(r"(tcp|tls)://[^\s/]+:\d+")


def add_scheduler_arguments(parser) -> None:
    """``--scheduler`` and the TLS files of a ``tls://`` scheduler (study and tune)."""
    parser.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run on a Dask cluster at this scheduler (needs pip install"
        ' "align-ctrl[study]"). Dask runs pickled code: tcp:// only on a trusted network;'
        " otherwise tls://HOST:PORT with --tls-ca-file, --tls-cert and --tls-key",
    )
    for flag, what in (
        ("--tls-ca-file", "the CA certificate"),
        ("--tls-cert", "this client's certificate"),
        ("--tls-key", "this client's private key"),
    ):
        parser.add_argument(flag, metavar="FILE", help=f"tls:// scheduler: {what} (PEM)")


def scheduler_arguments(args: argparse.Namespace) -> tuple[str | None, object]:
    """(--scheduler, its distributed Security or None), checked: tcp:// or tls://, the TLS
    files with tls:// only and all three of them, each readable; --workers excluded."""
    from sim.study.output import StudyInputError
    from sim.study.runner import dask_security

    tls = ("tls_ca_file", "tls_cert", "tls_key")
    tls_given = ["--" + n.replace("_", "-") for n in tls if getattr(args, n) is not None]
    if args.scheduler is None:
        if tls_given:
            raise UsageError(
                f"{tls_given[0]}: the TLS files are for a tls:// scheduler; add --scheduler"
                " tls://HOST:PORT, or leave them out"
            )
        return None, None
    if args.workers is not None:
        raise UsageError(
            "--workers and --scheduler exclude each other: the Dask cluster brings its own"
            " workers; leave out --workers"
        )
    if not _ADDRESS.fullmatch(args.scheduler):
        raise UsageError(
            f"--scheduler {args.scheduler!r}: give the scheduler's address as tcp://HOST:PORT"
            " (trusted network) or tls://HOST:PORT"
        )
    if not args.scheduler.startswith("tls://"):
        if tls_given:
            raise UsageError(
                f"{tls_given[0]} is for a tls:// scheduler; --scheduler {args.scheduler!r} is"
                " plain TCP: write tls://HOST:PORT, or leave out the --tls-* flags"
            )
        return args.scheduler, None
    try:
        security = dask_security(args.tls_ca_file, args.tls_cert, args.tls_key)
    except StudyInputError as error:
        raise UsageError(f"--scheduler {args.scheduler}: {error}") from None
    return args.scheduler, security


def add_base_set_argument(parser) -> None:
    """``--set KEY=VALUE`` on the base configuration of a study file."""
    add_set_argument(
        parser,
        "override one key of the base configuration the points are overlays on, e.g."
        " --set controller.posture_gain_per_s=0.3 (repeatable; TOML values; study parameters"
        " the study lists still take the study's values)",
    )


def study_inputs(args: argparse.Namespace, suffix: str = "") -> tuple:
    """(spec, base, output folder, the executor's keyword arguments) of study and tune,
    checked; the folder defaults to studies/<study name><suffix>."""
    from sim.study.spec import base_config, load_spec

    check_workers(args.workers)
    scheduler, security = scheduler_arguments(args)
    spec = load_spec(args.config)  # ConfigError: exit 2 with the field and the fix
    base = base_config(spec, args.config, set_overrides(args))
    default = str(Path("studies") / f"{spec.study.name}{suffix}")
    flag = "--out" if args.out is not None else f"--out (default {default!r})"
    out = output_folder(default if args.out is None else args.out, flag)
    return spec, base, out, {"workers": args.workers, "scheduler": scheduler, "security": security}


def add_parser(sub) -> None:
    p = sub.add_parser(
        "study",
        help="controller gain study: many closed-loop episodes over gains × scenarios",
        description=(
            "Run a gain study from a TOML file ([study], [grid], [random], [scenarios]; "
            "config/study.toml is the default 1,000-point study), streaming rows to "
            "OUT/results.csv as chunks finish, then write the report (summary.md, best gains, "
            "Pareto front, heatmaps, gain effects) next to it. Rerunning the same command "
            "resumes: points already in results.csv are skipped. `align-ctrl study report DIR` "
            "redraws the report. Exit codes: 0 done, 1 a point or the run failed (finished rows "
            "are kept), 2 bad input."
        ),
    )
    p.add_argument("--config", help="study TOML file (e.g. config/study.toml)")
    add_base_set_argument(p)
    p.add_argument("--out", help="output folder (default: studies/<study name>)")
    p.add_argument(
        "--workers",
        type=int,
        help="local worker processes (default: the CPU count; 0: run in this process; at most"
        " 4 per usable CPU)",
    )
    add_scheduler_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    actions = p.add_subparsers(dest="study_action", metavar="ACTION")
    report = actions.add_parser(
        "report",
        help="redraw the report of a results folder",
        description="Write summary.md and the figures from RESULTS_DIR/results.csv.",
    )
    report.add_argument("results_dir", metavar="RESULTS_DIR", help="folder with results.csv")
    p.set_defaults(handler=run, study_action=None)


def _report(results_dir: str) -> int:
    from sim.study.output import StudyInputError
    from sim.study.report import write_report

    folder = Path(results_dir)
    csv_path = folder / "results.csv"
    if folder.is_file() and folder.suffix == ".csv":  # the results.csv itself is fine too
        folder, csv_path = folder.parent, folder
    if not csv_path.exists():
        raise UsageError(
            f"RESULTS_DIR {results_dir!r} has no results.csv; give the --out folder of a study"
        )
    try:
        written = write_report(csv_path, folder)
    except StudyInputError as error:
        raise UsageError(str(error)) from None
    except OSError as error:
        raise UsageError(
            f"RESULTS_DIR {results_dir!r}: the report cannot be written"
            f" ({error.strerror or error}: {error.filename}); give a folder you can write to"
        ) from None
    print(f"wrote {len(written)} report file(s) in {folder}: {', '.join(p.name for p in written)}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.study_action == "report":
        return _report(args.results_dir)
    from sim.study.output import StudyError, StudyInputError, base_changes, listed
    from sim.study.runner import run_study

    if not args.config:
        raise UsageError(
            "--config is required: a study TOML file (config/study.toml is the default"
            " 1,000-point study); or redraw a report with `align-ctrl study report DIR`"
        )
    spec, base, out, executor = study_inputs(args)

    echo = functools.partial(print, file=sys.stderr, flush=True)
    source = spec.study.config or "the embedded defaults"
    source += f" with {len(args.overrides)} --set" if args.overrides else ""
    changed = sorted(base_changes(base))
    differs = f"; differs from the embedded defaults in {listed(changed, 8)}" if changed else ""
    echo(f"base configuration: {source}{differs}")
    try:
        result = run_study(
            spec, out, progress=not args.no_progress, base=base, echo=echo, **executor
        )
    except StudyInputError as error:
        raise UsageError(str(error)) from None
    except StudyError as error:
        print(f"align-ctrl study: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            f"\nalign-ctrl study: interrupted; the finished rows are in {out / 'results.csv'}."
            " Rerun the same command to resume.",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    print(
        f"study {spec.study.name}: {result.total} points in {result.results_csv}"
        f" ({result.computed} computed, {result.skipped} already there, {result.failed} failed)"
        f" in {result.wall_s:.1f} s on {result.executor}"
    )
    for failure in result.failures[:3]:
        print(f"  failed: {failure}", file=sys.stderr)
    if result.failed:
        print(
            f"  {result.failed} point(s) failed (error column of results.csv); rerun the same"
            " command to retry them after fixing the cause",
            file=sys.stderr,
        )
    _report(str(out))
    return 1 if result.failed else 0
