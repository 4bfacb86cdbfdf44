"""``align-ctrl synth-run --out run.csv``: a simulated valve turn as a run file."""

from __future__ import annotations

import argparse
import math

from align_ctrl.cli.common import (
    UsageError,
    add_force_argument,
    atomic_path,
    check_seed,
    output_path,
)

DEFAULT_MISALIGNMENT = (0.0, 0.02)  # n2 varied as in the paper; 1.15° of tilt
# Limits of the command line (and sim.runfile.MAX_SAMPLES): more turns cannot be meant; a real
# F/T stream is at most a few kHz (Net F/T: 7 kHz).
MAX_TURNS = 10_000
MAX_RATE_HZ = 100_000.0


def add_parser(sub) -> None:
    cmd = sub.add_parser(
        "synth-run",
        help="write a simulated run file (contact model + Mini40-like sensor noise)",
        description=(
            "Turn the valve of the two-spring contact model at constant speed and write what"
            " the gripper (θ), the F/T sensor under the valve (f_V, τ_V in {V}, with Mini40"
            " SI-20-1-like noise) and the robot kinematics (z_G) would record. The truth is"
            " written in the file's # preamble. Read it back with `align-ctrl analyze`."
        ),
    )
    cmd.add_argument("--out", required=True, help="run file to write (.csv)")
    which = cmd.add_mutually_exclusive_group()
    which.add_argument(
        "--misalignment",
        type=float,
        nargs=2,
        metavar=("N1", "N2"),
        help=f"misalignment n of eq. (2), dimensionless (default {DEFAULT_MISALIGNMENT[0]:g}"
        f" {DEFAULT_MISALIGNMENT[1]:g})",
    )
    which.add_argument(
        "--misalignment-deg",
        type=float,
        nargs=2,
        metavar=("MAG", "DIR"),
        help="misalignment as tilt MAG and direction DIR (from x_V towards y_V), degrees",
    )
    cmd.add_argument("--turns", type=float, default=3.0, help="valve turns, signed (default 3)")
    cmd.add_argument(
        "--speed-rad-s",
        type=float,
        default=2.0 * math.pi / 10.0,
        help="valve speed, rad/s (default 2π/10: one turn per 10 s, as in the paper)",
    )
    cmd.add_argument("--rate-hz", type=float, default=500.0, help="sample rate, Hz (default 500)")
    cmd.add_argument("--seed", type=int, default=0, help="seed of the noise generator")
    cmd.add_argument(
        "--noise-scale", type=float, default=1.0, help="multiplies the F/T noise (0: noiseless)"
    )
    cmd.add_argument(
        "--theta0-deg", type=float, default=0.0, help="gripper angle θ at t = 0, degrees"
    )
    cmd.add_argument("--config", help="TOML configuration (default: embedded paper values)")
    add_force_argument(cmd, "the --out file")
    cmd.set_defaults(handler=run)


def _misalignment(args: argparse.Namespace) -> tuple[float, float]:
    if args.misalignment_deg is not None:
        magnitude_deg, direction_deg = args.misalignment_deg
        if not (math.isfinite(magnitude_deg) and 0.0 <= magnitude_deg < 60.0):
            raise UsageError(
                f"--misalignment-deg {magnitude_deg:g} …: the tilt must be in [0, 60) degrees"
            )
        if not math.isfinite(direction_deg):
            raise UsageError(f"--misalignment-deg … {direction_deg}: the direction must be finite")
        size, direction = math.tan(math.radians(magnitude_deg)), math.radians(direction_deg)
        return size * math.cos(direction), size * math.sin(direction)
    n1, n2 = args.misalignment if args.misalignment is not None else DEFAULT_MISALIGNMENT
    if not (math.isfinite(n1) and math.isfinite(n2)) or math.hypot(n1, n2) >= math.sqrt(3.0):
        raise UsageError(
            f"--misalignment {n1:g} {n2:g}: give finite values with |n| < 1.73 (60° of tilt)"
        )
    return n1, n2


def run(args: argparse.Namespace) -> int:
    from align_ctrl.config import load_config
    from align_ctrl.configure import valve_contact
    from align_ctrl.runfile import write_run
    from align_ctrl.sensing import reading_sign
    from sim.runfile import MAX_SAMPLES, MINI40_SI_20_1_NOISE, simulate_run

    n1, n2 = _misalignment(args)
    checks = (
        ("--turns", args.turns, 0 < abs(args.turns) <= MAX_TURNS, f"≠ 0, |turns| <= {MAX_TURNS}"),
        ("--speed-rad-s", args.speed_rad_s, args.speed_rad_s > 0.0, "> 0"),
        ("--rate-hz", args.rate_hz, 0.0 < args.rate_hz <= MAX_RATE_HZ, f"> 0, <= {MAX_RATE_HZ:g}"),
        ("--noise-scale", args.noise_scale, args.noise_scale >= 0.0, ">= 0"),
        ("--theta0-deg", args.theta0_deg, True, "finite"),
    )
    for flag, value, ok, wanted in checks:
        if not (ok and math.isfinite(value)):
            raise UsageError(f"{flag} {value:g}: must be a finite number {wanted}")
    check_seed(args.seed)
    samples = abs(args.turns) * 2.0 * math.pi / args.speed_rad_s * args.rate_hz
    if samples > MAX_SAMPLES:
        raise UsageError(
            f"--turns {args.turns:g} at --speed-rad-s {args.speed_rad_s:g} and --rate-hz"
            f" {args.rate_hz:g} is {samples:.3g} samples (more than {MAX_SAMPLES:,}); give"
            " fewer turns, a higher speed or a lower rate"
        )
    inputs = [("--config", args.config)]
    out = output_path(args.out, "--out", {".csv"}, force=args.force, inputs=inputs)
    config = load_config(args.config)
    sensor = config.world.sensor  # the recording is of the world's sensor: signed as it signs
    try:
        record = simulate_run(
            n1,
            n2,
            turns=args.turns,
            speed_rad_s=args.speed_rad_s,
            rate_hz=args.rate_hz,
            noise=MINI40_SI_20_1_NOISE.scaled(args.noise_scale),
            seed=args.seed,
            model=valve_contact(config.contact),
            theta0=math.radians(args.theta0_deg),
            sign=reading_sign(sensor.reports, not sensor.flipped),
        )
    except ValueError as error:
        raise UsageError(str(error)) from None
    with atomic_path(out, force=args.force) as tmp:
        write_run(tmp, record)
    print(
        f"wrote {out}: {record.samples} samples, {args.turns:g} turns at {args.speed_rad_s:g}"
        f" rad/s, n = ({n1:+.6f}, {n2:+.6f})"
    )
    return 0
