"""``align-ctrl sim``: the main job — a closed-loop self-aligning turn on the spring-model plant."""

from __future__ import annotations

import argparse
import json
import math

from align_ctrl.cli.common import UsageError, output_path

CHOICES = ("estimator", "admittance", "open-loop", "all")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sim",
        help="closed-loop self-aligning valve turn on the simulated plant (the main job)",
        description=(
            "Turn the valve with the QP admittance controller while it tilts toward the axis "
            "estimated from the reaction torques and shifts to cancel the lateral force. "
            "Plant: compliant Gen3 (true kinematics = nominal + Table II), two contact "
            "springs, valve bearing, Mini40-like F/T sensor. `--controller all` runs the "
            "open-loop and torque-admittance baselines in the same run."
        ),
    )
    p.add_argument("--misalignment-deg", type=float, default=5.0, help="initial tilt, deg")
    p.add_argument("--misalignment-direction-deg", type=float, default=0.0, help="deg")
    p.add_argument(
        "--offset-mm",
        type=float,
        nargs=3,
        default=(5.0, 0.0, 0.0),
        metavar=("X", "Y", "Z"),
        help="gripper centre in the valve frame, mm",
    )
    p.add_argument("--turns", type=float, default=1.0, help="valve turns (10 s each)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--controller", choices=CHOICES, default="estimator")
    p.add_argument(
        "--torque-bias-nm",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "Z"),
        help="untared sensor torque bias, N·m",
    )
    p.add_argument(
        "--sensor-yaw-error-deg",
        type=float,
        default=0.0,
        help="error of the assumed sensor mounting about the valve axis, deg",
    )
    p.add_argument(
        "--k-factor",
        type=float,
        default=1.0,
        help="controller's belief of the contact stiffness / truth",
    )
    p.add_argument(
        "--calibration",
        choices=("exact", "nominal"),
        default="exact",
        help="controller's kinematic model: the true calibration or nominal",
    )
    p.add_argument("--latency-ms", type=float, default=0.0, help="F/T sensor latency, ms")
    p.add_argument(
        "--admittance-gain",
        type=float,
        default=0.02,
        help="baseline: tilt rate per filtered torque, rad/s per N·m (0.02: best of a grid)",
    )
    p.add_argument(
        "--config",
        help="TOML configuration: controller, loop estimator, supervisor (default: embedded)",
    )
    p.add_argument(
        "--sensor",
        choices=("sim", "netft-udp", "netft-can"),
        default="sim",
        help="how the F/T samples reach the loop: in process, or through the Net F/T device "
        "emulator and the real driver (loopback UDP / python-can virtual bus)",
    )
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--plot", help="write misalignment/force/torque plots (.png, .pdf, .svg)")
    p.add_argument("--log", help="write every tick to an MCAP file (opens in Foxglove)")
    p.set_defaults(handler=run)


def _summary(name: str, m: dict) -> str:
    def fmt(value, spec):
        return "n/a" if value is None else format(value, spec)

    return (
        f"{name:>10}: misalignment {fmt(m['misalignment_initial_deg'], '.3f')}° →"
        f" {fmt(m['misalignment_final_deg'], '.4f')}°, lateral force"
        f" {fmt(m['lateral_force_final_N'], '.3f')} N, |τ_xy| rms first/last half turn"
        f" {fmt(m['torque_rms_first_half_turn_Nm'], '.3f')}/"
        f"{fmt(m['torque_rms_last_half_turn_Nm'], '.4f')} N·m, peak"
        f" {fmt(m['peak_torque_Nm'], '.3f')} N·m, converged (0.1°) at"
        f" {fmt(m['convergence_time_s'], '.2f')} s, limit violations"
        f" {m['joint_limit_violations']}, {m['ticks']} ticks in {m['wall_s']:.1f} s"
    )


