"""``align-ctrl commission``: probe the tool and the grasp before the turn, in ``run``'s control
loop and supervisor (:mod:`align_ctrl.commissioning`), and write the JSON record ``run`` checks
the configuration against (:func:`check_commissioning`, :func:`preflight`)."""

from __future__ import annotations

import argparse
import json
import sys

from align_ctrl.assembly import Loop, open_devices, simulated_arm
from align_ctrl.build import (
    belief_R_base_sensor,
    belief_R_ee_wrist,
    build_sensing,
    build_supervisor,
    convention_sensor,
    sensor_convention,
)
from align_ctrl.cli.common import (
    EXIT_CODES_HELP,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_STOPPED,
    UsageError,
    add_config_arguments,
    add_force_argument,
    load_effective,
    output_path,
    write_atomic,
)
from align_ctrl.commissioning import identify, identify_free
from align_ctrl.commissioning_record import (
    MOUNT_KEYS,
    build_record,
    check_against_record,
    load_record,
    preflight_problems,
)
from align_ctrl.config import ConfigError
from align_ctrl.configure import pipeline_settings, probe_settings, robot_kinematics, valve_contact
from align_ctrl.deadlines import runner_settings
from align_ctrl.pipeline import ruckig_smoother
from align_ctrl.probe import (
    CommissioningError,
    ProbeRun,
    free_targets,
    grasp_targets,
    preflight_poses,
)
from align_ctrl.sensing import ToolLoad


def add_parser(sub) -> None:
    p = sub.add_parser(
        "commission",
        help="probe the tool and the grasp; identify the sensing's frame, K, tool load, offsets",
        description=(
            "Before the first turn on a set-up. The free phase (wrist and joint sensing) moves"
            " the wrist through a few poses with nothing touching the tool and identifies the"
            " tool load (and, from the joint torques, their offsets). The grasp phase holds the"
            " grasp, shifts the gripper by ±[commissioning] shift_m along x, y, z and tilts it"
            " by ±tilt_deg about x and y, and fits the spring model's prediction to the contact"
            " wrench: it identifies the sensor's frame (a rotated sensor gives the mounting to"
            " set; a flipped one, which no mounting can express, is refused) and the torque"
            " scale K. Writes the record that `run` checks the configuration against. In a"
            " simulated world the world opens the gripper for the free phase; on a robot run"
            " --phase free with the gripper open and clear of everything, then --phase grasp."
            " Exit 0: the configuration agrees; 1: it does not (the findings say what to set);"
            " 3: the supervisor stopped the probe (nothing is written)."
        ),
        epilog=EXIT_CODES_HELP,
    )
    add_config_arguments(p, "the drivers, the beliefs (and the world, with sim drivers)")
    p.add_argument("--out", help="the record to write (.json; default: [commissioning] file)")
    phases = (
        "all (simulation: both; the joints' free phase first, the wrist's grasp phase first),"
        " free (the tool touches nothing) or grasp"
    )
    p.add_argument("--phase", choices=("all", "free", "grasp"), default="all", help=phases)
    p.add_argument("--json", action="store_true", help="print the record as JSON")
    add_force_argument(p, "the record")
    p.set_defaults(handler=run)


def _free_config(config, free):
    """The configuration with the free phase's tool load and joint offsets (for the grasp)."""
    keys = {}
    if free.tool_mass_kg is not None:
        keys["sensing.tool_mass_kg"] = free.tool_mass_kg
        keys["sensing.tool_com_m"] = list(free.tool_com_m)
    if free.joint_offsets_Nm is not None:
        keys["sensing.joint_torque_offsets_Nm"] = list(free.joint_offsets_Nm)
    return config.overlay(keys)


class _ProbeStopped(Exception):
    """The supervisor stopped a probe; ``args``: (phase, reason)."""


