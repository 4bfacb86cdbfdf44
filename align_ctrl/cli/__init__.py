"""Command-line interface: ``align-ctrl <command> ...``.

This package is the wiring layer: the only part of ``align_ctrl`` allowed to import the
hardware drivers (``hw``) and the simulated plant (``sim``). Each command lives in its own
module with ``add_parser(subparsers)`` and a ``run(args) -> int`` handler. Errors in user
input end with a one-line message naming the bad argument and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from align_ctrl import __version__
from align_ctrl.cli import (
    analyze,
    bench,
    calibrate,
    config_cmd,
    figure,
    run,
    sim,
    study,
    synth_poses,
    synth_run,
    tune,
)
from align_ctrl.cli.common import UsageError

COMMANDS = (
    sim,
    run,
    config_cmd,
    figure,
    analyze,
    calibrate,
    bench,
    synth_run,
    synth_poses,
    study,
    tune,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="align-ctrl",
        description=(
            "Self-aligning valve turning: misalignment from reaction torques "
            "(quasi-static two-spring model, estimator, QP admittance control)."
        ),
    )
    parser.add_argument("--version", action="version", version=f"align-ctrl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    from align_ctrl.config import ConfigError
    from hw.interfaces import DriverError

    try:
        return args.handler(args)
    except (UsageError, ConfigError) as error:
        print(f"align-ctrl {args.command}: error: {error}", file=sys.stderr)
        return 2
    except DriverError as error:  # a device that cannot be reached or set up (before moving)
        print(f"align-ctrl {args.command}: device error: {error}", file=sys.stderr)
        return 4
    except BrokenPipeError:  # e.g. `align-ctrl … | head`: the reader left, nothing is wrong
        sys.stderr.close()
        return 0
