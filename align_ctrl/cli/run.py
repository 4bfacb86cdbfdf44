"""``align-ctrl run --config FILE``: the closed loop on the drivers the configuration names, in
real time under the supervisor, deadline rules and watchdog of ``[runner]``; ``--dry-run``
streams and checks without ever entering servoing. The summary's figures are taken at the end
of the turn and at rest (:class:`align_ctrl.metrics.TurnMoments`)."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import threading

from align_ctrl.assembly import assemble, open_devices, simulated_arm
from align_ctrl.cli.commission import check_commissioning, preflight
from align_ctrl.cli.common import (
    EXIT_CODES_HELP,
    EXIT_OK,
    EXIT_STOPPED,
    UsageError,
    add_config_arguments,
    add_force_argument,
    atomic_path,
    load_effective,
    output_path,
)
from align_ctrl.config import MODES
from align_ctrl.deadlines import runner_settings
from align_ctrl.metrics import TurnMoments, fmt_or_na, timing_line
from align_ctrl.realtime import limit_numerical_threads


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run the closed loop on the configured drivers (real time, supervised)",
        description=(
            "Run the self-aligning turn on the arm and F/T sensor named in [hardware] of the "
            "configuration, at [runner].rate_hz on absolute deadlines, under the safety "
            "supervisor ([supervisor]) and the deadline rules of [runner]; every fault, "
            "SIGINT and SIGTERM end in a smooth Ruckig stop with its reason, and a watchdog "
            "takes the arm out of servoing if the loop hangs ([runner] watchdog_s). With the "
            "defaults (sim drivers) this is `align-ctrl sim` paced by the wall clock."
        ),
        epilog=EXIT_CODES_HELP,
    )
    add_config_arguments(p, "the drivers, the controller (and the world, with sim drivers)")
    p.add_argument("--dry-run", action="store_true", help="stream and check, never move")
    p.add_argument("--dry-run-s", type=float, default=2.0, help="seconds of streaming in a dry run")
    p.add_argument("--controller", choices=MODES, help="controller.mode (default: the config's)")
    p.add_argument("--lockstep", action="store_true", help="sim only: as fast as possible")
    p.add_argument("--seed", type=int, help="world.seed: sim only, noise seed")
    p.add_argument("--log", help="write every tick to an MCAP file (flushed every 100 ms)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_force_argument(p, "the --log file")
    p.set_defaults(handler=run)


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM outside the loop as Ctrl-C, so that the devices are closed in order (the arm
    deactivated) instead of the process dying with the arm servoing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(number, frame):
        raise KeyboardInterrupt("SIGTERM")  # the loop names it so in lockstep

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def open_run_log(stack: contextlib.ExitStack, path, config, controller: str, force: bool):
    """The run log of ``--log``, closed by ``stack``: a new file is written in place (a crash
    keeps it), one that replaces an old file is renamed over it once complete."""
    from align_ctrl.runlog import open_closed_loop_log

    tmp = stack.enter_context(atomic_path(path, force=force, in_place_if_new=True))
    dump = {"config": config.model_dump(mode="json"), "controller": controller}
    log = open_closed_loop_log(tmp, config=dump)
    stack.callback(log.close)
    return log


def _flag_keys(args: argparse.Namespace) -> dict:
    flags = {
        "controller.mode": ("--controller", args.controller),
        "world.seed": ("--seed", args.seed),
    }
    return {key: flag for key, flag in flags.items() if flag[1] is not None}


@_sigterm_as_interrupt()
def run(args: argparse.Namespace) -> int:
    # --log before anything else: exists without --force, the --config file itself, or an
    # unwritable folder is a clean error before the configuration's devices are touched.
    inputs = [("--config", args.config)]
    log_path = None
    if args.log:
        log_path = output_path(args.log, "--log", {".mcap"}, force=args.force, inputs=inputs)
    effective = load_effective(args, lambda base: _flag_keys(args))
    config = effective.config
    if args.dry_run and not (math.isfinite(args.dry_run_s) and 0 < args.dry_run_s <= 600):
        raise UsageError(f"--dry-run-s {args.dry_run_s}: give seconds in (0, 600]")
    if args.lockstep and not simulated_arm(config):
        raise UsageError(
            f"--lockstep: only with a simulated arm such as hardware.arm = 'sim' (a real arm,"
            f" here {config.hardware.arm!r}, keeps time)"
        )
    if not args.lockstep:
        # Before the pipeline forks the estimator's refit worker, which inherits the limit.
        limit_numerical_threads()
    devices = open_devices(config)
    try:
        refused = None
        if not args.dry_run:  # a dry run streams and never moves
            check_commissioning(config, devices)
            # Before every turn: the sensing as the record found it (a few seconds in the grasp).
            refused = preflight(config, devices)
        if refused is None:
            result, loop, moments = _drive(args, config, devices, log_path)
    finally:
        devices.close()
    if refused is not None:
        code, message = refused
        if args.json:
            print(json.dumps(_summary(config, args, effective, refused=message)))
        print(f"align-ctrl run: {message}", file=sys.stderr)
        return code
    summary = _summary(config, args, effective, result, loop, moments)
    if args.json:
        print(json.dumps(summary, allow_nan=False, default=str))
        if summary["stopped"]:
            print(
                f"align-ctrl run: the supervisor stopped the run at {_at(summary)}:"
                f" {summary['stop_reason']}",
                file=sys.stderr,
            )
    else:
        _print(summary)
    return EXIT_OK if not summary["stopped"] else EXIT_STOPPED


def _drive(args: argparse.Namespace, config, devices, log_path):
    """The loop on the open devices, a dry run's stream or the turn: (result, loop, moments)."""
    with contextlib.ExitStack() as stack:
        devices.start_sensor()
        loop = assemble(config, devices)
        stack.callback(loop.close)
        move = not args.dry_run
        if move:
            turn = config.runner.turns * 2.0 * math.pi
            nominal = turn / abs(config.controller.turn_rate_rad_s)
            duration = config.runner.max_turn_time_factor * nominal
        else:
            turn, duration = None, args.dry_run_s
        clock = runner_settings(config, realtime=not args.lockstep)
        moments = TurnMoments(clock.dt, truth=getattr(devices.world, "truth", None))
        log = None
        if log_path is not None:
            log = open_run_log(stack, log_path, config, config.controller.mode, args.force)
        if move:
            loop.arm.start_servoing()
        result = loop.run(duration, clock, observers=[moments], log=log, move=move, turn_rad=turn)
    return result, loop, moments


