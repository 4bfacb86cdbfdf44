"""``align-ctrl calibrate ft …``: bias and gain of the F/T sensor from a recorded CSV (App. B;
docs/ft_calibration.md)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

from align_ctrl.cli.common import UsageError, add_config_arguments, set_overrides
from align_ctrl.cli.outputs import add_data_arguments, calibration_output, interruptible

if TYPE_CHECKING:
    from align_ctrl.ft_calibration import FTCalibration


def add_subparser(calibrate_sub) -> None:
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
    ft.set_defaults(handler=interruptible("calibrate ft", run))


def run(args: argparse.Namespace) -> int:
    from align_ctrl import ft_calibration
    from align_ctrl.config import load_config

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


def _value(value: float, std: float, digits: int) -> str:
    spread = "(not identifiable)" if math.isnan(std) else f"± {std:.{digits}f}"
    return f"{value:+.{digits}f} {spread}"


def summary_lines(calibration: FTCalibration) -> list[str]:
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
                f"{prefix}{axis}: bias {_value(bias[k], bias_std[k], digits)} {unit}"
                f"   gain {_value(gain[k], gain_std[k], 5)}"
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
