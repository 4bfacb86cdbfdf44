"""Command-line interface: ``align-ctrl <command> ...``, one module per command with
``add_parser(subparsers)`` and a ``run(args) -> int`` handler. Commands that need the simulated
world live in ``sim/commands``, found by name (:mod:`align_ctrl.registry`); exit codes:
:mod:`align_ctrl.cli.common`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from align_ctrl import __version__, registry
from align_ctrl.cli import analyze, calibrate, commission, config_cmd, doctor, figure, run
from align_ctrl.cli.common import (
    EXIT_CODES_HELP,
    EXIT_DEVICE,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
)
from align_ctrl.config import ConfigError
from align_ctrl.errors import DriverError

COMMANDS = (run, config_cmd, figure, analyze, calibrate, commission, doctor)
# Plugged-in commands listed first in this order (the main job first); others after, by name.
_FIRST = ("sim", "run", "config", "study", "tune", "bench")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="align-ctrl",
        description=(
            "Self-aligning valve turning: misalignment from reaction torques "
            "(quasi-static two-spring model, estimator, QP admittance control)."
        ),
        epilog=EXIT_CODES_HELP,
    )
    parser.add_argument("--version", action="version", version=f"align-ctrl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # The command a built-in module adds (``config_cmd`` adds ``config``).
    names = (m.__name__.rpartition(".")[2].removesuffix("_cmd").replace("_", "-") for m in COMMANDS)
    modules = dict(zip(names, COMMANDS, strict=True))
    modules |= {name: _plugin(name) for name in registry.names("command") if name not in modules}
    order = sorted(modules, key=lambda n: (_FIRST.index(n) if n in _FIRST else len(_FIRST), n))
    for name in order:
        modules[name].add_parser(sub)
    return parser


def _plugin(name: str):
    """A plugged-in command module, or one that says why it cannot be imported."""
    try:
        return registry.load("command", name)
    except Exception as error:  # a broken plugin must not take the whole CLI down
        return _Broken(name, f"{type(error).__name__}: {error}")


class _Broken:
    def __init__(self, name: str, reason: str) -> None:
        self.name, self.reason = name, reason

    def add_parser(self, sub) -> None:
        p = sub.add_parser(self.name, help=f"(unavailable: {self.reason})", add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)
        p.set_defaults(handler=self._fail)

    def _fail(self, _args) -> int:
        raise UsageError(
            f"the command {self.name!r} cannot be loaded ({self.reason}). Fix: reinstall"
            " align-ctrl (python3 -m pip install -e .) or the package that provides it."
        )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return args.handler(args)
    except (UsageError, ConfigError) as error:
        print(f"align-ctrl {args.command}: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except DriverError as error:  # a device that cannot be reached or set up (before moving)
        print(f"align-ctrl {args.command}: device error: {error}", file=sys.stderr)
        return EXIT_DEVICE
    except BrokenPipeError:  # e.g. `align-ctrl … | head`: the reader left, nothing is wrong
        sys.stderr.close()
        return EXIT_OK
    except KeyboardInterrupt:  # Ctrl-C outside a command's own handling: one line, no trace
        kept = "interrupted (Ctrl-C); what was written before is kept"
        print(f"align-ctrl {args.command}: {kept}", file=sys.stderr)
        return EXIT_INTERRUPTED