class _Probes:
    """The probes of one command on ``devices``, judged against ``config``'s beliefs; each runs
    as the tick of :mod:`align_ctrl.assembly`'s loop under the supervisor."""

    def __init__(self, config, devices=None) -> None:
        self.config, self.devices = config, devices
        self.settings, self.kinematics = probe_settings(config), robot_kinematics(config)
        self.runner = runner_settings(config, realtime=not simulated_arm(config))

    def _run(self, phase, arm, sensor, R_sensing, q0, targets, move_s, timing=None):
        """The ProbeRun through ``targets`` once run (``timing``: (settle_s, hold_s)) or a stop."""
        config, kin, c = self.config, self.kinematics, self.config.commissioning
        smoother = ruckig_smoother(kin, pipeline_settings(config))
        settle_s, hold_s = timing or (c.settle_s, c.hold_s)
        probe = ProbeRun(kin, q0, R_sensing, targets, move_s, settle_s, hold_s, smoother)
        supervisor = build_supervisor(config, probe, sensor.describe)
        arm.start_servoing()
        loop = Loop(self.devices, arm, sensor, probe, supervisor)
        result = loop.run(probe.duration_s, self.runner, move=True)
        if result.stop_reason is not None:
            raise _ProbeStopped(phase, result.stop_reason)
        return probe

    def free(self, current, q0, phase_flag: str):
        """The free probe through ``current`` (the world opens its gripper for it)."""
        devices, s = self.devices, current.sensing
        set_grasp = getattr(devices.world, "set_grasp", None)
        if devices.world is not None and set_grasp is None:
            raise UsageError(
                f"--phase {phase_flag}: the {current.world.engine} world cannot open its gripper."
                " Fix: world.engine = 'mujoco', or --phase grasp"
            )
        arm, adapter, R_sensing = build_sensing(
            current, devices.arm, devices.sensor, devices.R_base_sensor_nominal
        )
        # The wrist's readings as they are (the controller's sign): the tool load is fitted to them.
        loop_sensor = convention_sensor(current, devices.sensor) if s.source == "wrist" else adapter
        try:
            targets = free_targets(self.kinematics, q0, self.settings)
        except CommissioningError as error:
            raise UsageError(str(error)) from None
        set_grasp = set_grasp or (lambda closed: None)  # a robot: the operator opened it
        set_grasp(False)
        try:
            move_s = self.settings.free_move_s
            probe = self._run("free", arm, loop_sensor, R_sensing, q0, targets, move_s)
        finally:
            set_grasp(True)
        load = ToolLoad(s.tool_mass_kg, tuple(s.tool_com_m), tuple(s.gravity_m_s2))
        return identify_free(probe, s.source, load, belief_R_ee_wrist(current))

    def grasp(self, current, q0, preflight: bool = False):
        """The grasp probe through ``current`` (``preflight``: ``run``'s reduced one)."""
        config, devices, kin, settings = self.config, self.devices, self.kinematics, self.settings
        believed, mount, R_base_ee = config.sensing.source, believed_mount(config, devices), None
        if believed == "wrist":  # the believed mounting in base axes
            R_base_ee = kin.frame_pose(q0, "end_effector_link").rotation.copy()
            mount = R_base_ee @ mount
        arm, sensor, R_sensing = build_sensing(
            current, devices.arm, devices.sensor, devices.R_base_sensor_nominal
        )
        poses, timing, phase = None, None, "grasp"
        if preflight:
            poses = preflight_poses(R_sensing.T @ kin.tool_pose(q0).rotation[:, 0])
            timing = (settings.preflight_settle_s, settings.preflight_hold_s)
            phase = "pre-flight"
        try:
            targets = grasp_targets(kin, q0, R_sensing, settings, poses)
        except CommissioningError as error:
            raise UsageError(str(error)) from None
        probe = self._run(phase, arm, sensor, R_sensing, q0, targets, settings.move_s, timing)
        source = current.sensing.source
        convention = None if source == "joints" else sensor_convention(config)
        contact, key = valve_contact(config.contact), MOUNT_KEYS.get(believed)
        return identify(probe, source, contact, mount, key, R_base_ee, convention)


def believed_mount(config, devices):
    """The mounting ``config`` believes (valve: in base axes; wrist: end_effector_link's)."""
    source = config.sensing.source
    if source == "valve":
        return belief_R_base_sensor(config, devices.R_base_sensor_nominal)
    return belief_R_ee_wrist(config) if source == "wrist" else None


def check_commissioning(config, devices) -> None:
    """``run``'s check before the loop: a ConfigError naming each mismatch with ``[commissioning]
    file`` and the fix, or the missing record of a real arm."""
    path = config.commissioning.file
    if path is None:
        if simulated_arm(config):
            return
        raise ConfigError(
            "commissioning.file is not set: a real arm closes the loop only on a configuration"
            " checked against a commissioning record. Fix: align-ctrl commission --config FILE"
            " --out commissioning.json, then set commissioning.file = 'commissioning.json'"
        )
    try:
        record = load_record(path)
    except CommissioningError as error:
        raise ConfigError(str(error)) from None
    mount = believed_mount(config, devices)
    convention = None if mount is None else sensor_convention(config)
    contact = valve_contact(config.contact)
    if problems := check_against_record(config, contact, record, mount, path, convention):
        raise ConfigError(
            "run refuses to close the loop: the configuration contradicts the last"
            " commissioning:\n  " + "\n  ".join(problems)
        )


def preflight(config, devices) -> tuple[int, str] | None:
    """``run``'s check before every turn: the reduced grasp probe against ``[commissioning]
    file``'s record. None when nothing changed, else ``(exit code, message)``: EXIT_FAILED
    naming what changed and the fix, or EXIT_STOPPED when the supervisor stopped the probe."""
    path = config.commissioning.file
    if path is None:
        return None
    record = load_record(path)
    if record.get("grasp") is None:
        return None  # a record of the free phase only: no grasp to compare with
    probes = _Probes(config, devices)
    devices.start_sensor()
    try:
        found = probes.grasp(config, devices.arm.read().q, preflight=True)
    except _ProbeStopped as stop:
        return EXIT_STOPPED, f"the supervisor stopped the pre-flight probe: {stop.args[1]}"
    except CommissioningError as error:
        return EXIT_FAILED, f"the pre-flight probe: {error}"
    if not (problems := preflight_problems(found, record, config.commissioning, str(path))):
        return None
    return EXIT_FAILED, (
        "run refuses to turn: the pre-flight probe found the sensing changed:\n  "
        + "\n  ".join(problems)
    )


