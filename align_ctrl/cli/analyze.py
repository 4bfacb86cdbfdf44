"""``align-ctrl analyze FILE``: misalignment, frequency ratio and checkpoints of a run file, read
as ``[sensing] source`` says (wrist and joints: :class:`align_ctrl.analysis.SensingReplay`)."""

from __future__ import annotations

import argparse
import json
import math
import sys

from align_ctrl.cli.common import (
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    add_config_arguments,
    load_effective,
    output_path,
)
from align_ctrl.config import SENSING_SOURCES
from align_ctrl.configure import estimator_settings, valve_contact
from align_ctrl.metrics import fmt_or_na as _f

PLOT_SUFFIXES = {".png", ".pdf", ".svg"}
PROGRESS_MIN_BYTES = 20_000_000  # files this large show their progress on stderr


def add_parser(sub) -> None:
    cmd = sub.add_parser(
        "analyze",
        help="analyse a recorded (or simulated) valve turn",
        description=(
            "Read a run file (CSV: t, theta, fx, fy, fz, tx, ty, tz [, zgx, zgy, zgz] from the"
            " valve F/T; t, q1..q7, wfx..wtz from the wrist F/T; t, q1..q7, tau1..tau7 from the"
            " joint torques: [sensing] source, --sensing; see docs/analysis.md) and report the"
            " misalignment n̂ estimated from the torque and, for the valve F/T, the kinematic"
            " one (paper eqs. 12-15),"
            " the frequency ratio of the reaction torque to the rotation (order analysis in"
            " θ) and the Fig. 7 checkpoints. Files of any size are read in chunks. Exit"
            " status 2 when the file cannot be analysed (nothing on stdout), and also when"
            " the data look wrong: a likely unit mistake (θ in degrees, torques in N·mm, t not"
            " in seconds) or a gap in t; then the analysis is still printed, and each warning"
            " goes to stderr naming the column and the fix."
        ),
    )
    cmd.add_argument("file", metavar="FILE", help="run file (.csv)")
    cmd.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    cmd.add_argument("--plot", metavar="OUT", help="also draw Figs. 6-7 (.png, .pdf or .svg)")
    sources = (
        "sensing.source: which columns measured the reaction: valve (the F/T under the valve:"
        " theta, fx..tz, in {V}), wrist (q1..q7 and the wrist F/T wfx..wtz, the tool load of"
        " [sensing] removed) or joints (q1..q7 and tau1..tau7, gravity removed); n is then"
        " reported in the sensing frame, the tool frame at the first sample"
    )
    cmd.add_argument("--sensing", choices=SENSING_SOURCES, help=sources)
    add_config_arguments(cmd, "the controller's beliefs ([contact], [robot], [sensing])")
    cmd.set_defaults(handler=run)


def _vector(values, fmt: str = "+.6f") -> str:
    return "n/a" if values is None else "(" + ", ".join(_f(v, fmt) for v in values) + ")"


def summary(path: str, r: dict) -> str:
    """The human-readable report of one analysis result ``r`` (see ``analyze_run``)."""
    lines = [
        f"{path}: {r['samples']} samples over {_f(r['duration_s'], '.3f')} s,"
        f" {_f(r['turns'], '+.4f')} turns ({_f(r['rotation_frequency_hz'], '.4f')} Hz rotation)"
    ]
    if "sensing_source" in r:
        lines.append(f"  sensing           {r['sensing_source']}: n in {r['frame']}")
    if r["frequency_ratio"] is not None:
        lines.append(
            f"  frequency ratio   {_f(r['frequency_ratio'], '.4f')} torque cycles per turn"
            f" (order in θ); in time {_f(r['torque_frequency_hz'], '.4f')} Hz"
            f" = {_f(r['frequency_ratio_time'], '.4f')} × rotation"
        )
    if r["n_hat_kinematic"] is not None:
        deg = r["misalignment_kinematic_deg"] or {}
        lines.append(
            f"  n_hat_kinematic   {_vector(r['n_hat_kinematic'])}"
            f" ± {_vector(r['n_hat_kinematic_std'], '.2e')}"
            f" (tilt {_f(deg.get('magnitude'), '.3f')}°,"
            f" direction {_f(deg.get('direction'), '+.1f')}°)"
        )
    deg = r["misalignment_torque_deg"] or {}
    ready = r["turns_to_ready"]
    lines.append(
        f"  n_hat_torque      {_vector(r['n_hat_torque'])}"
        f" ± {_vector(r['n_hat_torque_std'], '.2e')}"
        f" (tilt {_f(deg.get('magnitude'), '.3f')}°, direction"
        f" {_f(deg.get('direction'), '+.3f')}° ± {_f(deg.get('direction_std'), '.3f')}°; "
        + (f"ready after {ready:.3f} turns)" if ready is not None else "not ready)")
    )
    lines.append(
        f"  torque bias       {_vector(r['torque_bias_Nm'], '+.4f')} N·m;"
        f" K = {_f(r['torque_scale_Nm'], '.2f')} ± {_f(r['torque_scale_std_Nm'], '.2f')} N·m"
        + ("" if r["k_observable"] else " (prior only: no tilt motion)")
    )
    if r["residual_alarm"]:
        lines.append(f"  residual alarm    {r['residual_alarm_reason']}")
    predicted = r["tau_xy_max_predicted_Nm"]
    lines.append(
        f"  τ_xy rms / max    {_f(r['tau_xy_rms_Nm'], '.4f')} / {_f(r['tau_xy_max_Nm'], '.4f')}"
        " N·m" + (f" (model at n_hat: max {predicted:.4f} N·m)" if predicted is not None else "")
    )
    lines.append(f"  mean force f_V    {_vector(r['force_valve_mean_N'], '+.3f')} N")
    for mark in r["checkpoints"]:
        if mark["index"] is None:
            lines.append(f"  {mark['label']:<10}        not reached")
            continue
        lines.append(
            f"  {mark['label']:<10}        sample {mark['index']:>7},"
            f" t = {_f(mark['t_s'], '8.3f')} s, τ_xy = {_vector(mark['tau_xy_Nm'], '+.4f')} N·m"
        )
    lines.extend(f"  warning: {w}" for w in r["warnings"])
    lines.extend(f"  data warning: {w}" for w in r.get("data_warnings", ()))
    return "\n".join(lines)


