"""Helpers shared by the command modules: exit codes, user-input errors and output paths."""

from __future__ import annotations

from pathlib import Path

# Exit codes of `align-ctrl` (README.md, "Exit codes"; every command keeps to them).
EXIT_OK = 0  # done: the command did what was asked (sim/run: every turn completed)
EXIT_FAILED = 1  # failed: study points failed, or an unexpected error (with its traceback)
EXIT_USAGE = 2  # bad command line or configuration; the message names the argument or key
EXIT_STOPPED = 3  # sim, run: the safety supervisor stopped a run before its turn completed
EXIT_DEVICE = 4  # run: a device could not be reached or set up (before anything moved)
EXIT_INTERRUPTED = 130  # study: Ctrl-C (the finished rows are kept; rerun to resume)

EXIT_CODES_HELP = (
    "exit status: 0 done (sim, run: every turn completed); 1 failed (study points failed, or"
    " an unexpected error); 2 bad arguments or configuration; 3 the safety supervisor stopped"
    " a run before its turn completed (sim, run; with --controller all: any run); 4 device"
    " error (run); 130 interrupted (study)."
)


class UsageError(Exception):
    """Bad command-line input; the message says which argument and how to fix it."""


def output_path(value: str, flag: str, suffixes: set[str]) -> Path:
    """Validate an output file name (suffix, not a directory) and create its parent folder."""
    path = Path(value)
    if path.suffix.lower() not in suffixes:
        wanted = ", ".join(sorted(suffixes))
        raise UsageError(f"{flag} {value!r}: the file name must end in one of {wanted}")
    if path.exists() and path.is_dir():
        raise UsageError(f"{flag} {value!r} is a directory; give a file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def add_config_arguments(parser, what: str = "the configuration") -> None:
    """``--config FILE`` and ``--set KEY=VALUE`` (repeatable): every command reads the one
    configuration the same way (embedded defaults ← file ← ``--set`` / the command's flags)."""
    parser.add_argument("--config", help=f"TOML file with {what} (default: the embedded one)")
    add_set_argument(parser)


def add_set_argument(
    parser,
    help_text: str = "override one key, e.g. --set world.contact.k=3000 (repeatable; TOML values)",
) -> None:
    """``--set KEY=VALUE`` (repeatable), read by :func:`set_overrides`."""
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides", help=help_text
    )


def set_overrides(args) -> dict:
    """The ``--set`` overrides of ``args`` as {dotted key: value}."""
    from align_ctrl.config import parse_override

    return dict(parse_override(text) for text in getattr(args, "overrides", []) or [])


class Effective:
    """The configuration a command runs, with the keys its flags changed (to say so)."""

    def __init__(self, config, flags: dict[str, tuple[str, object]]) -> None:
        self.config = config
        self.flags = flags  # dotted key -> (flag, value)

    def describe_flags(self) -> list[str]:
        return [f"{flag} sets {key} = {value!r}" for key, (flag, value) in self.flags.items()]


def load_effective(args, flag_overrides=None) -> Effective:
    """Load ``--config`` with ``--set`` and the command's own flags on top.

    ``flag_overrides(base_config) -> {dotted key: (flag, value)}`` turns the flags that were
    given (and only those: their argparse default is None) into keys; it sees the
    configuration without them, so a flag can be relative to it (``--k-factor``)."""
    from align_ctrl.config import load_config

    sets = set_overrides(args)
    base = load_config(args.config, sets)
    flags = flag_overrides(base) if flag_overrides is not None else {}
    if not flags:
        return Effective(base, {})
    values = {**sets, **{key: value for key, (_, value) in flags.items()}}
    return Effective(load_config(args.config, values), flags)
