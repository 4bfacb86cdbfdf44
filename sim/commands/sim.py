"""``align-ctrl sim``: the main job, a closed-loop self-aligning turn on the simulated world (the
paper's spring model, or MuJoCo with ``--world mujoco``).

Every run's JSON says whether it completed its turn (``stopped``, ``stop_reason``,
``stop_time_s``, ``turn_completed``, ``turns_planned``, ``turns_completed``) next to the
metrics and the two moments of :class:`align_ctrl.metrics.TurnMoments` (``end_of_turn``: the
last control tick, or the stop; ``at_rest``: after the smooth stop), measured and true;
``timing`` is the loop's. Times are s since the run's first tick. Exit code 3
(``EXIT_STOPPED``) when the supervisor stopped any run, 0 when every run completed.
``--snapshot``, ``--view`` and ``--run-file`` (MuJoCo world) are refused before the run when
they cannot work.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import sys
from pathlib import Path

from align_ctrl import registry
from align_ctrl.cli.common import (
    EXIT_CODES_HELP,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_STOPPED,
    UsageError,
    add_config_arguments,
    add_force_argument,
    atomic_path,
    check_seed,
    finite,
    load_effective,
    output_path,
)
from align_ctrl.config import MODES, SENSING_SOURCES
from align_ctrl.configure import robot_kinematics
from align_ctrl.metrics import fmt_or_na

VIEW_SYNC_EVERY_TICKS = 20  # --view: the viewer follows the simulation every 20 ms (1 kHz)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sim",
        help="closed-loop self-aligning valve turn on the simulated plant (the main job)",
        description=(
            "Turn the valve with the QP admittance controller while it tilts toward the axis "
            "estimated from the reaction torques and shifts to cancel the lateral force. "
            "World (--world): paper, the quasi-static compliant Gen3 (true kinematics = "
            "nominal + Table II) with two contact springs, valve bearing and a Mini40-like F/T "
            "sensor; or mujoco, the same arm and grasp with inertia and gravity in MuJoCo "
            "(docs/mujoco.md). `--controller all` runs the open-loop and torque-admittance "
            "baselines in the same run."
        ),
        epilog=EXIT_CODES_HELP,
    )
    add_config_arguments(p, "the world and the controller")
    for name, (key, about, options) in _key_flags().items():
        p.add_argument("--" + name.replace("_", "-"), help=key + about, **options)
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--plot", help="write misalignment/force/torque plots (.png, .pdf, .svg)")
    p.add_argument(
        "--log",
        help="write every tick to an MCAP file (opens in Foxglove; with --controller all one"
        " file per controller, NAME-<controller>.mcap)",
    )
    p.add_argument(
        "--run-file",
        help="write every control tick as a run file for `align-ctrl analyze` (.csv; needs"
        " --world mujoco): t, the joints q1..q7 and torques tau1..tau7, the wrist F/T"
        " wfx..wtz, the valve F/T with theta and z_G, the truth in the comments"
        " (docs/analysis.md; with --controller all one file per controller)",
    )
    p.add_argument(
        "--snapshot",
        help="write the MuJoCo scene (arm, gripper, valve; gripper axis blue, valve axis red)"
        " rendered at the start and at the end of the turn, side by side (.png; needs"
        " --world mujoco; with --controller all one file per controller, NAME-<controller>.png)",
    )
    p.add_argument(
        "--view",
        action="store_true",
        help="show the run in MuJoCo's viewer (needs --world mujoco and a display)",
    )
    add_force_argument(p, "the --plot, --log, --run-file and --snapshot files")
    p.set_defaults(handler=run)


PLOT_SUFFIXES = {".png", ".pdf", ".svg"}


def _check_numbers(args: argparse.Namespace) -> None:
    """Every number flag must be finite (NaN or inf would reach the simulation)."""
    for name, value in vars(args).items():
        for item in value if isinstance(value, list) else [value]:
            if isinstance(item, float):
                finite(item, "--" + name.replace("_", "-"))
    check_seed(args.seed)


def _outputs(args: argparse.Namespace) -> tuple[Path | None, dict[str, list[Path | None]]]:
    """--plot, and each controller's --log, --run-file and --snapshot file (the file itself, or
    NAME-<controller>.SUFFIX with --controller all), checked before anything runs (a clean
    error naming the flag)."""
    check = functools.partial(output_path, force=args.force, inputs=[("--config", args.config)])
    plot = None if args.plot is None else check(args.plot, "--plot", PLOT_SUFFIXES)
    names = MODES if args.controller == "all" else ("",)
    files: dict[str, list[Path | None]] = {}
    for name, suffix in (("log", ".mcap"), ("run_file", ".csv"), ("snapshot", ".png")):
        value, flag = getattr(args, name), "--" + name.replace("_", "-")
        path = None if value is None else check(value, flag, {suffix})
        files[name] = [path] * len(names)
        if path is not None and len(names) > 1:
            each = [path.with_name(f"{path.stem}-{n}{path.suffix}") for n in names]
            files[name] = [check(str(one), flag, {suffix}) for one in each]
    for path in files["snapshot"]:
        if path is not None and plot is not None and path.resolve() == plot.resolve():
            raise UsageError(
                f"--snapshot {str(path)!r} is also the --plot file; give each its own name"
            )
    return plot, files


def _check_pictures(args: argparse.Namespace, engine: str) -> None:
    """Refuse --snapshot, --view and --run-file now when they cannot work: all need the MuJoCo
    world, --view a display and --snapshot an off-screen OpenGL back end (tried now)."""
    if args.view:
        from sim.mujoco_render import has_display

        if not has_display():
            raise UsageError("--view needs a display; use --snapshot FILE.png")
    for flag, asked, what in (
        ("--snapshot", args.snapshot is not None, "shows the MuJoCo world"),
        ("--view", args.view, "shows the MuJoCo world"),
        ("--run-file", args.run_file is not None, "records the wrist F/T and the joint torques"),
    ):
        if asked and engine != "mujoco":
            neither = ", which has neither" if flag == "--run-file" else ""
            raise UsageError(
                f"{flag} {what}; world.engine is {engine!r}{neither}. Fix: add --world mujoco"
            )
    if args.snapshot is not None:
        from sim.mujoco_render import RenderUnavailable, check_offscreen_gl

        try:
            check_offscreen_gl()
        except RenderUnavailable as error:
            raise UsageError(f"--snapshot: {error}") from None


class _RunOutputs:
    """One run's --snapshot, --view and --run-file, attached to the built world with the
    moments' observer (:meth:`on_world`): the start frame before the loop, the end frame and
    the run file after the smooth stop (:meth:`write`: the ``at_rest`` moment)."""

    def __init__(self, snapshot: Path | None, view: bool, run_file: Path | None, config, moments):
        self.snapshot, self.view, self.run_file = snapshot, view, run_file
        self.config, self.moments = config, moments
        self.snapshotter = self.start = self.viewer = self.recorder = None

    def on_world(self, world) -> list:
        self.moments.truth = world.truth
        observers = [self.moments]
        if self.snapshot is not None or self.view:
            from sim.mujoco_render import RenderUnavailable, Snapshotter, ViewerSync

            try:
                if self.snapshot is not None:
                    self.snapshotter = Snapshotter(world.plant)
                    self.start = self.snapshotter.capture()
                if self.view:
                    self.viewer = ViewerSync(world.plant, every_ticks=VIEW_SYNC_EVERY_TICKS)
                    observers.append(self.viewer)
            except RenderUnavailable as error:  # before the loop: nothing has moved
                raise UsageError(str(error)) from None
        if self.run_file is not None:
            from sim.runfile import RunFileRecorder

            self.recorder = RunFileRecorder(world, self.config)
            observers.append(self.recorder)
        return observers

    def write(self, force: bool) -> None:
        """The snapshot and the run file (atomically); a run too short for one is said so."""
        from align_ctrl.runfile import write_run

        if self.snapshot is not None:
            from sim.mujoco_render import write_side_by_side

            end = self.snapshotter.capture()
            with atomic_path(self.snapshot, force=force) as tmp:
                write_side_by_side([("start", self.start), ("end (at rest)", end)], tmp)
        if self.recorder is None:
            return
        try:
            record = self.recorder.record()
        except ValueError as error:
            print(
                f"align-ctrl sim: --run-file {self.run_file} not written: {error}", file=sys.stderr
            )
            return
        with atomic_path(self.run_file, force=force) as tmp:
            write_run(tmp, record)

    def close(self) -> None:
        for each in (self.viewer, self.snapshotter):
            if each is not None:
                each.close()


def _figures(moment: dict | None) -> str:
    """A moment's misalignment and lateral force (true, and measured), n/a where there is none."""
    truth = {} if moment is None else moment["truth"] or {}
    measured = {} if moment is None else moment["measured"] or {}
    return (
        f"{fmt_or_na(truth.get('misalignment_deg'), '.4f')}°, lateral force"
        f" {fmt_or_na(truth.get('lateral_force_N'), '.3f')} N (measured"
        f" {fmt_or_na(measured.get('lateral_force_N'), '.3f')} N)"
    )