class _Progress:
    """``analyze: read 40 of 200 MB (20 %)`` on stderr for large files: in place on a
    terminal, every 10 % otherwise."""

    def __init__(self, size: int) -> None:
        self.tty, self.next_share = sys.stderr.isatty(), 0.1
        self.active = size >= PROGRESS_MIN_BYTES

    def __call__(self, done: int, size: int) -> None:
        share = done / size if size else 0.0
        if not self.active or (not self.tty and share < self.next_share and done < size):
            return
        self.next_share = math.floor(share * 10.0 + 1.0) / 10.0
        text = f"analyze: read {done / 1e6:.0f} of {size / 1e6:.0f} MB ({100 * share:.0f} %)"
        print(("\r" + text) if self.tty else text, end="" if self.tty else "\n", file=sys.stderr)
        sys.stderr.flush()

    def end(self) -> None:
        if self.active and self.tty:
            print(file=sys.stderr)


FRAMES = {
    "valve": "{V}, the valve sensor's frame (as the file's columns)",
    "sensing": "the sensing frame: the tool frame at the first sample ([robot] kinematics at"
    " q1..q7 of row 1; R_base_sensing)",
}
TORQUE_COLUMNS = {
    "valve": ("tx", "ty", "tz"),
    "wrist": ("wtx", "wty", "wtz"),
    "joints": ("tau1", "…", "tau7"),
}


def run(args: argparse.Namespace) -> int:
    from align_ctrl.analysis import AnalysisError, SensingReplay, TurnAnalysis, draw_analysis
    from align_ctrl.build import sensor_convention
    from align_ctrl.runfile import RunFileError, RunStream

    sensing = getattr(args, "sensing", None)  # (a Namespace built by hand may lack it)
    flags = {} if sensing is None else {"sensing.source": ("--sensing", sensing)}
    config = load_effective(args, lambda base: flags).config
    source = config.sensing.source
    model = valve_contact(config.contact)
    plot = output_path(args.plot, "--plot", PLOT_SUFFIXES) if args.plot else None
    progress = replay = None
    try:
        with RunStream(args.file, source=source) as stream:
            progress = stream.progress = _Progress(stream.size_bytes)
            settings, columns = estimator_settings(config, source), TORQUE_COLUMNS[source]
            analysis = TurnAnalysis(
                model, settings, kinematic=source == "valve", torque_columns=columns
            )
            replay = None if source == "valve" else SensingReplay(config)
            # The valve columns as the sensor reported them, in the controller's sign.
            sign = sensor_convention(config, "valve")["sign"]
            for c in stream:
                if replay is not None:
                    analysis.add(**replay.convert(c))
                    continue
                wrench = {"force_valve": sign * c.force_valve, "tau_valve": sign * c.tau_valve}
                analysis.add(
                    t=c.t, theta=c.theta, z_gripper_valve=c.z_gripper_valve, **wrench, lines=c.lines
                )
        result = analysis.result()
    except RunFileError as error:
        raise UsageError(str(error)) from None
    except AnalysisError as error:
        raise UsageError(f"{args.file}: {error}") from None
    finally:
        if progress is not None:
            progress.end()
    sensing = {"sensing_source": source, "frame": FRAMES["valve" if replay is None else "sensing"]}
    if replay is not None:
        sensing["R_base_sensing"] = replay.R_base_sensing.tolist()
    result = {**sensing, **result}
    if plot is not None:
        draw_analysis(analysis.reduced_record(), result, plot, model)
    if args.json:
        print(json.dumps({"file": str(args.file), **result}, allow_nan=False))
    else:
        print(summary(args.file, result))
        if plot is not None:
            print(f"wrote {plot}")
    for warning in result["data_warnings"]:
        print(f"align-ctrl analyze: warning: {args.file}: {warning}", file=sys.stderr)
    return EXIT_USAGE if result["data_warnings"] else EXIT_OK
