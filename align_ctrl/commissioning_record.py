"""The commissioning record (JSON: what was found, not the beliefs it was measured with) and
what ``run`` checks against it, each finding naming the key, the value found and the fix."""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.constants import SENSOR_REPORTS
from align_ctrl.probe import CommissioningError, ProbeSettings

RECORD_SCHEMA = "align-ctrl/commissioning/2"
# The configuration key of each sensor's mounting (the joint torques have none).
MOUNT_KEYS = {"valve": "hardware.sensor_rpy_deg", "wrist": "sensing.wrist_sensor_rpy_deg"}
CONVENTION_KEYS = ("reports", "tool_side")  # what the record keeps of a sensor's convention


@dataclass(frozen=True)
class CommissioningResult:
    """What the grasp probe found (base axes): ``T_base`` from the predicted to the measured
    wrench change, its angle (rad), whether it mirrors, the found mounting (None for the joints
    and a mirror), k and K as measured and believed, and the fit's relative residual."""

    source: str
    T_base: NDArray[np.float64]
    angle_rad: float
    mirrored: bool
    mount_rpy_deg: tuple[float, float, float] | None
    mount_key: str | None
    k_found_N_per_m: float
    K_found_Nm_per_rad: float
    k_believed_N_per_m: float
    K_believed_Nm_per_rad: float
    fit_residual: float
    poses: list[dict[str, Any]]
    convention: dict[str, Any] | None = None  # how the sensor was believed to report

    def verdict(self, settings: ProbeSettings) -> list[str]:
        """The findings that disagree with the beliefs the probe ran with (empty: all agree)."""
        problems = []
        if self.mirrored:
            problems.append(_mirror_message(self.source, self.convention))
        elif self.angle_rad > settings.frame_tolerance_rad and self.mount_key is not None:
            problems.append(
                f"the sensor's frame is {math.degrees(self.angle_rad):.2f}° from the believed"
                f" {self.mount_key}. Fix: {self.mount_key} = [{_listed(self.mount_rpy_deg)}]"
            )
        ratio = self.K_found_Nm_per_rad / self.K_believed_Nm_per_rad
        if abs(ratio - 1.0) > settings.stiffness_tolerance:
            problems.append(
                f"K = {self.K_found_Nm_per_rad:.4g} N·m/rad measured, {ratio:.3f} × the"
                f" {self.K_believed_Nm_per_rad:.4g} N·m/rad believed (contact.k ="
                f" {self.k_believed_N_per_m:.6g} N/m). Fix: contact.k ="
                f" {self.k_believed_N_per_m * ratio:.6g}"
            )
        return problems

    def notes(self, settings: ProbeSettings) -> list[str]:
        """What no key sets: the joint torques' wrench turned from the prediction (a diagnosis)."""
        within = self.angle_rad <= settings.frame_tolerance_rad
        if self.mount_key is not None or self.mirrored or within:
            return []
        return [
            f"the joint torques' wrench is turned {math.degrees(self.angle_rad):.2f}° from the"
            " kinematics' prediction: the joint offsets or the tool load are off (commission"
            " with the free phase), or the arm model or the torques' order or sign is wrong."
            " Check [sensing], [robot] and the arm driver's torque sign"
        ]

    def section(self) -> dict[str, Any]:
        """The record's ``grasp`` section (units in the names)."""
        return {
            "mirrored": self.mirrored,
            "frame_angle_deg": math.degrees(self.angle_rad),
            "mount_key": self.mount_key,
            "mount_rpy_deg": None if self.mount_rpy_deg is None else list(self.mount_rpy_deg),
            "T_base": self.T_base.tolist(),
            "k_N_per_m": self.k_found_N_per_m,
            "K_Nm_per_rad": self.K_found_Nm_per_rad,
            "believed": {
                "k_N_per_m": self.k_believed_N_per_m,
                "K_Nm_per_rad": self.K_believed_Nm_per_rad,
            },
            "fit_residual": self.fit_residual,
            "convention": self.convention and {k: self.convention[k] for k in CONVENTION_KEYS},
            "poses": _pose_rows(self.poses),
        }


# The record's name of each array of a probe's pose row (units in the names).
_POSE_ARRAYS = {
    "wrench_sensing": "wrench_sensing",
    "wrench_std_error": "wrench_std_error",
    "q_rad": "q",
    "tau_Nm": "tau",
}


