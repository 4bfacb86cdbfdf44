"""``align-ctrl figure …``: figures of the contact model (paper Fig. 3, θ*(α))."""

from __future__ import annotations

import argparse
import math

import numpy as np

from align_ctrl import figures
from align_ctrl.cli.common import UsageError, add_force_argument, atomic_path, finite, output_path
from align_ctrl.config import load_config
from align_ctrl.configure import valve_contact

FIGURE_SUFFIXES = {".png", ".pdf", ".svg"}
# Limits of the command line, not parameters of the model: a figure's curve needs no more
# than this many samples per half turn (the default is 721; each sample costs memory), and a
# figure holds at most this many loops.
MAX_SAMPLES = 100_000
MAX_LOOPS = 50
# |n| below tan 60°: the contact model's small-angle regime is left far behind already.
MAX_N = math.sqrt(3.0)


def add_parser(sub) -> None:
    fig = sub.add_parser(
        "figure",
        help="draw a figure of the contact model",
        description=(
            "torque-ellipses: the paper's Fig. 3 (n1 = 0, n2 varied, half turn) plus a full "
            "turn showing the double loop. theta-star: the equilibrium θ*(α) over a full turn "
            "against the paper's printed equation."
        ),
    )
    fig.add_argument("name", choices=["torque-ellipses", "theta-star"])
    fig.add_argument("--out", required=True, help="image file (.png, .pdf or .svg)")
    fig.add_argument("--csv", help="also write the curves as CSV (torque-ellipses only)")
    fig.add_argument("--config", help="TOML configuration (default: embedded paper values)")
    fig.add_argument("--n1", type=float, default=0.0, help="n1 for the Fig. 3 loops (default 0)")
    fig.add_argument(
        "--n2", type=float, nargs="+", help="n2 values for the Fig. 3 loops (default ±0.02..0.06)"
    )
    full_help = "misalignment of the full-turn panel (default 0.03 -0.04)"
    fig.add_argument("--full-turn-n", type=float, nargs=2, metavar=("N1", "N2"), help=full_help)
    fig.add_argument(
        "--samples", type=int, default=721, help=f"samples per half turn (16 to {MAX_SAMPLES})"
    )
    add_force_argument(fig)
    fig.set_defaults(handler=run)


def _check_numbers(args: argparse.Namespace) -> None:
    """Every number of the command line: finite, |n| < tan 60°, sizes within their limits."""
    if not 16 <= args.samples <= MAX_SAMPLES:
        raise UsageError(
            f"--samples {args.samples}: use 16 to {MAX_SAMPLES} samples per half turn"
            " (the default 721 draws smooth curves)"
        )
    finite(args.n1, "--n1", bounds=(-MAX_N, MAX_N), what="a misalignment component")
    for value in args.n2 or ():
        finite(value, "--n2", bounds=(-MAX_N, MAX_N), what="misalignment components")
    if args.n2 is not None and len(args.n2) > MAX_LOOPS:
        raise UsageError(f"--n2: {len(args.n2)} values; give at most {MAX_LOOPS} loops")
    for value in args.full_turn_n or ():
        finite(value, "--full-turn-n", bounds=(-MAX_N, MAX_N), what="a misalignment")


def run(args: argparse.Namespace) -> int:
    _check_numbers(args)
    if args.csv and args.name != "torque-ellipses":
        raise UsageError("--csv is only available for torque-ellipses")
    checks = {"force": args.force, "inputs": [("--config", args.config)]}
    out = output_path(args.out, "--out", FIGURE_SUFFIXES, **checks)
    csv_path = output_path(args.csv, "--csv", {".csv"}, **checks) if args.csv else None
    model = valve_contact(load_config(args.config).contact)
    if args.name == "theta-star":
        with atomic_path(out, force=args.force) as tmp:
            figures.draw_theta_star(model, [(0.0, 0.2), (0.1, 0.2), (0.3, -0.3)], args.samples, tmp)
        print(f"wrote {out}")
        return 0

    n2_values = args.n2 or figures.FIG3_N2_VALUES
    loops = [(args.n1, n2) for n2 in n2_values]
    half = figures.torque_loops(model, loops, (-np.pi / 2, np.pi / 2), args.samples)
    full_n = tuple(args.full_turn_n or figures.FULL_TURN_N)
    full = figures.torque_loops(model, [full_n], (-np.pi, np.pi), 2 * args.samples, "full")[0]
    with atomic_path(out, force=args.force) as tmp:
        figures.draw_torque_ellipses(model, half, full, tmp)
    if csv_path is not None:
        with atomic_path(csv_path, force=args.force) as tmp:
            figures.write_loops_csv([*half, full], tmp)
    print(f"wrote {out}" + (f" and {csv_path}" if csv_path else ""))
    for loop in half:
        diameter = float(np.max(np.hypot(loop.tau_valve[:, 0], loop.tau_valve[:, 1])))
        print(
            f"  {loop.label}: n = ({loop.n1:+.3f}, {loop.n2:+.3f})  loop diameter"
            f" {diameter:.4f} N·m  = {diameter / (model.K * np.hypot(loop.n1, loop.n2)):.5f}"
            " × 2k r_G r_V |n|"
        )
    return 0
