"""The closed loop on the spring-model plant: read → estimate → QP → Ruckig → write → tick.

One run = one scenario (misalignment, offset, frame and model errors) and one controller:

* ``estimator``: the QP admittance controller tilts toward the valve axis estimated by the
  tangency estimator and shifts the grasp to cancel the lateral force;
* ``admittance``: the same QP, but the tilt rate is proportional to the low-pass-filtered
  measured torque (the ros2 ``admittance_controller`` style), with the same force admittance;
* ``open-loop``: the paper's experiment — turn only.

The controller sees what a real one would: joint readings, the F/T samples, its own
(calibrated, possibly wrong) model and the nominal sensor mounting. The plant's truth is
recorded next to it, for the evaluation only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.controller import ControllerInput, ControllerSettings, QPAdmittanceController
from align_ctrl.estimator import EstimatorSettings, TangencyEstimator, WrenchSample
from align_ctrl.kinematics import PAPER_TABLE2, Gen3Kinematics, KinematicCalibration
from align_ctrl.model import ValveContact
from align_ctrl.signals import JointCommand
from align_ctrl.smoothing import RuckigSmoother
from sim.plant import (
    JOINT_STIFFNESS_LOW_COMPLIANCE,
    PlantSettings,
    SensorSettings,
    SimArm,
    SimWrenchSensor,
    SpringPlant,
)

__all__ = ["CONTROLLERS", "ClosedLoopRun", "Scenario", "run_closed_loop", "to_record"]

CONTROLLERS = ("estimator", "admittance", "open-loop")
CLOSED_LOOP_ESTIMATOR = EstimatorSettings(
    forgetting_time_s=2.5,
    residual_floor_Nm=0.3,
    k_learning_min_tilt_rad=0.02,
    ready_min_turns=0.1,
)
# Tilt faster than the controller's generic defaults: the estimate is good after 0.1 turn.
CLOSED_LOOP_CONTROLLER = ControllerSettings(
    tilt_gain_per_s=3.0, max_tilt_rate_rad_s=math.radians(4.0)
)


@dataclass(frozen=True)
class Scenario:
    """What the world is like and what the controller believes (SI, degrees only in *_deg)."""

    misalignment_deg: float = 5.0
    direction_deg: float = 0.0
    offset_m: tuple[float, float, float] = (0.005, 0.0, 0.0)
    turns: float = 1.0
    seed: int = 0
    torque_bias_Nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sensor_yaw_error_deg: float = 0.0
    controller_k_factor: float = 1.0
    controller_calibration: str = "exact"  # or "nominal": off by Table II's size
    latency_s: float = 0.0
    coulomb_Nm: float = 0.0
    joint_stiffness_scale: float = 1.0  # × the Gen3 low-compliance 0.5 N·m/deg
    sensor_gain: tuple[float, ...] = (1.0,) * 6  # per-axis F/T gain error (fx … tz)


@dataclass
class ClosedLoopRun:
    """Per-tick arrays of one run plus its wall time (s)."""

    controller: str
    t: NDArray[np.float64]
    n_true: NDArray[np.float64]
    tilt_true_rad: NDArray[np.float64]
    lateral_force_N: NDArray[np.float64]
    offset_m: NDArray[np.float64]
    tau_valve: NDArray[np.float64]
    alpha: NDArray[np.float64]
    q: NDArray[np.float64]
    q_ref: NDArray[np.float64]
    n_estimate: NDArray[np.float64]
    estimate_ready: NDArray[np.bool_]
    qp_ok: NDArray[np.bool_]
    wall_s: float
    events: list[str] = field(default_factory=list)


def _yaw(angle: float) -> NDArray[np.float64]:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _gripper_angle(R_base_sensor: NDArray, R_base_tool: NDArray) -> float:
    """θ of eq. (4): the finger line x_tool measured from x_G of eq. (3), about z_G, rad.

    With y_G ∝ z_G × x_V = (0, z_z, −z_y) and x_G = y_G × z_G, written out in floats (this runs
    every tick; numpy's cross and norm cost more than the arithmetic).
    """
    R = R_base_sensor.T @ R_base_tool
    zx, zy, zz = float(R[0, 2]), float(R[1, 2]), float(R[2, 2])
    tx, ty, tz = float(R[0, 0]), float(R[1, 0]), float(R[2, 0])
    norm = math.hypot(zz, zy)
    y1, y2 = zz / norm, -zy / norm  # y_G = (0, y1, y2)
    x0, x1, x2 = y1 * zz - y2 * zy, y2 * zx, -y1 * zx  # x_G = y_G × z_G
    return math.atan2(ty * y1 + tz * y2, tx * x0 + ty * x1 + tz * x2)


def _log_tick(log, plant, state, q_ref, dq_ref, out, reading, estimate) -> None:
    t = plant.t
    log.tick(t, state.q, state.dq, q_ref, dq_ref, out.ok, out.status, 0.0)
    if reading is not None:
        log.wrench(reading.t, reading.wrench_sensor, reading.sequence, reading.valid)
    std = np.sqrt(np.clip(np.diag(estimate.n_cov), 0.0, None))
    log.estimate(
        t,
        estimate.n_valve,
        std,
        estimate.ready,
        estimate.alarm,
        estimate.alarm_reason,
        estimate.bias_torque_xy_Nm,
        estimate.valve_axis_base,
    )
    truth = plant.truth()
    log.truth(t, truth.n, truth.tilt_rad, truth.offset_m, truth.alpha_rad)


def to_record(run: ClosedLoopRun, q_lower: NDArray, q_upper: NDArray):
    """The run as an :class:`align_ctrl.metrics.ClosedLoopRecord` (for metrics and plots)."""
    from align_ctrl.metrics import ClosedLoopRecord

    return ClosedLoopRecord(
        t=run.t,
        n_true=run.n_true,
        tilt_true_rad=run.tilt_true_rad,
        lateral_force_N=run.lateral_force_N,
        tau_valve=run.tau_valve,
        theta_valve=run.alpha,
        q=run.q,
        q_lower=q_lower,
        q_upper=q_upper,
        qp_ok=run.qp_ok,
    )


def run_closed_loop(
    scenario: Scenario,
    controller: str = "estimator",
    controller_settings: ControllerSettings | None = None,
    estimator_settings: EstimatorSettings | None = None,
    admittance_gain: float = 0.02,
    admittance_filter_s: float = 1.0,
    record_every: int = 1,
    log=None,
) -> ClosedLoopRun:
    """Run one closed-loop turn; returns the recorded arrays (truth and signals).

    ``admittance_gain`` (rad/s per N·m) and ``admittance_filter_s`` (low-pass time constant)
    are the torque-admittance baseline's knobs. ``log``: an open
    :class:`align_ctrl.runlog.ClosedLoopLogWriter` that receives every tick.
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}; got {controller!r}")
    sc = scenario
    n_abs = math.tan(math.radians(sc.misalignment_deg))
    beta = math.radians(sc.direction_deg)
    plant = SpringPlant(
        PlantSettings(
            misalignment=(n_abs * math.cos(beta), n_abs * math.sin(beta)),
            offset_m=sc.offset_m,
            coulomb_Nm=sc.coulomb_Nm,
            joint_stiffness_Nm_per_rad=JOINT_STIFFNESS_LOW_COMPLIANCE * sc.joint_stiffness_scale,
            sensor=SensorSettings(
                bias=(0.0, 0.0, 0.0, *sc.torque_bias_Nm),
                gain=sc.sensor_gain,
                latency_s=sc.latency_s,
            ),
            seed=sc.seed,
        )
    )
    dt = plant.settings.dt
    arm, sensor = SimArm(plant), SimWrenchSensor(plant)
    calibration = PAPER_TABLE2 if sc.controller_calibration == "exact" else KinematicCalibration()
    kinematics = Gen3Kinematics(calibration, tool_offset=plant.settings.tool_offset)
    R_base_sensor = plant.R_base_sensor @ _yaw(math.radians(sc.sensor_yaw_error_deg))
    belief = ValveContact(k=plant.settings.contact.k * sc.controller_k_factor)
    # Closed loop: follow the current misalignment (forgetting; the controller's own tilt
    # makes K observable and the gate learns it) and tolerate, in the residual monitor, the
    # first-order error of the Δn terms while the arm tilts fast.
    est_settings = estimator_settings or CLOSED_LOOP_ESTIMATOR
    estimator = TangencyEstimator(belief, est_settings, R_base_sensor=R_base_sensor)
    ctrl_settings = controller_settings or CLOSED_LOOP_CONTROLLER
    state = arm.read()
    ctrl = QPAdmittanceController(kinematics, ctrl_settings, state.q)
    smoother = RuckigSmoother(
        dt=dt,
        max_velocity=0.5 * kinematics.velocity_limits,
        max_acceleration=np.full(7, 2.0),
        max_jerk=np.full(7, 20.0),
    )
    smoother.reset(state.q)
    arm.start_servoing()
    sensor.start()

    ticks = round(abs(sc.turns) * 2.0 * math.pi / abs(ctrl_settings.turn_rate_rad_s) / dt)
    rows = ticks // record_every + 1
    rec = {
        "t": np.zeros(rows),
        "n_true": np.zeros((rows, 2)),
        "tilt": np.zeros(rows),
        "lat": np.zeros(rows),
        "offset": np.zeros((rows, 3)),
        "tau": np.zeros((rows, 3)),
        "alpha": np.zeros(rows),
        "q": np.zeros((rows, 7)),
        "q_ref": np.zeros((rows, 7)),
        "n_est": np.zeros((rows, 2)),
        "ready": np.zeros(rows, dtype=bool),
        "ok": np.zeros(rows, dtype=bool),
    }
    events: list[str] = []
    theta_prev = None
    theta_unwrapped = 0.0
    torque_lp = np.zeros(3)
    lp_step = dt / admittance_filter_s
    row = 0
    alarm_reported = False
    wall0 = time.perf_counter()
    for tick in range(ticks + 1):
        state = arm.read()
        reading = sensor.read()
        pose = kinematics.tool_pose(state.q)
        theta = _gripper_angle(R_base_sensor, pose.rotation)
        if theta_prev is None:
            theta_unwrapped = theta
        else:
            theta_unwrapped += math.remainder(theta - theta_prev, 2 * math.pi)
        theta_prev = theta
        valve_axis = force_base = None
        if reading is not None and reading.valid:
            wrench = reading.wrench_sensor
            estimator.update(WrenchSample(reading.t, wrench, theta_unwrapped, pose.rotation[:, 2]))
            torque_lp += lp_step * (R_base_sensor @ wrench[3:] - torque_lp)
            force_base = R_base_sensor @ wrench[:3]
        estimate = estimator.latest()
        if estimate.alarm and not alarm_reported:
            events.append(f"t = {plant.t:.3f} s: estimator alarm: {estimate.alarm_reason}")
            alarm_reported = True
        z_g = pose.rotation[:, 2]
        if controller == "estimator" and estimate.ready and estimate.valve_axis_base is not None:
            valve_axis = estimate.valve_axis_base
        elif controller == "admittance":
            # Tilt rate ∝ filtered torque (the torque loop's mean is K|n|/2 along z_G × z_V):
            # express it as the valve axis the QP's tilt law would chase at that rate.
            omega = admittance_gain * (torque_lp - (torque_lp @ z_g) * z_g)
            valve_axis = pin.exp3(omega / ctrl_settings.tilt_gain_per_s) @ z_g
        if controller == "open-loop":
            force_base = None
        out = ctrl.update(
            ControllerInput(
                t=plant.t, q=state.q, valve_axis_base=valve_axis, force_valve_base=force_base
            )
        )
        if not out.ok:
            events.append(f"t = {plant.t:.3f} s: QP fallback: {out.status}")
        q_ref, dq_ref, _ = smoother.step(out.dq)
        arm.write(JointCommand(t=plant.t, q=q_ref, dq=dq_ref))
        if log is not None:
            _log_tick(log, plant, state, q_ref, dq_ref, out, reading, estimate)
        if tick % record_every == 0:
            truth = plant.truth()
            rec["t"][row] = truth.t
            rec["n_true"][row] = truth.n
            rec["tilt"][row] = truth.tilt_rad
            rec["lat"][row] = float(np.hypot(*truth.force_valve_N[:2]))
            rec["offset"][row] = truth.offset_m
            rec["tau"][row] = truth.tau_valve_Nm
            rec["alpha"][row] = truth.alpha_rad
            rec["q"][row] = truth.q
            rec["q_ref"][row] = q_ref
            rec["n_est"][row] = estimate.n_valve
            rec["ready"][row] = estimate.ready
            rec["ok"][row] = out.ok
            row += 1
        plant.tick()
    wall = time.perf_counter() - wall0
    cut = slice(0, row)
    return ClosedLoopRun(
        controller=controller,
        t=rec["t"][cut],
        n_true=rec["n_true"][cut],
        tilt_true_rad=rec["tilt"][cut],
        lateral_force_N=rec["lat"][cut],
        offset_m=rec["offset"][cut],
        tau_valve=rec["tau"][cut],
        alpha=rec["alpha"][cut],
        q=rec["q"][cut],
        q_ref=rec["q_ref"][cut],
        n_estimate=rec["n_est"][cut],
        estimate_ready=rec["ready"][cut],
        qp_ok=rec["ok"][cut],
        wall_s=wall,
        events=events[:50],
    )
