"""``align-ctrl synth-poses``: synthetic calibration data from a robot with known offsets."""

from __future__ import annotations

import argparse
import math

from align_ctrl.cli.common import UsageError, output_path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "synth-poses",
        help="write a pose CSV measured on a simulated Gen3 with known calibration offsets",
    )
    p.add_argument("--out", required=True, help="pose CSV to write")
    p.add_argument(
        "--truth",
        help="TOML with the true [robot.calibration] (default config/calibration_table2.toml"
        " values: the paper's Table II)",
    )
    p.add_argument("--poses", type=int, default=60, help="number of configurations")
    p.add_argument("--sigma-position-mm", type=float, default=0.1, help="measurement noise, mm")
    p.add_argument("--sigma-rotation-deg", type=float, default=0.05, help="noise, deg")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", help="TOML configuration (tool offset)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from align_ctrl.config import load_config, load_kinematic_calibration
    from align_ctrl.kinematic_calibration import write_pose_csv
    from align_ctrl.kinematics import PAPER_TABLE2
    from sim.poses import simulate_pose_measurements

    if args.poses < 5:
        raise UsageError(f"--poses {args.poses}: use at least 5 poses")
    if args.sigma_position_mm < 0 or args.sigma_rotation_deg < 0:
        raise UsageError("--sigma-position-mm and --sigma-rotation-deg must be >= 0")
    config = load_config(args.config)
    truth = load_kinematic_calibration(args.truth) if args.truth else PAPER_TABLE2
    out = output_path(args.out, "--out", {".csv"})
    data = simulate_pose_measurements(
        truth,
        n_poses=args.poses,
        sigma_position_m=args.sigma_position_mm * 1e-3,
        sigma_rotation_rad=math.radians(args.sigma_rotation_deg),
        seed=args.seed,
        tool_offset=config.robot.tool_offset,
    )
    write_pose_csv(out, data)
    print(f"wrote {out}: {args.poses} poses")
    return 0
