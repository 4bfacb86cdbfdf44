"""The harness of the hostile-input tests (``tests/test_hostile_*.py``, issue 14).

Every case runs ``align-ctrl`` as a user would, in a fresh process (a traceback is what Python
prints when nothing caught an exception, so only a real process shows one), in its own folder,
with a time limit (a hang is a failure, not a stuck suite). Then it checks the four promises of
a clean error:

* the documented exit code (``align_ctrl.cli.common.EXIT_*``, README "Exit codes");
* no ``Traceback`` on stdout or stderr;
* a message that names the field, flag or file at fault (every string of ``names``, case
  insensitive, somewhere in stderr);
* nothing that existed before the command changed (:func:`snapshot` before, compare after).
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Result", "assert_clean_error", "run_cli", "snapshot"]

_TIMEOUT_S = 120.0  # a command that has not answered by then hangs (the machine is slow)


@dataclass(frozen=True)
class Result:
    argv: tuple[str, ...]
    returncode: int
    stdout: str
    stderr: str

    def __str__(self) -> str:
        return (
            f"align-ctrl {' '.join(self.argv)} -> exit {self.returncode}\n"
            f"--- stdout ---\n{self.stdout[-3000:]}\n--- stderr ---\n{self.stderr[-3000:]}"
        )


def run_cli(
    *argv: str | os.PathLike,
    cwd: str | os.PathLike,
    stdin: bytes | None = None,
    timeout: float = _TIMEOUT_S,
    env: dict[str, str] | None = None,
) -> Result:
    """``align-ctrl *argv`` in ``cwd``; stdin from ``stdin`` (else empty)."""
    args = tuple(str(a) for a in argv)
    environment = {**os.environ, "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1", **(env or {})}
    done = subprocess.run(
        [sys.executable, "-m", "align_ctrl.cli", *args],
        cwd=cwd,
        input=stdin if stdin is not None else b"",
        capture_output=True,
        timeout=timeout,
        env=environment,
        check=False,
    )
    return Result(
        args,
        done.returncode,
        done.stdout.decode("utf-8", "replace"),
        done.stderr.decode("utf-8", "replace"),
    )


def snapshot(*roots: str | os.PathLike) -> dict[str, bytes | str]:
    """Every file under ``roots`` (files or folders) with its bytes (a symlink: its target),
    to compare before and after a command."""
    state: dict[str, bytes | str] = {}
    for root in map(Path, roots):
        paths = [root] if not root.is_dir() or root.is_symlink() else sorted(root.rglob("*"))
        for path in paths:
            if path.is_symlink():
                state[str(path)] = "symlink -> " + os.readlink(path)
            elif path.is_file():
                state[str(path)] = path.read_bytes()
    return state


def assert_clean_error(
    result: Result,
    *,
    code: int,
    names: str | tuple[str, ...] | list[str] = (),
    unchanged: dict[str, bytes | str] | None = None,
) -> None:
    """The four promises of a clean error (module docstring)."""
    assert result.returncode == code, f"expected exit {code}\n{result}"
    for stream in (result.stdout, result.stderr):
        assert "Traceback" not in stream, f"a traceback\n{result}"
    for name in [names] if isinstance(names, str) else names:
        assert name.lower() in result.stderr.lower(), f"stderr does not name {name!r}\n{result}"
    if unchanged is not None:
        now = snapshot(*{Path(p) for p in unchanged})
        changed = sorted(p for p in unchanged if now.get(p) != unchanged[p])
        assert not changed, f"pre-existing files changed: {changed}\n{result}"