def _pose_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    arrays = _POSE_ARRAYS.items()
    return [
        {"pose": row["pose"].name, "samples": row["samples"]}
        | {name: row[key].tolist() for name, key in arrays}
        for row in rows
    ]


@dataclass(frozen=True)
class FreeResult:
    """What the free probe found, with standard errors: the tool load (wrist: kg, m in
    end_effector_link) or the joint offsets (joints: N·m); None where not measured.
    ``residual``: the wrist fit's force residual (N) or the joints' largest spread (N·m)."""

    source: str
    tool_mass_kg: float | None
    tool_mass_std_kg: float | None
    tool_com_m: tuple[float, float, float] | None
    tool_com_std_m: tuple[float, float, float] | None
    joint_offsets_Nm: tuple[float, ...] | None
    joint_offsets_std_Nm: tuple[float, ...] | None
    residual: float
    poses: list[dict[str, Any]]

    def section(self) -> dict[str, Any]:
        """The record's ``free`` section."""
        found = {f.name: getattr(self, f.name) for f in fields(self)}
        del found["source"], found["poses"]  # written as "from" and as rows
        return {"from": self.source, **found, "poses": _pose_rows(self.poses)}


def _free_problems(free: dict[str, Any], sensing: Any, settings: Any, head: str) -> list[str]:
    """``[sensing]``'s tool load and joint offsets against a ``free`` section of the record."""
    problems = []
    prefix = f"{head} found: " if head else ""
    mass = free["tool_mass_kg"]
    if mass is not None and abs(sensing.tool_mass_kg - mass) > settings.tool_mass_tolerance * mass:
        problems.append(
            f"{prefix}sensing.tool_mass_kg = {sensing.tool_mass_kg:g} kg, the tool weighs"
            f" {mass:.4f} kg (tolerance ±{100 * settings.tool_mass_tolerance:g} %). Fix:"
            f" sensing.tool_mass_kg = {mass:.4f}"
        )
    com = np.asarray(free["tool_com_m"] or np.nan, dtype=float)
    apart = float(np.linalg.norm(np.asarray(sensing.tool_com_m, dtype=float) - com))
    if free["tool_com_m"] is not None and apart > settings.tool_com_tolerance_m:
        problems.append(
            f"{prefix}sensing.tool_com_m is {1e3 * apart:.1f} mm from the tool's centre of mass"
            f" (tolerance {1e3 * settings.tool_com_tolerance_m:g} mm). Fix: sensing.tool_com_m ="
            f" [{_listed(com, '.4f')}]"
        )
    offsets = free.get("joint_offsets_Nm")
    if offsets is not None:
        believed = np.asarray(sensing.joint_torque_offsets_Nm, dtype=float)
        worst = float(np.max(np.abs(believed - np.asarray(offsets, dtype=float))))
        if worst > settings.joint_offset_tolerance_Nm:
            problems.append(
                f"{prefix}sensing.joint_torque_offsets_Nm is up to {worst:.3f} N·m from the"
                f" offsets measured (tolerance {settings.joint_offset_tolerance_Nm:g} N·m). Fix:"
                f" sensing.joint_torque_offsets_Nm = [{_listed(offsets)}]"
            )
    return problems


def _mirror_message(source: str, convention: dict[str, Any] | None) -> str:
    """A reading of the opposite sign: what the configuration says, and each way out."""
    if convention is None:  # the joint torques: no sensor to turn over
        return (
            "the contact wrench is mirrored (det T = −1): a joint's torque sign or order is"
            " wrong. Fix: the arm driver's torque sign (docs/kortex.md), then commission again"
        )
    c = convention
    other_side = dict(valve="ground", ground="valve", gripper="bracelet", bracelet="gripper")
    other_reports = dict(zip(SENSOR_REPORTS, reversed(SENSOR_REPORTS), strict=True))
    return (
        "the sensor's samples have the opposite sign of the convention configured for it"
        f" ({c['reports_key']} = {c['reports']!r}, {c['tool_side_key']} = {c['tool_side']!r};"
        " det T = −1), which no mounting rotation can express: the estimator would tilt the"
        " wrong way. Fix, whichever is true: the sensor is mounted the other way up from"
        f" what {c['tool_side_key']} says — its tool side (ATI: the tool adapter plate) faces"
        f" the {other_side[c['tool_side']]}: turn it over, or set {c['tool_side_key']} ="
        f" {other_side[c['tool_side']]!r} with its upturned frame in"
        f" {MOUNT_KEYS.get(source, 'its mounting key')}; or its driver does not report ATI's"
        f" convention: set {c['reports_key']} = {other_reports[c['reports']]!r}; or one axis's"
        " sign is swapped in its calibration. Then commission again"
    )