def _summary(name: str, m: dict) -> str:
    fmt = fmt_or_na
    return (
        f"{name:>10}: misalignment {fmt(m['misalignment_initial_deg'], '.3f')}° →"
        f" {_figures(m['end_of_turn'])} at the end of the turn,"
        f" |τ_xy| rms first/last half turn {fmt(m['torque_rms_first_half_turn_Nm'], '.3f')}/"
        f"{fmt(m['torque_rms_last_half_turn_Nm'], '.4f')} N·m, peak"
        f" {fmt(m['peak_torque_Nm'], '.3f')} N·m, converged (0.1°) at"
        f" {fmt(m['convergence_time_s'], '.2f')} s, limit violations"
        f" {m['joint_limit_violations']}, {m['ticks']} ticks in {m['wall_s']:.1f} s"
    )


_NOMINAL = {"dq": [0.0] * 7, "dl": [[0.0] * 3] * 8}  # --calibration nominal
_F = {"type": float}
_XYZ = {"type": float, "nargs": 3, "metavar": ("X", "Y", "Z")}


def _key_flags() -> dict:
    """The flags that set one key each (default: the configuration's value), in the order of
    the help: argparse name: key, the rest of the help (after the key), argparse options."""
    return {
        "misalignment_deg": ("world.misalignment_deg", ": initial tilt, deg", _F),
        "misalignment_direction_deg": (
            "world.misalignment_direction_deg",
            ": its direction in the valve frame, deg",
            _F,
        ),
        "offset_mm": ("world.offset", ": gripper centre in the valve frame, mm", _XYZ),
        "turns": ("runner.turns", ": valve turns", _F),
        "world": (
            "world.engine",
            ": the simulated world's physics: paper (the quasi-static two-spring"
            " model, the estimator's own) or mujoco (rigid bodies with gravity and dynamics)",
            {"choices": registry.names("world")},
        ),
        "sensing": (
            "sensing.source",
            ": where the reaction wrench is measured: valve (the F/T under the"
            " valve, the paper's set-up), wrist (an F/T between bracelet and gripper, the"
            " gripper's weight removed) or joints (the seven joint torques, gravity removed);"
            " wrist and joints need --world mujoco",
            {"choices": SENSING_SOURCES},
        ),
        "seed": ("world.seed", ": sensor noise seed", {"type": int}),
        "controller": (
            "controller.mode",
            " (all: estimator, admittance and open-loop in one run)",
            {"choices": (*MODES, "all")},
        ),
        "torque_bias_nm": (
            "world.sensor.bias",
            " (torque part): untared sensor torque bias, N·m",
            _XYZ,
        ),
        "sensor_yaw_error_deg": (
            "world.sensor.mount_rpy_deg",
            " = (0, 0, -E): the controller's belief of the sensor"
            " mounting is E deg off about the valve axis",
            _F,
        ),
        "k_factor": (
            "contact.k",
            " = this × world.contact.k: the controller's belief of the stiffness",
            _F,
        ),
        "calibration": (
            "robot.calibration",
            ": the world's true calibration (exact) or all zeros (nominal)",
            {"choices": ("exact", "nominal")},
        ),
        "latency_ms": ("world.sensor.latency_s", ": F/T sensor latency, ms", _F),
        "admittance_gain": (
            "controller.admittance_gain",
            ": baseline tilt rate per filtered torque, rad/s/(N·m)",
            _F,
        ),
        "sensor": (
            "hardware.sensor",
            " (+ emulate_sensor): how the F/T samples reach the loop: in"
            " process, or through the Net F/T device emulator and the real driver",
            {"choices": ("sim", "netft-udp", "netft-can")},
        ),
    }


