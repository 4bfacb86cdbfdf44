"""``align-ctrl calibrate {kinematics,ft} …``: identify the arm's kinematic calibration or the
F/T sensor's bias and gain (App. B; docs/ft_calibration.md) from recorded data; ``--out`` is
written only once the calibration passed every check (:class:`Output`)."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import tomli_w

from align_ctrl import ft_calibration
from align_ctrl import kinematic_calibration as kc
from align_ctrl.cli.common import (
    EXIT_INTERRUPTED,
    UsageError,
    add_config_arguments,
    output_path,
    set_overrides,
    write_atomic,
)
from align_ctrl.config import load_config, read_toml
from align_ctrl.kinematics import PARAMETER_NAMES
from align_ctrl.pose_file import PoseFileError, read_pose_csv


class Output:
    """An output file checked before any work (:func:`~align_ctrl.cli.common.output_path`;
    ``inputs``: {flag: path} it may not replace), written in one step by :meth:`commit` once
    everything passed."""

    def __init__(self, value: str, flag: str, suffixes: set[str], force: bool, inputs) -> None:
        self.flag, self.value, self.force = flag, value, force
        self.path = output_path(value, flag, suffixes, force=force, inputs=inputs.items())

    def commit(self, text: str) -> None:
        try:
            write_atomic(self.path, text, force=self.force)
        except OSError as error:
            raise UsageError(
                f"{self.flag} {self.value!r}: cannot write ({error.strerror or error});"
                " nothing was written. Fix: give a file in a writable folder"
            ) from None


def interruptible(command: str, body: Callable[[argparse.Namespace], int]):
    """``body`` as a handler that turns Ctrl-C into a one-line message and exit 130."""

    def handler(args: argparse.Namespace) -> int:
        try:
            return body(args)
        except KeyboardInterrupt:
            print(f"align-ctrl {command}: interrupted (Ctrl-C); nothing written", file=sys.stderr)
            return EXIT_INTERRUPTED

    return handler


def add_data_arguments(parser: argparse.ArgumentParser, data_help: str) -> None:
    """``--data`` (the recording), ``--out`` (the calibration TOML) and ``--force``."""
    parser.add_argument("--data", required=True, help=data_help)
    parser.add_argument("--out", required=True, help="calibration TOML to write (never an input)")
    parser.add_argument("--force", action="store_true", help="replace --out if it exists")


def calibration_output(args: argparse.Namespace) -> Output:
    """``--out`` (.toml), checked now: never ``--data``, ``--config`` or the file it names."""
    inputs = {"--data": args.data, "--config": args.config}
    if args.config is not None:
        robot = read_toml(Path(args.config)).get("robot")
        named = robot.get("calibration_file") if isinstance(robot, dict) else None
        if isinstance(named, str):
            inputs["robot.calibration_file of --config"] = Path(args.config).parent / named
    return Output(args.out, "--out", {".toml"}, args.force, inputs)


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
    add_ft_parser(inner)


def run_kinematics(args: argparse.Namespace) -> int:
    for flag in ("--sigma-position-mm", "--sigma-rotation-deg", "--rank-tol"):
        value = getattr(args, flag[2:].replace("-", "_"))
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
    try:
        data = read_pose_csv(args.data)
        kc.check_pose_data(data, tool_offset=tool_offset)
        result = kc.identify_calibration(
            data,
            tool_offset=tool_offset,
            sigma_position_m=args.sigma_position_mm * 1e-3,
            sigma_rotation_rad=math.radians(args.sigma_rotation_deg),
            rank_tol=args.rank_tol,
        )
        kc.check_calibration_result(result, data)
    except (PoseFileError, ValueError, np.linalg.LinAlgError) as error:
        raise UsageError(f"--data {args.data}: {error}; nothing written") from None
    return data, result


def _print_kinematics(data, result) -> None:
    print(
        f"{len(data.q)} poses, rank {result.rank} of {len(PARAMETER_NAMES)},"
        f" {result.iterations} iterations (converged)"
    )
    print(
        f"residual rms: {result.residual_rms_position_m * 1e3:.4f} mm,"
        f" {math.degrees(result.residual_rms_rotation_rad):.4f} deg;"
        f" variance factor {result.variance_factor:.3f}"
    )
    columns = (PARAMETER_NAMES, result.calibration.to_vector(), result.std, result.identifiable)
    for name, value, std, ok in zip(*columns, strict=True):
        unit = "rad" if name.startswith("dq") else "m"
        if ok:
            print(f"  {name:9s} {value:+.6f} ± {std:.6f} {unit}")
        else:
            print(f"  {name:9s}  not identifiable from these data (left at 0)")


def _kinematics_toml(data_path: str, data, result) -> str:
    """The calibration file: ``[robot.calibration]`` and a ``[calibration_report]``."""
    std, cal = np.where(np.isnan(result.std), 0.0, result.std), result.calibration
    document = {
        "robot": {"calibration": {"dq": cal.dq.tolist(), "dl": cal.dl.tolist()}},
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


def add_ft_parser(calibrate_sub) -> None:
    ft = calibrate_sub.add_parser(
        "ft",
        help="bias and gain of the F/T sensor from recorded readings",
        description=(
            "Identify the per-axis bias and gain of the F/T sensor (raw = gain * true + bias, "
            "sensor frame) from a CSV of raw readings: static no-load rows (load = none), rows "
            "with a known reference wrench (load = known) and rows where only the force "
            "magnitude is known, e.g. a known mass in several orientations (load = magnitude). "
            "Prints bias and gain ± standard error per axis and writes them as TOML. Format: "
            "docs/ft_calibration.md."
        ),
    )
    add_data_arguments(
        ft, "CSV: fx,fy,fz (N), tx,ty,tz (N·m), load, and the reference columns it needs"
    )
    add_config_arguments(parser=ft, what="the sensor's range ([world.sensor] range)")
    ft.set_defaults(handler=interruptible("calibrate ft", run_ft))


def run_ft(args: argparse.Namespace) -> int:
    config = load_config(args.config, set_overrides(args))
    data = Path(args.data)
    if not data.exists():
        raise UsageError(f"--data {args.data!r}: no such file; give the recorded CSV")
    out = calibration_output(args)
    try:
        samples = ft_calibration.read_ft_csv(data)  # its errors start with the file name
    except ft_calibration.FTCalibrationError as error:
        raise UsageError(f"--data {error}; nothing written") from None
    try:
        ft_calibration.check_physical(samples, config.world.sensor.range)
        calibration = ft_calibration.fit_ft_calibration(samples)
    except ft_calibration.FTCalibrationError as error:
        raise UsageError(f"--data {data}: {error}; nothing written") from None
    out.commit(calibration.to_toml())
    print(f"F/T calibration from {data}")
    for line in summary_lines(calibration):
        print(f"  {line}")
    print(f"wrote {out.path}")
    return 0


def _value_std(value: float, std: float, digits: int) -> str:
    spread = "(not identifiable)" if math.isnan(std) else f"± {std:.{digits}f}"
    return f"{value:+.{digits}f} {spread}"


def summary_lines(calibration) -> list[str]:
    """Rows used, bias and gain ± standard error per axis, residuals."""
    c = calibration
    lines = [
        f"rows: {c.rows_none} no-load, {c.rows_known} known load, "
        f"{c.rows_magnitude} known magnitude",
        "model per axis, sensor frame: raw = gain * true + bias",
    ]
    halves = (
        ("f", "N", c.bias_force, c.bias_force_std, c.gain_force, c.gain_force_std, 4),
        ("t", "N·m", c.bias_torque, c.bias_torque_std, c.gain_torque, c.gain_torque_std, 6),
    )
    for prefix, unit, bias, bias_std, gain, gain_std, digits in halves:
        for k, axis in enumerate("xyz"):
            lines.append(
                f"{prefix}{axis}: bias {_value_std(bias[k], bias_std[k], digits)} {unit}"
                f"   gain {_value_std(gain[k], gain_std[k], 5)}"
            )
    lines.append(
        f"residual rms: force {c.residual_rms_force:.4g} N, torque {c.residual_rms_torque:.4g} N·m"
    )
    if c.not_identifiable:
        lines.append(
            "not identifiable from these data (values not determined, treat as unknown): "
            + ", ".join(c.not_identifiable)
        )
    return lines
