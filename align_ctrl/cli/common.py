"""Helpers shared by the command modules: exit codes, user-input errors and output paths."""

from __future__ import annotations

import contextlib
import math
import os
import secrets
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from align_ctrl.config import load_config, parse_override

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


def add_force_argument(parser, what: str = "the output file(s)") -> None:
    """``--force``: the one way to let a command replace an output that already exists."""
    help_text = f"overwrite {what} if they exist (default: refuse)"
    parser.add_argument("--force", action="store_true", help=help_text)


def _same_file(a: Path, b: Path) -> bool:
    with contextlib.suppress(OSError):
        return a.exists() and b.exists() and os.path.samefile(a, b)
    return False


def _probe_folder(folder: Path, flag: str, value: str) -> None:
    """Create ``folder`` and make a file in it now, before any work: a UsageError otherwise."""
    parent = next((p for p in (folder, *folder.parents) if p.exists() or p.is_symlink()), None)
    if parent is not None and not parent.is_dir():
        raise UsageError(
            f"{flag} {value!r}: {str(parent)!r} is a file, not a folder; give a path in a folder"
        )
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".align-ctrl-", suffix=".probe", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise UsageError(
            f"{flag} {value!r}: cannot write in {str(folder)!r} ({reason}); give a path in a"
            " folder you can write to"
        ) from None


def output_path(value: str, flag: str, suffixes: set[str], *, force=None, inputs=()) -> Path:
    """Check an output file name before any work starts (suffix, not a directory, a writable
    folder, never one of ``inputs``: ``(flag, path)`` pairs); returns it as a Path.
    ``force``: the command's ``--force``; False refuses an existing output (a symlink too: it
    is never written through), None does not check. Write it with :func:`atomic_path`."""
    if not value or not str(value).strip():
        raise UsageError(f"{flag}: the file name is empty; give a file name")
    path = Path(value)
    if path.suffix.lower() not in suffixes:
        wanted = ", ".join(sorted(suffixes))
        raise UsageError(f"{flag} {value!r}: the file name must end in one of {wanted}")
    for input_flag, input_path in inputs:
        if input_path is not None and _same_file(path, Path(input_path)):
            raise UsageError(
                f"{flag} {value!r} is the same file as {input_flag} {str(input_path)!r}: an"
                " output never replaces an input; give another file name"
            )
    if path.is_dir() and not path.is_symlink():
        raise UsageError(f"{flag} {value!r} is a directory; give a file name")
    if path.exists() or path.is_symlink():
        if path.is_symlink() and force is not None:
            if not force:
                raise UsageError(
                    f"{flag} {value!r} exists (a symbolic link); it is never written through."
                    " Give another file name, or add --force to replace the link itself"
                )
        elif not path.is_file():
            raise UsageError(f"{flag} {value!r} exists and is not a regular file; give a file name")
        elif force is False:
            raise UsageError(
                f"{flag} {value!r} exists; add --force to overwrite it, or give another file name"
            )
    _probe_folder(path.parent, flag, value)
    return path


def output_folder(value: str, flag: str) -> Path:
    """Check (and create) an output folder before any work starts."""
    if not value or not str(value).strip():
        raise UsageError(f"{flag}: the folder name is empty; give a folder")
    path = Path(value)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {value!r} is a file; give a folder")
    _probe_folder(path, flag, value)
    return path


# A new, empty file: never an existing file or link.
_NEW_FILE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)


def _reserve(folder: Path, stem: str, suffix: str) -> Path:
    """A new, empty temporary file in ``folder``."""
    for _ in range(100):
        candidate = folder / f".{stem}.{secrets.token_hex(4)}.tmp{suffix}"
        with contextlib.suppress(FileExistsError):
            os.close(os.open(candidate, _NEW_FILE | getattr(os, "O_CLOEXEC", 0), 0o666))
            return candidate
    raise FileExistsError(f"cannot make a temporary file in {folder}")


class _Appeared(UsageError):
    """The output appeared while the command ran; the new one was kept under another name."""


