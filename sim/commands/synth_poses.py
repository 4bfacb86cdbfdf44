"""``align-ctrl synth-poses``: synthetic calibration data from a robot with known offsets."""

from __future__ import annotations

import argparse
import io
import math

from align_ctrl.cli.common import UsageError, check_seed


def add_parser(sub) -> None:
    p = sub.add_parser(
        "synth-poses",
        help="write a pose CSV measured on a simulated Gen3 with known calibration offsets",
    )
    p.add_argument("--out", required=True, help="pose CSV to write")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument(
        "--truth",
        help="TOML with the true [robot.calibration] (default config/calibration_table2.toml"
        " values: the paper's Table II)",
    )
    p.add_argument(
        "--poses", type=int, default=60, help="configurations (5 to calibrate's maximum, 5000)"
    )
    p.add_argument("--sigma-position-mm", type=float, default=0.1, help="measurement noise, mm")
    p.add_argument("--sigma-rotation-deg", type=float, default=0.05, help="noise, deg")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", help="TOML configuration (tool offset)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from align_ctrl.cli.calibrate import Output
    from align_ctrl.config import load_config
    from align_ctrl.configure import load_kinematic_calibration
    from align_ctrl.kinematic_calibration import MAX_POSES, write_pose_csv
    from align_ctrl.kinematics import PAPER_TABLE2
    from sim.poses import simulate_pose_measurements

    if not 5 <= args.poses <= MAX_POSES:
        raise UsageError(f"--poses {args.poses}: use 5 to {MAX_POSES} poses")
    for name in ("sigma_position_mm", "sigma_rotation_deg"):
        flag, value = "--" + name.replace("_", "-"), getattr(args, name)
        if not (math.isfinite(value) and value >= 0):
            raise UsageError(f"{flag} {value}: must be a finite number >= 0")
    check_seed(args.seed)
    config = load_config(args.config)
    truth = load_kinematic_calibration(args.truth) if args.truth else PAPER_TABLE2
    inputs = {"--config": args.config, "--truth": args.truth}
    out = Output(args.out, "--out", {".csv"}, args.force, inputs)
    data = simulate_pose_measurements(
        truth,
        n_poses=args.poses,
        sigma_position_m=args.sigma_position_mm * 1e-3,
        sigma_rotation_rad=math.radians(args.sigma_rotation_deg),
        seed=args.seed,
        tool_offset=config.robot.tool_offset,
    )
    text = io.StringIO()
    write_pose_csv(text, data)
    out.commit(text.getvalue())
    print(f"wrote {out.path}: {args.poses} poses")
    return 0
