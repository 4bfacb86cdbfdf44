"""``align-ctrl calibrate {kinematics,ft} …``: identify calibrations from recorded data."""

from __future__ import annotations

import argparse
import math
from datetime import UTC, datetime
from pathlib import Path

from align_ctrl.cli.common import UsageError, output_path


def add_parser(sub) -> None:
    calibrate = sub.add_parser(
        "calibrate",
        help="identify the arm's kinematic calibration or the F/T sensor's bias and gain",
    )
    inner = calibrate.add_subparsers(dest="calibrate_command", metavar="WHAT", required=True)
    kin = inner.add_parser(
        "kinematics",
        help="δq/δl of paper eq. (17) from joint readings and measured tool poses",
        description=(
            "Levenberg-Marquardt fit of the 31 calibration parameters (δq: 7 joint offsets, "
            "δl: 8 origin offsets) to measured tool poses. Parameters the data cannot "
            "identify are reported and left at zero. CSV columns: q1..q7 (rad), px,py,pz (m, "
            "tool position in the base frame), qx,qy,qz,qw (tool orientation quaternion)."
        ),
    )
    kin.add_argument("--data", required=True, help="pose CSV (see docs/kinematics.md)")
    kin.add_argument("--out", required=True, help="calibration TOML to write")
    kin.add_argument("--config", help="TOML configuration (tool offset)")
    kin.add_argument("--sigma-position-mm", type=float, default=0.1, help="pose noise, mm")
    kin.add_argument("--sigma-rotation-deg", type=float, default=0.05, help="pose noise, deg")
    kin.add_argument(
        "--rank-tol", type=float, default=1e-7, help="relative singular-value threshold"
    )
    kin.set_defaults(handler=run_kinematics)

    from align_ctrl.cli import calibrate_ft

    calibrate_ft.add_subparser(inner)


def run_kinematics(args: argparse.Namespace) -> int:
    import numpy as np
    import tomli_w

    from align_ctrl.config import load_config
    from align_ctrl.kinematic_calibration import (
        PoseFileError,
        identify_calibration,
        read_pose_csv,
    )
    from align_ctrl.kinematics import PARAMETER_NAMES

    config = load_config(args.config)
    out = output_path(args.out, "--out", {".toml"})
    for flag, value in (
        ("--sigma-position-mm", args.sigma_position_mm),
        ("--sigma-rotation-deg", args.sigma_rotation_deg),
        ("--rank-tol", args.rank_tol),
    ):
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"{flag} {value}: must be a positive number")
    try:
        data = read_pose_csv(args.data)
        result = identify_calibration(
            data,
            tool_offset=config.robot.tool_offset,
            sigma_position_m=args.sigma_position_mm * 1e-3,
            sigma_rotation_rad=math.radians(args.sigma_rotation_deg),
            rank_tol=args.rank_tol,
        )
    except (PoseFileError, ValueError) as error:
        raise UsageError(str(error)) from None

    estimate = result.calibration.to_vector()
    print(
        f"{len(data.q)} poses, rank {result.rank} of {len(PARAMETER_NAMES)},"
        f" {result.iterations} iterations ({'converged' if result.converged else 'NOT converged'})"
    )
    print(
        f"residual rms: {result.residual_rms_position_m * 1e3:.4f} mm,"
        f" {math.degrees(result.residual_rms_rotation_rad):.4f} deg;"
        f" variance factor {result.variance_factor:.3f}"
    )
    for name, value, std, ok in zip(
        PARAMETER_NAMES, estimate, result.std, result.identifiable, strict=True
    ):
        unit = "rad" if name.startswith("dq") else "m"
        if ok:
            print(f"  {name:9s} {value:+.6f} ± {std:.6f} {unit}")
        else:
            print(f"  {name:9s}  not identifiable from these data (left at 0)")

    std = np.where(np.isnan(result.std), 0.0, result.std)
    document = {
        "robot": {
            "calibration": {
                "dq": result.calibration.dq.tolist(),
                "dl": result.calibration.dl.tolist(),
            }
        },
        "calibration_report": {
            "written": datetime.now(UTC).isoformat(timespec="seconds"),
            "data": str(Path(args.data)),
            "poses": len(data.q),
            "rank": result.rank,
            "unidentifiable": list(result.unidentifiable),
            "dq_std": std[:7].tolist(),
            "dl_std": std[7:].reshape(8, 3).tolist(),
            "residual_rms_position_m": result.residual_rms_position_m,
            "residual_rms_rotation_deg": math.degrees(result.residual_rms_rotation_rad),
            "variance_factor": result.variance_factor,
            "converged": result.converged,
            "note": "std 0.0 marks a parameter that is not identifiable (left at 0)",
        },
    }
    header = (
        "# Kinematic calibration written by `align-ctrl calibrate kinematics`.\n"
        "# dq: rad, added to joint readings 1..7; dl: m, added to the origins of joints 1..7\n"
        "# and the end effector, each in its parent link frame (docs/kinematics.md).\n"
    )
    out.write_text(header + tomli_w.dumps(document), encoding="utf-8")
    print(f"wrote {out}")
    return 0