def preflight_problems(result: CommissioningResult, record, tolerances, path: str) -> list[str]:
    """What the pre-flight probe found changed since the ``record`` (a mirror, the frame, K;
    ``tolerances``: ``[commissioning]``), each with the fix; empty: unchanged."""
    head = f"since the commissioning of {record.get('created_utc', '?')} ({path})"
    fix = "Fix: commission again (align-ctrl commission --config FILE --out RECORD)"
    grasp = record.get("grasp") or {}
    problems = []
    if result.mirrored:
        mirror = _mirror_message(result.source, result.convention)
        problems.append(f"the sensor reads mirrored now, {head}: {mirror}")
    recorded = grasp.get("mount_rpy_deg")
    if not result.mirrored and recorded is not None and result.mount_rpy_deg is not None:
        apart = _degrees_apart(result.mount_rpy_deg, _rotation(recorded))
        if apart > tolerances.frame_tolerance_deg:
            problems.append(
                f"the sensor frame moved {apart:.2f}° {head} (tolerance"
                f" {tolerances.frame_tolerance_deg:g}°): {result.mount_key} is now"
                f" [{_listed(result.mount_rpy_deg)}], recorded [{_listed(recorded)}]; the sensor"
                f" was remounted or turned. {fix}"
            )
    if K_recorded := grasp.get("K_Nm_per_rad"):
        ratio = result.K_found_Nm_per_rad / K_recorded
        if abs(ratio - 1.0) > tolerances.stiffness_tolerance:
            problems.append(
                f"K = {result.K_found_Nm_per_rad:.4g} N·m/rad now, {ratio:.3f} × the"
                f" {K_recorded:.4g} N·m/rad recorded {head} (tolerance"
                f" ±{100 * tolerances.stiffness_tolerance:g} %): the grasp or the sensor's scale"
                f" changed. Fix: re-grasp the valve, or {fix[5:]}"
            )
    return problems


def build_record(source: str, grasp, free, settings: ProbeSettings, sensing) -> dict[str, Any]:
    """The JSON record ``run`` checks: the phases and the findings against their beliefs."""
    findings = [] if free is None else _free_problems(free.section(), sensing, settings, "")
    findings += [] if grasp is None else grasp.verdict(settings)
    return {
        "schema": RECORD_SCHEMA,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "source": source,
        "free": None if free is None else free.section(),
        "grasp": None if grasp is None else grasp.section(),
        "findings": findings,
        "notes": [] if grasp is None else grasp.notes(settings),
    }


def load_record(path: str | Path) -> dict[str, Any]:
    """Read a commissioning record; a bad file is a CommissioningError naming it and the fix."""
    path = Path(path)
    name = f"commissioning.file {str(path)!r}"
    fix = f"Fix: align-ctrl commission --config FILE --out {path}"
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CommissioningError(f"{name} does not exist. {fix}") from None
    except (OSError, UnicodeDecodeError) as error:
        raise CommissioningError(f"{name} cannot be read ({error}). {fix}") from None
    try:
        record = json.loads(text)
    except json.JSONDecodeError as error:
        raise CommissioningError(f"{name} is not JSON (line {error.lineno}). {fix}") from None
    if not isinstance(record, dict) or record.get("schema") != RECORD_SCHEMA:
        raise CommissioningError(f"{name} is not a commissioning record ({RECORD_SCHEMA}). {fix}")
    if (bad := _invalid_field(record)) is not None:
        raise CommissioningError(f"{name}: field {bad!r} is missing or not valid. {fix}")
    return record


