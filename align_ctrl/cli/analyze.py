"""``align-ctrl analyze FILE``: misalignment, frequency ratio and checkpoints of a run file."""

from __future__ import annotations

import argparse
import json

from align_ctrl.cli.common import UsageError, output_path

PLOT_SUFFIXES = {".png", ".pdf", ".svg"}


def add_parser(sub) -> None:
    cmd = sub.add_parser(
        "analyze",
        help="analyse a recorded (or simulated) valve turn",
        description=(
            "Read a run file (CSV: t, theta, fx, fy, fz, tx, ty, tz [, zgx, zgy, zgz]; see"
            " docs/analysis.md) and report the kinematic misalignment n̂ (paper eqs. 12-15),"
            " the frequency ratio of the reaction torque to the rotation (order analysis in"
            " θ) and the Fig. 7 checkpoints."
        ),
    )
    cmd.add_argument("file", metavar="FILE", help="run file (.csv)")
    cmd.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    cmd.add_argument("--plot", metavar="OUT", help="also draw Figs. 6-7 (.png, .pdf or .svg)")
    cmd.add_argument("--config", help="TOML configuration (default: embedded paper values)")
    cmd.set_defaults(handler=run)


def _vector(values, fmt: str = "+.6f") -> str:
    return "(" + ", ".join(format(v, fmt) for v in values) + ")"


def summary(path: str, result: dict) -> str:
    """The human-readable report of one analysis ``result`` (see ``analyze_run``)."""
    lines = [
        f"{path}: {result['samples']} samples over {result['duration_s']:.3f} s,"
        f" {result['turns']:+.4f} turns ({result['rotation_frequency_hz']:.4f} Hz rotation)"
    ]
    if result["frequency_ratio"] is not None:
        lines.append(
            f"  frequency ratio   {result['frequency_ratio']:.4f} torque cycles per turn"
            f" (order in θ); in time {result['torque_frequency_hz']:.4f} Hz"
            f" = {result['frequency_ratio_time']:.4f} × rotation"
        )
    if result["n_hat_kinematic"] is not None:
        deg = result["misalignment_kinematic_deg"]
        lines.append(
            f"  n_hat_kinematic   {_vector(result['n_hat_kinematic'])}"
            f" ± {_vector(result['n_hat_kinematic_std'], '.2e')}"
            f" (tilt {deg['magnitude']:.3f}°, direction {deg['direction']:+.1f}°)"
        )
    deg = result["misalignment_torque_deg"]
    ready = result["turns_to_ready"]
    lines.append(
        f"  n_hat_torque      {_vector(result['n_hat_torque'])}"
        f" ± {_vector(result['n_hat_torque_std'], '.2e')}"
        f" (tilt {deg['magnitude']:.3f}°, direction {deg['direction']:+.3f}° ± "
        f"{deg['direction_std']:.3f}°; "
        + (f"ready after {ready:.3f} turns)" if ready is not None else "not ready)")
    )
    lines.append(
        f"  torque bias       {_vector(result['torque_bias_Nm'], '+.4f')} N·m;"
        f" K = {result['torque_scale_Nm']:.2f} ± {result['torque_scale_std_Nm']:.2f} N·m"
        + ("" if result["k_observable"] else " (prior only: no tilt motion)")
    )
    if result["residual_alarm"]:
        lines.append(f"  residual alarm    {result['residual_alarm_reason']}")
    predicted = result["tau_xy_max_predicted_Nm"]
    lines.append(
        f"  τ_xy rms / max    {result['tau_xy_rms_Nm']:.4f} / {result['tau_xy_max_Nm']:.4f} N·m"
        + (f" (model at n_hat: max {predicted:.4f} N·m)" if predicted is not None else "")
    )
    lines.append(f"  mean force f_V    {_vector(result['force_valve_mean_N'], '+.3f')} N")
    for mark in result["checkpoints"]:
        if mark["index"] is None:
            lines.append(f"  {mark['label']:<10}        not reached")
            continue
        lines.append(
            f"  {mark['label']:<10}        sample {mark['index']:>7}, t = {mark['t_s']:8.3f} s,"
            f" τ_xy = {_vector(mark['tau_xy_Nm'], '+.4f')} N·m"
        )
    lines.extend(f"  warning: {w}" for w in result["warnings"])
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from align_ctrl.analysis import AnalysisError, analyze_run, draw_analysis
    from align_ctrl.config import load_config
    from align_ctrl.runfile import RunFileError, read_run

    config = load_config(args.config)
    model = config.contact.to_model()
    plot = output_path(args.plot, "--plot", PLOT_SUFFIXES) if args.plot else None
    try:
        record = read_run(args.file)
        result = analyze_run(record, model, config.estimator.to_settings())
    except (RunFileError, AnalysisError) as error:
        raise UsageError(
            str(error) if isinstance(error, RunFileError) else f"{args.file}: {error}"
        ) from None
    if plot is not None:
        draw_analysis(record, result, plot, model)
    if args.json:
        print(json.dumps({"file": str(args.file), **result}, allow_nan=False))
    else:
        print(summary(args.file, result))
        if plot is not None:
            print(f"wrote {plot}")
    return 0