def _summary(config, args, effective, result=None, loop=None, moments=None, refused=None):
    """The run's report (docs/closed_loop.md, "Reports"); ``refused``: the pre-flight's message."""
    ran = result is not None
    stopped = not ran or result.stop_reason is not None
    figures = moments.report() if ran else {}
    stats = getattr(loop.sensor, "stats", None) if ran else None
    counts = ("ticks", "control_ticks", "stop_ticks")
    return {
        "mode": "dry-run" if args.dry_run else "run",
        "arm": config.hardware.arm,
        "sensor": config.hardware.sensor,
        "sensor_emulated": config.hardware.emulate_sensor,
        "overrides": effective.describe_flags(),
        "stopped": stopped,
        "stop_reason": result.stop_reason if ran else refused,
        **({} if ran else {"stopped_in": "pre-flight"}),
        "stop_time_s": result.stop_time_s if ran and stopped else None,
        "turn_completed": None if args.dry_run else not stopped,
        **{key: getattr(result, key) if ran else None for key in counts},
        "timing": result.timing_report() if ran else None,
        **{key: getattr(result, key) if ran else None for key in ("realtime", "watchdog")},
        "end_of_turn": figures.get("end_of_turn"),
        "at_rest": figures.get("at_rest"),
        "sensor_stats": vars(stats) if stats is not None else None,
        "events": _events(result, loop.supervisor) if ran else [],
    }