def _invalid_field(record: dict[str, Any]) -> str | None:
    """The first field the checks read that is missing or not valid, or None."""
    grasp, free = record.get("grasp"), record.get("free")
    g, f = (part if isinstance(part, dict) else {} for part in (grasp, free))
    K, convention, rpy = g.get("K_Nm_per_rad"), g.get("convention"), g.get("mount_rpy_deg")
    mass, com, offsets = f.get("tool_mass_kg"), f.get("tool_com_m"), f.get("joint_offsets_Nm")
    named = isinstance(convention, dict) and all(
        isinstance(convention.get(k), str) for k in CONVENTION_KEYS
    )
    valid = {  # in the order the checks read them
        "source": isinstance(record.get("source"), str),
        "grasp": grasp is not None or free is not None,
        "grasp.mirrored": grasp is None or isinstance(g.get("mirrored"), bool),
        "grasp.K_Nm_per_rad": grasp is None or (_finite_number(K) and K > 0),
        "grasp.convention": convention is None or named,
        "grasp.mount_rpy_deg": rpy is None or _numbers(rpy, 3),
        "free": free is None or isinstance(free, dict),
        "free.tool_mass_kg": mass is None or (_finite_number(mass) and mass > 0),
        "free.tool_com_m": (com is None) == (mass is None) and (com is None or _numbers(com, 3)),
        "free.joint_offsets_Nm": offsets is None or _numbers(offsets, 7),
    }
    return next((name for name, ok in valid.items() if not ok), None)


def _numbers(value: Any, n: int) -> bool:
    return isinstance(value, list) and len(value) == n and all(map(_finite_number, value))


def _finite_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _rotation(rpy_deg) -> NDArray:
    return np.array(pin.rpy.rpyToMatrix(*np.radians(rpy_deg)))


def _degrees_apart(rpy_deg, R: NDArray) -> float:
    """The angle (deg) from the rotation of roll, pitch, yaw ``rpy_deg`` (deg) to ``R``."""
    return math.degrees(float(np.linalg.norm(pin.log3(_rotation(rpy_deg).T @ R))))


def _listed(values, spec: str = ".3f") -> str:
    return ", ".join(format(v, spec) for v in values)


def _convention_problems(recorded: dict | None, convention: dict | None, head: str) -> list[str]:
    """The sensor's sign convention as configured against the one the record was made with."""
    if convention is None or recorded is None:
        return []
    return [
        f"{convention[f'{key}_key']} = {convention[key]!r}, but {head} was made with"
        f" {recorded[key]!r} (the sign of every sample depends on it). Fix:"
        f" {convention[f'{key}_key']} = {recorded[key]!r}, or commission again"
        for key in CONVENTION_KEYS
        if recorded[key] != convention[key]
    ]


def check_against_record(config, contact, record, R_mount_believed, path, convention=None) -> list:
    """The ways ``config`` and its ``contact`` contradict the ``record``, each naming the key,
    the value found and the fix. ``R_mount_believed``: the configured mounting as the record
    expresses it (valve: base frame; wrist: end_effector_link; None for the joints);
    ``convention``: how the configuration says the sensor reports."""
    c = config.commissioning
    head = f"the commissioning of {record.get('created_utc', '?')} ({path})"
    source = config.sensing.source
    if record["source"] != source:
        return [
            f"sensing.source = {source!r}, but {head} probed {record['source']!r}. Fix: align-ctrl"
            " commission with this configuration"
        ]
    problems = []
    if record.get("free") is not None:
        problems += _free_problems(record["free"], config.sensing, c, head)
    if (grasp := record.get("grasp")) is None:
        return problems
    problems += _convention_problems(grasp.get("convention"), convention, head)
    if grasp["mirrored"]:
        problems.append(f"{head} found: " + _mirror_message(source, convention))
    key = MOUNT_KEYS.get(source)
    rpy = grasp.get("mount_rpy_deg")
    if not grasp["mirrored"] and rpy is not None and R_mount_believed is not None and key:
        apart = _degrees_apart(rpy, R_mount_believed)
        if apart > c.frame_tolerance_deg:
            problems.append(
                f"{key} is {apart:.2f}° from the mounting {head} found. Fix: {key} ="
                f" [{_listed(rpy)}], or commission again"
            )
    ratio = contact.K / grasp["K_Nm_per_rad"]
    if abs(ratio - 1.0) > c.stiffness_tolerance:
        problems.append(
            f"contact.k = {contact.k:g} N/m gives K = {contact.K:.4g} N·m/rad, {ratio:.3f} × the"
            f" {grasp['K_Nm_per_rad']:.4g} N·m/rad {head} measured (tolerance"
            f" ±{100 * c.stiffness_tolerance:g} %). Fix: contact.k = {contact.k / ratio:.6g},"
            " or commission again"  # K is proportional to k
        )
    return problems
