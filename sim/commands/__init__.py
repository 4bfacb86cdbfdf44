"""The commands that need the simulated world, plugged into ``align-ctrl`` by entry points.

Each module has ``add_parser(subparsers)`` and sets a ``handler(args) -> int``, like the
commands of :mod:`align_ctrl.cli`; ``pyproject.toml`` declares them under the entry-point group
``align_ctrl.commands``, so the core package never imports this one.
"""