def run(args: argparse.Namespace) -> int:
    config = load_effective(args).config
    target = args.out or config.commissioning.file
    if target is None:
        raise UsageError("--out: give the record's file (.json), or set commissioning.file")
    flag = "--out" if args.out else "commissioning.file"
    out = output_path(target, flag, {".json"}, force=args.force, inputs=[("--config", args.config)])
    phases = _phases(args.phase, config)
    probes = _Probes(config)
    probes.devices = devices = open_devices(config)
    free = grasp = None
    try:
        devices.start_sensor()
        for phase in phases:
            current = config if free is None else _free_config(config, free)
            wrist_found = grasp is not None and grasp.mount_rpy_deg is not None
            if wrist_found and grasp.mount_key == MOUNT_KEYS["wrist"]:
                current = current.overlay({grasp.mount_key: list(grasp.mount_rpy_deg)})
            q0 = devices.arm.read().q
            if phase == "free":
                free = probes.free(current, q0, args.phase)
            else:
                grasp = probes.grasp(current, q0)
    except _ProbeStopped as stop:
        stopped = "the supervisor stopped the {} probe: {}".format(*stop.args)
        print(f"align-ctrl commission: {stopped}; nothing was written", file=sys.stderr)
        return EXIT_STOPPED
    except CommissioningError as error:
        print(f"align-ctrl commission: {error}; nothing was written", file=sys.stderr)
        return EXIT_FAILED
    finally:
        devices.close()
    record = build_record(config.sensing.source, grasp, free, probes.settings, config.sensing)
    write_atomic(out, json.dumps(record, indent=2, allow_nan=False) + "\n", force=args.force)
    if args.json:
        print(json.dumps(record, allow_nan=False))
    else:
        _print(record, out)
    return EXIT_OK if not record["findings"] else EXIT_FAILED


def _phases(phase: str, config) -> list[str]:
    """The phases ``--phase`` asks for, in their order; one that cannot run is refused."""
    source = config.sensing.source
    free_wanted = phase in ("all", "free") and source != "valve"
    if phase == "free" and source == "valve":
        raise UsageError(
            "--phase free: the valve sensor carries no tool, there is nothing to identify free"
            " (the free phase is for sensing.source = 'wrist' or 'joints')"
        )
    if phase == "all" and free_wanted and not simulated_arm(config):
        raise UsageError(
            "--phase all: on a robot the gripper cannot be opened for you. Fix: --phase free"
            " with the gripper open and clear of everything, then --phase grasp in the grasp"
        )
    # The joints' offsets first (the grasp phase then measures the contact without them); the
    # wrist's frame first (the free phase's tool-load fit turns gravity into the sensor's axes
    # by that frame, so a frame error scales the mass found by its cosine).
    order = ["free", "grasp"] if source == "joints" else ["grasp", "free"]
    return [p for p in order if phase in ("all", p) and (p == "grasp" or free_wanted)]


def _print(record: dict, out) -> None:
    print(f"commissioning ({record['source']} sensing) written to {out}")
    free, grasp = record["free"], record["grasp"]
    if free is not None and free["tool_mass_kg"] is not None:
        com = ", ".join(f"{1e3 * v:.2f}" for v in free["tool_com_m"])
        print(
            f"  tool load (from the {free['from']}): {free['tool_mass_kg']:.4f} ±"
            f" {free['tool_mass_std_kg']:.4f} kg at ({com}) mm in end_effector_link"
        )
    if free is not None and free["joint_offsets_Nm"] is not None:
        shown = ", ".join(f"{v:+.3f}" for v in free["joint_offsets_Nm"])
        print(f"  joint torque offsets: ({shown}) N·m")
    if grasp is not None:
        rpy, b = grasp["mount_rpy_deg"], grasp["believed"]
        shown = "" if rpy is None else ", ".join(f"{v:.3f}" for v in rpy)
        found = "" if rpy is None else f"; mounting found {grasp['mount_key']} = [{shown}]"
        kind = "MIRRORED" if grasp["mirrored"] else "a rotation"
        print(f"  frame: {kind}, {grasp['frame_angle_deg']:.3f}° from the belief{found}")
        K, k = grasp["K_Nm_per_rad"], grasp["k_N_per_m"]
        print(
            f"  K = {K:.4g} N·m/rad ({K / b['K_Nm_per_rad']:.4f} × believed), k = {k:.4g} N/m"
            f" ({k / b['k_N_per_m']:.4f} × believed), fit residual {grasp['fit_residual']:.3g}"
        )
    for note in record["notes"]:
        print(f"  NOTE: {note}")
    for finding in record["findings"]:
        print(f"  DISAGREES: {finding}")
    if record["findings"]:
        print("  run refuses this configuration until it agrees with the record")
    else:
        print("  the configuration agrees with what was found")
