"""The parameters a gain study varies, and one study point on the full-stack simulation.

A *point* is a flat dict ``{name: value}`` over the names below (missing names take the
default). Gains are the controller's knobs; scenario names describe the world and the
controller's beliefs. Units are in the names (SI, degrees only in ``*_deg``).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

__all__ = [
    "CONTROLLER_MODES",
    "GAINS",
    "SCENARIO",
    "complete_point",
    "full_point_metrics",
]

CONTROLLER_MODES = ("estimator", "admittance")

# name: (default, description)
GAINS: dict[str, tuple[float, str]] = {
    "tilt_gain_per_s": (3.0, "tilt admittance: tilt rate per rad of estimated misalignment, 1/s"),
    "max_tilt_rate_deg_s": (4.0, "bound on the tilt rate, deg/s"),
    "force_gain_m_per_Ns": (2.0e-4, "lateral force admittance, (m/s)/N"),
    "forgetting_time_s": (2.5, "estimator forgetting time constant, s"),
    "ready_min_turns": (0.1, "turns of data before the estimate drives the tilt"),
    "admittance_gain": (0.02, "torque-admittance baseline: tilt rate per filtered N·m, rad/s"),
    "admittance_filter_s": (1.0, "torque-admittance baseline: low-pass time constant, s"),
    "max_acceleration_rad_s2": (2.0, "Ruckig joint acceleration limit, rad/s² (full path)"),
    "max_jerk_rad_s3": (20.0, "Ruckig joint jerk limit, rad/s³ (full path)"),
}

SCENARIO: dict[str, tuple[float, str]] = {
    "misalignment_deg": (5.0, "geometric tilt between gripper and valve axes, deg"),
    "direction_deg": (0.0, "direction of the tilt in the valve frame, deg"),
    "offset_x_mm": (5.0, "gripper centre offset in the valve frame, x, mm"),
    "offset_y_mm": (0.0, "gripper centre offset in the valve frame, y, mm"),
    "k_factor": (1.0, "controller's belief of the contact stiffness / truth"),
    "torque_bias_x_Nm": (0.0, "untared F/T torque bias, x, N·m"),
    "torque_bias_y_Nm": (0.0, "untared F/T torque bias, y, N·m"),
    "coulomb_Nm": (0.0, "valve bearing Coulomb friction, N·m"),
    "seed": (0, "noise seed"),
}


def complete_point(point: dict[str, Any]) -> dict[str, Any]:
    """``point`` with every missing parameter at its default; unknown names are an error."""
    unknown = sorted(set(point) - set(GAINS) - set(SCENARIO) - {"controller"})
    if unknown:
        known = ", ".join(sorted([*GAINS, *SCENARIO, "controller"]))
        raise ValueError(f"unknown study parameter(s) {unknown}; known: {known}")
    full = {name: default for name, (default, _) in {**GAINS, **SCENARIO}.items()}
    full["controller"] = "estimator"
    full.update(point)
    if full["controller"] not in CONTROLLER_MODES:
        raise ValueError(
            f"controller must be one of {CONTROLLER_MODES}; got {full['controller']!r}"
        )
    full["seed"] = int(full["seed"])
    return full


def full_point_metrics(point: dict[str, Any], turns: float = 1.0) -> dict[str, Any]:
    """Run ``point`` on the full-stack closed loop (sim/closed_loop.py) for ``turns``; the
    metrics of :func:`align_ctrl.metrics.closed_loop_metrics` plus ``stop_reason``."""
    from align_ctrl.kinematics import Gen3Kinematics
    from align_ctrl.metrics import closed_loop_metrics
    from sim.closed_loop import (
        CLOSED_LOOP_CONTROLLER,
        CLOSED_LOOP_ESTIMATOR,
        Scenario,
        run_closed_loop,
        to_record,
    )

    p = complete_point(point)
    scenario = Scenario(
        misalignment_deg=float(p["misalignment_deg"]),
        direction_deg=float(p["direction_deg"]),
        offset_m=(1e-3 * p["offset_x_mm"], 1e-3 * p["offset_y_mm"], 0.0),
        turns=float(turns),
        seed=p["seed"],
        torque_bias_Nm=(float(p["torque_bias_x_Nm"]), float(p["torque_bias_y_Nm"]), 0.0),
        controller_k_factor=float(p["k_factor"]),
        coulomb_Nm=float(p["coulomb_Nm"]),
    )
    controller = replace(
        CLOSED_LOOP_CONTROLLER,
        tilt_gain_per_s=float(p["tilt_gain_per_s"]),
        max_tilt_rate_rad_s=math.radians(float(p["max_tilt_rate_deg_s"])),
        force_gain_m_per_Ns=float(p["force_gain_m_per_Ns"]),
    )
    estimator = replace(
        CLOSED_LOOP_ESTIMATOR,
        forgetting_time_s=float(p["forgetting_time_s"]),
        ready_min_turns=float(p["ready_min_turns"]),
    )
    run = run_closed_loop(
        scenario,
        p["controller"],
        controller_settings=controller,
        estimator_settings=estimator,
        admittance_gain=float(p["admittance_gain"]),
        admittance_filter_s=float(p["admittance_filter_s"]),
        smoother_limits=(float(p["max_acceleration_rad_s2"]), float(p["max_jerk_rad_s3"])),
    )
    limits = Gen3Kinematics()
    metrics = closed_loop_metrics(
        to_record(run, limits.lower_limits, limits.upper_limits), p["controller"], run.wall_s
    )
    metrics["stop_reason"] = run.stop_reason
    return metrics
