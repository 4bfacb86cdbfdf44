"""The commands that need the simulated world, plugged into ``align-ctrl`` by the entry-point
group ``align_ctrl.commands`` (each module: ``add_parser(subparsers)`` and its handler).
"""
