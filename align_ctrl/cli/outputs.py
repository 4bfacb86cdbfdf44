"""What the calibration commands share: an output nothing recorded is lost to, the inputs it
may not replace, and Ctrl-C as a one-line message."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path

from align_ctrl.cli.common import EXIT_INTERRUPTED, UsageError, output_path, write_atomic


class Output:
    """An output file checked before any work (:func:`~align_ctrl.cli.common.output_path`;
    ``inputs``: {flag: path} it may not replace), written in one step by :meth:`commit` once
    everything passed."""

    def __init__(self, value: str, flag: str, suffixes: set[str], force: bool, inputs) -> None:
        self.flag, self.value, self.force = flag, value, force
        self.path = output_path(value, flag, suffixes, force=force, inputs=inputs.items())

    def commit(self, text: str) -> None:
        try:
            write_atomic(self.path, text, force=self.force)
        except OSError as error:
            raise UsageError(
                f"{self.flag} {self.value!r}: cannot write ({error.strerror or error});"
                " nothing was written. Fix: give a file in a writable folder"
            ) from None


def interruptible(command: str, body: Callable[[argparse.Namespace], int]):
    """``body`` as a handler that turns Ctrl-C into a one-line message and exit 130."""

    def handler(args: argparse.Namespace) -> int:
        try:
            return body(args)
        except KeyboardInterrupt:
            print(f"align-ctrl {command}: interrupted (Ctrl-C); nothing written", file=sys.stderr)
            return EXIT_INTERRUPTED

    return handler


def add_data_arguments(parser: argparse.ArgumentParser, data_help: str) -> None:
    """``--data`` (the recording), ``--out`` (the calibration TOML) and ``--force``."""
    parser.add_argument("--data", required=True, help=data_help)
    parser.add_argument("--out", required=True, help="calibration TOML to write (never an input)")
    parser.add_argument("--force", action="store_true", help="replace --out if it exists")


def calibration_output(args: argparse.Namespace) -> Output:
    """``--out`` (.toml), checked before any work: never ``--data``, ``--config`` or the
    calibration file ``--config`` names."""
    inputs = {"--data": args.data, **config_inputs(args.config)}
    return Output(args.out, "--out", {".toml"}, args.force, inputs)


def config_inputs(config_file: str | None) -> dict[str, str | os.PathLike | None]:
    """``--config`` and the calibration file it names: inputs ``--out`` may not replace."""
    from align_ctrl.config import read_toml

    inputs: dict[str, str | os.PathLike | None] = {"--config": config_file}
    if config_file is not None:
        robot = read_toml(Path(config_file)).get("robot")
        named = robot.get("calibration_file") if isinstance(robot, dict) else None
        if isinstance(named, str):
            inputs["robot.calibration_file of --config"] = Path(config_file).parent / named
    return inputs
