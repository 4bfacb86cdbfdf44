"""The analysis's error and how its messages name a sample."""

from __future__ import annotations


class AnalysisError(ValueError):
    """The record cannot be analysed as one valve turn; the message says why and where."""


def where_sample(k: int, t: float | None = None, line: int | None = None) -> str:
    """``data row k+1 (sample k, t = …, file line …)``: a sample as error messages name it."""
    when = "" if t is None else f", t = {t:.6g} s"
    when += "" if line is None else f", file line {line}"
    return f"data row {k + 1} (sample {k}{when})"