# The value's check (and what to give instead) of some flags, then the key's value from the
# flag's and the configuration's world. Every number is finite by then (_check_numbers).
_CHECKS = {
    "misalignment_deg": (lambda v: 0 <= v <= 15, "use 0 to 15 degrees"),
    "turns": (lambda v: 0 < v <= 20, "give a number of turns in (0, 20]"),
    "k_factor": (lambda v: v > 0, "must be a number > 0"),
    "latency_ms": (lambda v: v >= 0, "must be >= 0"),
}
_TO_KEY = {
    "offset_mm": lambda v, w: [x * 1e-3 for x in v],
    "torque_bias_nm": lambda v, w: [*w.sensor.bias[:3], *v],
    "sensor_yaw_error_deg": lambda v, w: [*w.sensor.mount_rpy_deg[:2], -v],
    "k_factor": lambda v, w: v * w.contact.k,
    "latency_ms": lambda v, w: v * 1e-3,
    "calibration": lambda v, w: w.calibration.model_dump() if v == "exact" else _NOMINAL,
}


def _flag_keys(args: argparse.Namespace, base) -> dict[str, tuple[str, object]]:
    """The keys the given flags set, computed against the configuration without them."""
    keys: dict[str, tuple[str, object]] = {}
    last = ("controller", "calibration", "sensor")  # their keys after the others, as ever
    for name, (key, *_) in sorted(_key_flags().items(), key=lambda item: item[0] in last):
        value, flag = getattr(args, name), "--" + name.replace("_", "-")
        if value is None or (name, value) == ("controller", "all"):
            continue
        check, what = _CHECKS.get(name, (None, None))
        if check is not None and not check(value):
            raise UsageError(f"{flag} {value}: {what}")
        keys[key] = (flag, _TO_KEY[name](value, base.world) if name in _TO_KEY else value)
    if args.sensor is not None:
        keys["hardware.emulate_sensor"] = ("--sensor", args.sensor != "sim")
    return keys


