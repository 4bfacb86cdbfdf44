"""Drivers, worlds and commands by name: one registry, filled from entry points.

python-can's idiom: a package that provides an arm or sensor driver, a simulated world or a
command declares it under an entry-point group in its ``pyproject.toml``; this module finds it
by name and imports it only when asked. So ``align_ctrl`` reaches ``hw`` and ``sim`` without
importing them (the dependency arrows run one way: ``align_ctrl`` ← ``hw`` ← ``sim``), and a
third-party driver plugs in without a change here.

=================  ======================================================  =====================
kind               entry-point group                                       the object
=================  ======================================================  =====================
``arm``            ``align_ctrl.arms``                                     an Arm driver class
``sensor``         ``align_ctrl.sensors``                                  a WrenchSensor class
``world``          ``align_ctrl.worlds``                                   ``World(config)``
``command``        ``align_ctrl.commands``                                 a module with
                                                                           ``add_parser(sub)``
=================  ======================================================  =====================
"""

from __future__ import annotations

import difflib
from functools import cache
from importlib.metadata import EntryPoint, entry_points
from typing import Any

__all__ = ["GROUPS", "RegistryError", "load", "names"]

GROUPS = {
    "arm": "align_ctrl.arms",
    "sensor": "align_ctrl.sensors",
    "world": "align_ctrl.worlds",
    "command": "align_ctrl.commands",
}


class RegistryError(LookupError):
    """No entry of that kind has that name; the message lists the known ones and the fix."""


@cache
def _entries(kind: str) -> dict[str, EntryPoint]:
    if kind not in GROUPS:
        raise ValueError(f"unknown registry kind {kind!r}; one of {', '.join(GROUPS)}")
    return {ep.name: ep for ep in entry_points(group=GROUPS[kind])}


def names(kind: str) -> tuple[str, ...]:
    """The names registered for ``kind`` (sorted; nothing is imported)."""
    return tuple(sorted(_entries(kind)))


@cache
def load(kind: str, name: str) -> Any:
    """The object registered as ``name`` for ``kind`` (imported on first use)."""
    entries = _entries(kind)
    if name not in entries:
        known = ", ".join(sorted(entries)) or "none registered"
        close = difflib.get_close_matches(name, list(entries), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise RegistryError(
            f"unknown {kind} {name!r}; known: {known}.{hint} A new one is declared under the"
            f" entry-point group {GROUPS[kind]!r} of its package (then reinstall it)."
        )
    return entries[name].load()
