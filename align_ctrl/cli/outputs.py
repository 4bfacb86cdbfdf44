"""What the calibration commands share: an output nothing recorded is lost to, the inputs it
may not replace, and Ctrl-C as a one-line message."""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

from align_ctrl.cli.common import EXIT_INTERRUPTED, UsageError


class Output:
    """An output file, checked (suffix, not a directory, not an input, not existing unless
    ``force``) and its temporary file made at once, before any work; :meth:`commit` writes
    and renames, :meth:`discard` removes the temporary file."""

    def __init__(
        self,
        value: str,
        flag: str,
        suffixes: set[str],
        force: bool,
        inputs: dict[str, str | os.PathLike | None],
    ) -> None:
        path = Path(value)
        self.flag, self.value, self.path = flag, value, path
        if path.suffix.lower() not in suffixes:
            wanted = ", ".join(sorted(suffixes))
            raise UsageError(f"{flag} {value!r}: the file name must end in one of {wanted}")
        if path.is_dir() and not path.is_symlink():
            raise UsageError(f"{flag} {value!r} is a directory; give a file name")
        for name, source in inputs.items():
            if source is not None and _same_file(path, Path(source)):
                raise UsageError(
                    f"{flag} {value!r} is the input {name} {str(source)!r}; writing it would"
                    f" replace the input. Fix: give {flag} another file name"
                )
        if os.path.lexists(path) and not force:
            raise UsageError(
                f"{flag} {value!r} already exists and is kept. Fix: give another file name, or"
                " add --force to replace it"
            )
        self._tmp: str | None = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, self._tmp = tempfile.mkstemp(
                prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or "."
            )
            os.close(fd)
        except OSError as error:
            raise UsageError(
                f"{flag} {value!r}: cannot write in {str(path.parent)!r}"
                f" ({error.strerror or error}). Fix: give a file in a writable folder"
            ) from None

    def commit(self, text: str) -> None:
        """Write ``text`` to the temporary file and rename it over the output."""
        if self._tmp is None:
            raise RuntimeError("output already committed or discarded")
        try:
            with open(self._tmp, "w", encoding="utf-8") as handle:
                handle.write(text)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(self._tmp, self.path)  # replaces a symlink itself, not its target
        except OSError as error:
            self.discard()
            raise UsageError(
                f"{self.flag} {self.value!r}: cannot write ({error.strerror or error});"
                " nothing was written. Fix: give a file in a writable folder"
            ) from None
        self._tmp = None

    def discard(self) -> None:
        if self._tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(self._tmp)
            self._tmp = None


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
        return a.resolve() == b.resolve()
    except (OSError, RuntimeError):
        return False


@contextlib.contextmanager
def interruptible(command: str) -> Iterator[dict[str, int]]:
    """Turn Ctrl-C into a one-line message and exit 130 (``state["code"]``)."""
    state = {"code": 0}
    try:
        yield state
    except KeyboardInterrupt:
        print(f"align-ctrl {command}: interrupted (Ctrl-C); nothing written", file=sys.stderr)
        state["code"] = EXIT_INTERRUPTED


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
