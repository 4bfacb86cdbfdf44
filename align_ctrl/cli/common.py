"""Helpers shared by the command modules: user-input errors and output paths."""

from __future__ import annotations

from pathlib import Path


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