def _run_one(args, effective, name: str, log_path, snapshot_path, run_file, limits):
    """One controller's run, its outputs written: (its report, its record)."""
    from align_ctrl.cli.run import open_run_log
    from align_ctrl.metrics import TurnMoments, closed_loop_metrics, truth_figures
    from sim.closed_loop import run_closed_loop, to_record

    config = effective.config
    run_config = config.overlay({"controller.mode": name})
    # The end of the turn's truth is the record's last row (the last control tick).
    moments = TurnMoments(run_config.runner.dt, truth_each_control_tick=False)
    outputs = _RunOutputs(snapshot_path, args.view, run_file, run_config, moments)
    with contextlib.ExitStack() as stack:
        stack.callback(outputs.close)
        log = None if log_path is None else open_run_log(stack, log_path, config, name, args.force)
        outcome = run_closed_loop(run_config, log=log, on_world=outputs.on_world)
        outputs.write(args.force)
    record = to_record(outcome, limits.lower_limits, limits.upper_limits)
    metrics = closed_loop_metrics(record, name, wall_s=outcome.wall_s)
    # The record's "final" figures are the end of the turn's truth: reported there, once.
    end_truth = truth_figures(
        metrics.pop("misalignment_final_deg"), metrics.pop("lateral_force_final_N")
    )
    stopped = outcome.stop_reason is not None  # if so, when and why the supervisor stopped it
    metrics = {
        "controller": metrics.pop("controller"),
        "stopped": stopped,
        "stop_reason": outcome.stop_reason,
        "stop_time_s": outcome.stop_time_s,
        "turn_completed": not stopped,
        "turns_planned": float(config.runner.turns),
        "turns_completed": metrics["turns"],
        **metrics,
        **moments.report(end_of_turn_truth=end_truth),
        "timing": outcome.loop.timing_report(),
        "events": outcome.events,
        "overrides": effective.describe_flags(),
    }
    return metrics, record


