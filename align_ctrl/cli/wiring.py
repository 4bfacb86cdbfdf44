"""Refuse to close the loop on a configuration its commissioning record contradicts (the loop
itself is assembled by :mod:`align_ctrl.assembly`)."""

from __future__ import annotations

from align_ctrl.assembly import Devices, simulated_arm
from align_ctrl.build import belief_R_base_sensor, belief_R_ee_wrist, sensor_convention
from align_ctrl.commissioning_record import check_against_record, load_record
from align_ctrl.config import AlignConfig, ConfigError
from align_ctrl.configure import valve_contact
from align_ctrl.probe import CommissioningError


def believed_mount(config: AlignConfig, devices: Devices):
    """The sensor's mounting ``config`` believes: the valve's in base axes, the wrist's in
    end_effector_link axes, None for the joint torques."""
    source = config.sensing.source
    if source == "valve":
        return belief_R_base_sensor(config, devices.R_base_sensor_nominal)
    return belief_R_ee_wrist(config) if source == "wrist" else None


def check_commissioning(config: AlignConfig, devices: Devices) -> None:
    """A ConfigError naming each mismatch with ``[commissioning] file`` and the fix, or the
    missing record of a real arm."""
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
    problems = check_against_record(config, contact, record, mount, path, convention)
    if problems:
        raise ConfigError(
            "run refuses to close the loop: the configuration contradicts the last"
            " commissioning:\n  " + "\n  ".join(problems)
        )