def _events(result, supervisor) -> list[str]:
    """The loop's events and the supervisor's notices, in time order."""
    notices = [(result.since_start(t), "warning", text) for t, text in supervisor.notices]
    events = [(t if math.isfinite(t) else None, level, text) for t, level, text in result.events]
    if notices:
        events = sorted([*events, *notices], key=lambda e: -1e300 if e[0] is None else e[0])
    return [f"t = {_time(t)} s [{level}] {text}" for t, level, text in events]


def _time(t_s: float | None) -> str:
    return "?" if t_s is None else f"{t_s:.3f}"


def _at(s: dict) -> str:
    return "an unknown time" if s["stop_time_s"] is None else f"t = {s['stop_time_s']:.3f} s"


def _realtime_line(granted: dict) -> str:
    parts = [f"SCHED_FIFO {'yes' if granted.get('sched_fifo') else 'no'}"]
    parts.append(f"CPU {granted['cpu']}" if granted.get("cpu") is not None else "CPU not pinned")
    pools = (granted.get("numerical_threads") or {}).get("pools") or []
    if pools:
        limited = ", ".join(f"{p['library']} {p['threads_before']} → {p['threads']}" for p in pools)
        parts.append(f"BLAS/OpenMP threads {limited}")
    dog = granted.get("watchdog")
    if dog:
        where = "any CPU" if not dog.get("cpus") else "CPUs " + ",".join(map(str, dog["cpus"]))
        parts.append(f"watchdog {1e3 * dog['timeout_s']:g} ms on {where} ({dog['scheduler']})")
    return ", ".join(parts)


def _moment_line(name: str, m: dict | None) -> str:
    if m is None:
        return f"  {name}: no such tick"
    measured, truth = m["measured"], m["truth"]
    ready = " (ready)" if measured["estimate_ready"] else " (not ready)"
    line = (
        f"  {name} (t = {_time(m['t_s'])} s): measured lateral force"
        f" {fmt_or_na(measured['lateral_force_N'], '.3f')} N, estimate |n|"
        f" {fmt_or_na(measured['misalignment_estimate_deg'], '.4f')}°{ready}"
    )
    if truth is not None:
        line += (
            f"; sim truth: misalignment {fmt_or_na(truth['misalignment_deg'], '.4f')}°, lateral"
            f" force {fmt_or_na(truth['lateral_force_N'], '.3f')} N"
        )
    return line


def _print(s: dict) -> None:
    emulated = " (device emulator)" if s["sensor_emulated"] else ""
    print(f"{s['mode']}: arm {s['arm']}, sensor {s['sensor']}{emulated}")
    for line in s["overrides"]:
        print(f"  {line}")
    print(
        f"  {s['ticks']} ticks ({s['control_ticks']} control, {s['stop_ticks']} stopping),"
        f" {timing_line(s['timing'])}"
    )
    if s["realtime"]:
        print(f"  real time: {_realtime_line(s['realtime'])}")
    if s["mode"] == "dry-run":  # nothing moved: the moments are the stream's last ticks
        end, rest = "end of the dry run", "last tick"
    elif s["stopped"]:
        end, rest = "end of the run before the stop", "at rest after the stop"
    else:
        end, rest = "end of the turn", "at rest"
    print(_moment_line(end, s["end_of_turn"]))
    print(_moment_line(rest, s["at_rest"]))
    if s["sensor_stats"]:
        print("  sensor: " + ", ".join(f"{k} {v}" for k, v in s["sensor_stats"].items()))
    for event in s["events"]:
        print(f"  {event}")
    if s["stopped"]:
        print(f"  stopped by the supervisor at {_at(s)}: {s['stop_reason']}")
    else:
        print("  stop reason: none (completed)")
