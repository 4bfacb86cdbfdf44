"""``align-ctrl config show|check``: the effective configuration and where each value came from."""

from __future__ import annotations

import argparse
import json

from align_ctrl.cli.common import add_config_arguments, set_overrides
from align_ctrl.config import config_sources, load_config
from align_ctrl.config_toml import to_toml


def add_parser(sub) -> None:
    p = sub.add_parser(
        "config",
        help="show the effective configuration (with each value's origin) or check a file",
        description=(
            "`config show` prints every key of the effective configuration (embedded defaults"
            " ← --config FILE ← --set KEY=VALUE) and where its value came from: default, file"
            " or flag. `config check FILE` validates a file without running anything."
        ),
    )
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    show = actions.add_parser("show", help="the effective configuration, key by key")
    add_config_arguments(show)
    show.add_argument("--json", action="store_true", help="print as JSON")
    show.add_argument(
        "--toml",
        action="store_true",
        help="print as a commented TOML file (the embedded defaults: config/default.toml)",
    )
    show.set_defaults(handler=_show)
    check = actions.add_parser("check", help="validate a configuration file, run nothing")
    check.add_argument("file", help="TOML configuration file")
    check.set_defaults(handler=_check)


def _show(args: argparse.Namespace) -> int:
    overrides = set_overrides(args)
    if args.toml:
        print(to_toml(load_config(args.config, overrides)), end="")
        return 0
    rows = config_sources(args.config, overrides)
    if args.json:
        print(json.dumps([{"key": k, "value": v, "source": s} for k, v, s in rows], default=str))
        return 0
    loop_keys = set(load_config(args.config, overrides).closed_loop.estimator)
    width = max(len(key) for key, _, _ in rows)
    for key, value, source in rows:
        section, _, name = key.partition(".")
        looped = section == "estimator" and name in loop_keys
        note = f"  (the loop uses closed_loop.estimator.{name})" if looped else ""
        print(f"{key:<{width}}  {_format(value):<28}  {source}{note}")
    return 0


def _format(value) -> str:
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, tuple | list) and len(str(value)) > 28:
        return str(value)[:25] + "..."
    return str(value)


def _check(args: argparse.Namespace) -> int:
    rows = config_sources(args.file)
    changed = [key for key, _, source in rows if source == "file"]
    print(f"{args.file}: valid; {len(changed)} of {len(rows)} keys set by the file")
    return 0
