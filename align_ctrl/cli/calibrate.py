"""``align-ctrl calibrate {kinematics,ft} …``: identify calibrations from recorded data;
``--out`` is written only once the calibration passed every check (:class:`Output`)."""

from __future__ import annotations

import argparse
import math
from datetime import UTC, datetime
from pathlib import Path

from align_ctrl.cli.common import UsageError
from align_ctrl.cli.outputs import add_data_arguments, calibration_output, interruptible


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
    add_data_arguments(kin, "pose CSV (see docs/kinematics.md)")
    kin.add_argument("--config", help="TOML configuration (tool offset)")
    kin.add_argument("--sigma-position-mm", type=float, default=0.1, help="pose noise, mm")
    kin.add_argument("--sigma-rotation-deg", type=float, default=0.05, help="pose noise, deg")
    kin.add_argument(
        "--rank-tol", type=float, default=1e-7, help="relative singular-value threshold"
    )
    kin.set_defaults(handler=interruptible("calibrate kinematics", run_kinematics))

    from align_ctrl.cli import calibrate_ft

    calibrate_ft.add_subparser(inner)


def run_kinematics(args: argparse.Namespace) -> int:
    from align_ctrl.config import load_config

    for flag, value in (
        ("--sigma-position-mm", args.sigma_position_mm),
        ("--sigma-rotation-deg", args.sigma_rotation_deg),
        ("--rank-tol", args.rank_tol),
    ):
        if not (math.isfinite(value) and value > 0):
            raise UsageError(f"{flag} {value}: must be a positive number")
    if not args.rank_tol < 1:
        raise UsageError(f"--rank-tol {args.rank_tol}: must be below 1 (a relative threshold)")
    config = load_config(args.config)
    out = calibration_output(args)
    data, result = _fit_kinematics(args, config.robot.tool_offset)
    _print_kinematics(data, result)
    out.commit(_kinematics_toml(args.data, data, result))
    print(f"wrote {out.path}")
    return 0


def _fit_kinematics(args: argparse.Namespace, tool_offset):
    """The pose data of ``--data`` and the checked fit."""
    import numpy as np

    from align_ctrl.kinematic_calibration import (
        check_calibration_result,
        check_pose_data,
        identify_calibration,
    )
    from align_ctrl.pose_file import PoseFileError, read_pose_csv

    try:
        data = read_pose_csv(args.data)
        check_pose_data(data, tool_offset=tool_offset)
        result = identify_calibration(
            data,
            tool_offset=tool_offset,
            sigma_position_m=args.sigma_position_mm * 1e-3,
            sigma_rotation_rad=math.radians(args.sigma_rotation_deg),
            rank_tol=args.rank_tol,
        )
        check_calibration_result(result, data)
    except (PoseFileError, ValueError, np.linalg.LinAlgError) as error:
        raise UsageError(f"--data {args.data}: {error}; nothing written") from None
    return data, result


def _print_kinematics(data, result) -> None:
    from align_ctrl.kinematics import PARAMETER_NAMES

    print(
        f"{len(data.q)} poses, rank {result.rank} of {len(PARAMETER_NAMES)},"
        f" {result.iterations} iterations (converged)"
    )
    print(
        f"residual rms: {result.residual_rms_position_m * 1e3:.4f} mm,"
        f" {math.degrees(result.residual_rms_rotation_rad):.4f} deg;"
        f" variance factor {result.variance_factor:.3f}"
    )
    estimate = result.calibration.to_vector()
    for name, value, std, ok in zip(
        PARAMETER_NAMES, estimate, result.std, result.identifiable, strict=True
    ):
        unit = "rad" if name.startswith("dq") else "m"
        if ok:
            print(f"  {name:9s} {value:+.6f} ± {std:.6f} {unit}")
        else:
            print(f"  {name:9s}  not identifiable from these data (left at 0)")


def _kinematics_toml(data_path: str, data, result) -> str:
    """The calibration file: ``[robot.calibration]`` and a ``[calibration_report]``."""
    import numpy as np
    import tomli_w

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
            "data": str(Path(data_path)),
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
    return header + tomli_w.dumps(document)