def _commit(tmp: Path, path: Path, force: bool) -> None:
    """Move ``tmp`` onto ``path`` atomically; without ``force`` never over a file that appeared
    meanwhile (a hard link fails on an existing name)."""
    with contextlib.suppress(OSError), open(tmp, "rb+") as handle:
        os.fsync(handle.fileno())
    if force:
        os.replace(tmp, path)
    else:
        appeared = _Appeared(
            f"{str(path)!r} appeared while this command ran; the new output is kept in"
            f" {str(tmp)!r}. Rename it, or rerun with --force"
        )
        try:
            os.link(tmp, path, follow_symlinks=False)
        except FileExistsError:
            raise appeared from None
        except OSError:  # no hard links on this filesystem: the plain rename
            if path.exists() or path.is_symlink():
                raise appeared from None
            os.replace(tmp, path)
        else:
            os.unlink(tmp)
    with contextlib.suppress(OSError):  # not every filesystem lets a folder be fsynced
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path, *, force: bool = True, in_place_if_new: bool = False) -> Iterator[Path]:
    """A temporary path (same folder and suffix) that becomes ``path`` in one step on success:
    an existing output stays whole until then, and a failure leaves it untouched.
    ``force=False`` never replaces a file that appeared meanwhile. ``in_place_if_new``: a new
    ``path`` is written in place (a run log flushed as it goes survives a kill) and kept."""
    path = Path(path)
    if in_place_if_new and not (path.exists() or path.is_symlink()):
        try:
            os.close(os.open(path, _NEW_FILE, 0o666))
        except FileExistsError:
            pass  # appeared meanwhile: the temporary file below
        else:
            yield path
            return
    tmp = _reserve(path.parent, path.stem, path.suffix)
    try:
        yield tmp
        _commit(tmp, path, force)
    except _Appeared:
        raise  # the new output is kept in tmp (the message says where)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_atomic(path: str | os.PathLike, data: bytes | str, *, force: bool = True) -> None:
    """Write ``data`` (str: UTF-8) to ``path`` through :func:`atomic_path` (which syncs it)."""
    body = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path, force=force) as tmp, open(tmp, "wb") as handle:
        handle.write(body)


def finite(value: float, flag: str, *, bounds=None, what: str = "a number") -> float:
    """``value`` of ``flag`` if finite (and in ``bounds`` = (low, high)), else a UsageError."""
    ok = isinstance(value, int | float) and math.isfinite(value)
    if not (ok and (bounds is None or bounds[0] <= value <= bounds[1])):
        span = "" if bounds is None else f" in [{bounds[0]:g}, {bounds[1]:g}]"
        raise UsageError(f"{flag} {value!r}: give {what}, finite{span}")
    return value


# Noise seeds: numpy's generators take 0 <= seed; 2**63 bounds what a TOML integer can carry.
MAX_SEED = 2**63 - 1


def check_seed(value: int | None, flag: str = "--seed") -> int | None:
    """A noise seed given on the command line: an integer in [0, 2**63)."""
    if value is not None and not 0 <= value <= MAX_SEED:
        raise UsageError(f"{flag} {value}: a seed is an integer from 0 to {MAX_SEED}")
    return value


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


# More worker processes than this many per usable CPU only thrash (each holds numpy, pinocchio
# and OSQP): a limit of the command line, not a parameter of the controller.
WORKERS_PER_CPU = 4


def check_workers(value: int | None, flag: str = "--workers") -> int | None:
    """``--workers``: 0 (this process) up to :data:`WORKERS_PER_CPU` × the usable CPUs."""
    if value is None:
        return None
    cap = WORKERS_PER_CPU * usable_cpus()
    if value < 0:
        raise UsageError(f"{flag} {value}: give 0 (this process) or more")
    if value > cap:
        raise UsageError(
            f"{flag} {value}: this machine has {usable_cpus()} usable CPU(s); give at most"
            f" {cap} ({WORKERS_PER_CPU} per CPU), or leave {flag} out for one per CPU"
        )
    return value


def add_config_arguments(parser, what: str = "the configuration") -> None:
    """``--config FILE`` and ``--set KEY=VALUE`` (repeatable): every command reads the one
    configuration the same way (embedded defaults ← file ← ``--set`` / the command's flags)."""
    parser.add_argument("--config", help=f"TOML file with {what} (default: the embedded one)")
    add_set_argument(parser)


SET_HELP = "override one key, e.g. --set world.contact.k=3000 (repeatable; TOML values)"


def add_set_argument(parser, help_text: str = SET_HELP) -> None:
    """``--set KEY=VALUE`` (repeatable), read by :func:`set_overrides`."""
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides", help=help_text
    )


def set_overrides(args) -> dict:
    """The ``--set`` overrides of ``args`` as {dotted key: value}."""
    return dict(parse_override(text) for text in getattr(args, "overrides", []) or [])


@dataclass
class Effective:
    """The configuration a command runs, with the keys its flags changed (to say so)."""

    config: Any
    flags: dict[str, tuple[str, object]]  # dotted key -> (flag, value)

    def describe_flags(self) -> list[str]:
        return [f"{flag} sets {key} = {value!r}" for key, (flag, value) in self.flags.items()]


def load_effective(args, flag_overrides=None) -> Effective:
    """Load ``--config`` with ``--set`` and the command's own flags on top.
    ``flag_overrides(base_config) -> {dotted key: (flag, value)}`` turns the flags that were
    given (and only those: their argparse default is None) into keys; it sees the
    configuration without them, so a flag can be relative to it (``--k-factor``)."""
    sets = set_overrides(args)
    base = load_config(args.config, sets)
    flags = flag_overrides(base) if flag_overrides is not None else {}
    if not flags:
        return Effective(base, {})
    values = {**sets, **{key: value for key, (_, value) in flags.items()}}
    return Effective(load_config(args.config, values), flags)
