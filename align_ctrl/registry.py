"""Drivers, worlds and commands by name: one registry, filled from entry points.

As in python-can, a package declares an arm or sensor driver (``align_ctrl.arms``,
``align_ctrl.sensors``: its class), a simulated world (``align_ctrl.worlds``: ``World(config)``)
or a command (``align_ctrl.commands``: a module with ``add_parser(sub)``) under an entry-point
group, imported only when asked by name (so ``align_ctrl`` reaches ``hw`` and ``sim`` without
importing them). A driver class has ``Options`` (its ``[hardware]`` options) and ``simulated``.
"""

from __future__ import annotations

import difflib
from functools import cache
from importlib.metadata import EntryPoint, entry_points
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pydantic is imported when asked (the CLI starts without it)
    from pydantic import BaseModel


GROUPS = {kind: f"align_ctrl.{kind}s" for kind in ("arm", "sensor", "world", "command")}
# What the messages call an entry of each kind.
_NOUNS = {"arm": "arm driver", "sensor": "sensor driver", "world": "world", "command": "command"}


class RegistryError(LookupError, ValueError):
    """No entry of that kind has that name; the message lists the known ones and the fix (a
    ValueError too: pydantic reports it as the field's error)."""


@cache
def _entries(kind: str) -> dict[str, EntryPoint]:
    if kind not in GROUPS:
        raise ValueError(f"unknown registry kind {kind!r}; one of {', '.join(GROUPS)}")
    return {ep.name: ep for ep in entry_points(group=GROUPS[kind])}


def names(kind: str) -> tuple[str, ...]:
    """The names registered for ``kind`` (sorted; nothing is imported)."""
    return tuple(sorted(_entries(kind)))


def check(kind: str, name: str) -> str:
    """``name`` if it is registered for ``kind`` (nothing imported), else a RegistryError."""
    entries = _entries(kind)
    if name not in entries:
        known = ", ".join(sorted(entries)) or "none registered (is align-ctrl installed?)"
        close = difflib.get_close_matches(name, list(entries), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise RegistryError(
            f"unknown {_NOUNS[kind]} {name!r}; known: {known}.{hint} A new one is declared"
            f" under the entry-point group {GROUPS[kind]!r} of its package (then reinstall it)."
        )
    return name


@cache
def load(kind: str, name: str) -> Any:
    """The object registered as ``name`` for ``kind``, imported (or a RegistryError saying why)."""
    entry = _entries(kind)[check(kind, name)]
    try:
        return entry.load()
    except Exception as error:  # a broken or half-installed package: say which, and the fix
        raise RegistryError(
            f"the {_NOUNS[kind]} {name!r} ({entry.value}) cannot be imported:"
            f" {type(error).__name__}: {error}. Fix: reinstall the package that provides it"
            " (python3 -m pip install -e . for the built-in ones)."
        ) from None


def options_model(kind: str, name: str) -> type[BaseModel]:
    """The driver's ``Options`` model (checked when the configuration is loaded, not built)."""
    from pydantic import BaseModel

    driver = load(kind, name)
    model = getattr(driver, "Options", None)
    if not (isinstance(model, type) and issubclass(model, BaseModel)):
        raise RegistryError(
            f"the {_NOUNS[kind]} {name!r} declares no Options model (a pydantic model of the"
            " keyword options it takes), so its options cannot be checked. Fix: give its class"
            " an Options model (hw.interfaces.DriverOptions)."
        )
    return model


def simulated(kind: str, name: str) -> bool:
    """True when the driver lives in a simulated world (its class says ``simulated = True``)."""
    return bool(getattr(load(kind, name), "simulated", False))