def run(args: argparse.Namespace) -> int:
    from align_ctrl.config import load_config
    from align_ctrl.kinematics import Gen3Kinematics
    from align_ctrl.metrics import closed_loop_metrics, draw_closed_loop
    from align_ctrl.runlog import open_closed_loop_log
    from sim.closed_loop import Scenario, in_process_sensor, run_closed_loop, to_record

    # The controller's tuning, the loop's estimator settings and the supervisor come from the
    # configuration; the plant (the world) is the paper's set-up, changed by the flags below.
    config = load_config(args.config)
    if not (math.isfinite(args.turns) and 0 < args.turns <= 20):
        raise UsageError(f"--turns {args.turns}: give a number of turns in (0, 20]")
    if not (0 <= args.misalignment_deg <= 15):
        raise UsageError(f"--misalignment-deg {args.misalignment_deg}: use 0 to 15 degrees")
    if not (args.k_factor > 0):
        raise UsageError(f"--k-factor {args.k_factor}: must be > 0")
    if args.latency_ms < 0:
        raise UsageError(f"--latency-ms {args.latency_ms}: must be >= 0")
    plot = output_path(args.plot, "--plot", {".png", ".pdf", ".svg"}) if args.plot else None
    log_path = output_path(args.log, "--log", {".mcap"}) if args.log else None

    scenario = Scenario(
        misalignment_deg=args.misalignment_deg,
        direction_deg=args.misalignment_direction_deg,
        offset_m=tuple(v * 1e-3 for v in args.offset_mm),
        turns=args.turns,
        seed=args.seed,
        torque_bias_Nm=tuple(args.torque_bias_nm),
        sensor_yaw_error_deg=args.sensor_yaw_error_deg,
        controller_k_factor=args.k_factor,
        controller_calibration=args.calibration,
        latency_s=args.latency_ms * 1e-3,
    )
    names = (
        ("estimator", "admittance", "open-loop") if args.controller == "all" else (args.controller,)
    )
    if args.sensor == "sim":
        sensor_factory = in_process_sensor
    else:
        from sim.emulated import can_emulated_sensor, udp_emulated_sensor

        maker = udp_emulated_sensor if args.sensor == "netft-udp" else can_emulated_sensor
        sensor_factory = maker()
    limits = Gen3Kinematics()
    results, records = {}, {}
    for name in names:
        log = None
        if log_path is not None:
            path = (
                log_path
                if len(names) == 1
                else log_path.with_name(f"{log_path.stem}-{name}{log_path.suffix}")
            )
            log = open_closed_loop_log(
                path, config={"scenario": vars(scenario), "controller": name}
            )
        try:
            outcome = run_closed_loop(
                scenario,
                name,
                controller_settings=config.controller.to_settings(),
                estimator_settings=config.loop_estimator_settings(),
                admittance_gain=args.admittance_gain,
                log=log,
                sensor_factory=sensor_factory,
                supervisor_settings=config.supervisor.to_settings(),
            )
        finally:
            if log is not None:
                log.close()
        record = to_record(outcome, limits.lower_limits, limits.upper_limits)
        metrics = closed_loop_metrics(record, name, wall_s=outcome.wall_s)
        metrics["events"] = outcome.events
        results[name], records[name] = metrics, record
    if plot is not None:
        draw_closed_loop(records, plot)
    if args.json:
        body = results[names[0]] if len(names) == 1 else results
        print(json.dumps(body, allow_nan=False))
    else:
        print(
            f"closed-loop turn: {args.misalignment_deg}° at {args.misalignment_direction_deg}°,"
            f" offset {tuple(args.offset_mm)} mm, {args.turns} turn(s), seed {args.seed},"
            f" F/T via {args.sensor}"
        )
        for name in names:
            print(_summary(name, results[name]))
            for event in results[name]["events"][:3]:
                print(f"{'':>12}{event}")
        if plot is not None:
            print(f"wrote {plot}")
        if log_path is not None:
            print(f"wrote run log(s) next to {log_path}")
    return 0