def _print_text(args, config, effective, transport: str, results: dict, plot, files) -> None:
    """The runs as text: the set-up, each controller's lines, and the files written."""
    from align_ctrl.metrics import timing_line

    w = config.world
    offset_mm = tuple(round(v * 1e3, 6) for v in w.offset)
    source = args.config or "embedded defaults"
    print(
        f"closed-loop turn ({source}): {w.misalignment_deg}° at"
        f" {w.misalignment_direction_deg}°, offset {offset_mm} mm, {config.runner.turns}"
        f" turn(s), seed {w.seed}, {config.world.engine} world,"
        f" {config.sensing.source} F/T via {transport}"
    )
    for line in effective.describe_flags():
        print(f"  {line}")
    for name, m in results.items():
        print(_summary(name, m))
        rest = m["at_rest"]
        when = "n/a" if rest is None else fmt_or_na(rest["t_s"], ".3f")
        print(f"{'':>12}at rest (t = {when} s): misalignment {_figures(rest)}")
        print(f"{'':>12}timing: " + timing_line(m["timing"]))
        events = m["events"][:-1] if m["stopped"] else m["events"]  # the stop: below
        for event in events[:3]:
            print(f"{'':>12}{event}")
        if len(events) > 3:
            print(f"{'':>12}… {len(events) - 3} more event(s) in --json")
        if m["stopped"]:
            print(
                f"{'':>12}stopped at t = {fmt_or_na(m['stop_time_s'], '.3f')} s after"
                f" {m['turns_completed']:.2f} turn (of {m['turns_planned']:g}): {m['stop_reason']};"
                " the end-of-turn figures are those at the stop, not after the full turn"
            )
    if plot is not None:
        print(f"wrote {plot}")
    if args.log is not None:
        print(f"wrote run log(s) next to {Path(args.log)}")
    for name, what in (("run_file", "run file(s)"), ("snapshot", "snapshot(s)")):
        if getattr(args, name) is not None:
            print(f"wrote {what} {', '.join(str(path) for path in files[name])}")


def run(args: argparse.Namespace) -> int:
    from align_ctrl.metrics import draw_closed_loop
    from sim.closed_loop import sensor_transport

    _check_numbers(args)
    plot, files = _outputs(args)
    if args.snapshot is not None or args.view:
        from sim.mujoco_render import prefer_headless_gl

        prefer_headless_gl()  # before anything imports mujoco: MuJoCo reads it once
    effective = load_effective(args, lambda base: _flag_keys(args, base))
    config = effective.config
    _check_pictures(args, config.world.engine)
    try:
        transport = sensor_transport(config)
    except ValueError as error:
        raise UsageError(str(error)) from None
    names = MODES if args.controller == "all" else (config.controller.mode,)
    limits = robot_kinematics(config)  # joint limits are the same on every model
    results, records, interrupted = {}, {}, None
    for name, *paths in zip(names, files["log"], files["snapshot"], files["run_file"], strict=True):
        results[name], records[name] = _run_one(args, effective, name, *paths, limits)
        if (results[name]["stop_reason"] or "").startswith("interrupted"):
            # Ctrl-C ends the command, not just this controller's run: report what ran.
            interrupted = results[name]["stop_reason"]
            break
    stopped = [name for name, m in results.items() if m["stopped"]]
    if plot is not None:
        with atomic_path(plot, force=args.force) as tmp:
            draw_closed_loop(records, tmp)
    if args.json:
        body = next(iter(results.values())) if len(results) == 1 else results
        print(json.dumps(body, allow_nan=False))
        for name in stopped:  # stdout is the JSON; say it where a person reads it too
            m = results[name]
            print(
                f"align-ctrl sim: the supervisor stopped the {name} run at t ="
                f" {fmt_or_na(m['stop_time_s'], '.3f')} s: {m['stop_reason']}",
                file=sys.stderr,
            )
    else:
        _print_text(args, config, effective, transport, results, plot, files)
    if interrupted:
        print(f"align-ctrl sim: {interrupted}; the runs not started were skipped", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_STOPPED if stopped else EXIT_OK
