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
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.config import AlignConfig
from align_ctrl.controller import ControllerSettings
from align_ctrl.estimator import EstimatorSettings
from align_ctrl.kinematics import PAPER_TABLE2, Gen3Kinematics, KinematicCalibration
from align_ctrl.model import ValveContact
from align_ctrl.pipeline import MODES, AlignmentPipeline, PipelineSettings
from align_ctrl.supervisor import Supervisor, SupervisorSettings
from hw.interfaces import WrenchSensor
from hw.runner import RunnerSettings, run_control_loop
from sim.plant import (
    JOINT_STIFFNESS_LOW_COMPLIANCE,
    PlantSettings,
    SensorSettings,
    SimArm,
    SimWrenchSensor,
    SpringPlant,
)

__all__ = [
    "CONTROLLERS",
    "ClosedLoopRun",
    "Scenario",
    "build_pipeline",
    "build_plant",
    "in_process_sensor",
    "run_closed_loop",
    "to_record",
]

CONTROLLERS = MODES
# The closed-loop tuning is the configuration's default (config/default.toml, [controller] and
# [closed_loop.estimator]): one source for `align-ctrl sim` and `align-ctrl run`.
CLOSED_LOOP_ESTIMATOR = AlignConfig().loop_estimator_settings()
CLOSED_LOOP_CONTROLLER = AlignConfig().controller.to_settings()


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
    stop_reason: str | None = None  # the supervisor's, None when the turn completed
    loop: Any = None  # hw.runner.LoopResult: timing, events
    refits_in_worker: int = 0  # estimator refits solved by its worker process (speed only)


# The recorded row: scalars first, then the vectors, in the order record() writes them.
_RECORD: dict[str, int | slice] = {
    "t": 0,
    "tilt": 1,
    "lat": 2,
    "alpha": 3,
    "ready": 4,
    "ok": 5,
    "n_true": slice(6, 8),
    "offset": slice(8, 11),
    "tau": slice(11, 14),
    "q": slice(14, 21),
    "q_ref": slice(21, 28),
    "n_est": slice(28, 30),
}
_RECORD_WIDTH = 30


def _yaw(angle: float) -> NDArray[np.float64]:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def build_plant(scenario: Scenario, dt: float = 0.001) -> SpringPlant:
    """The spring-model plant of ``scenario`` (the world, not the controller's belief),
    stepped ``dt`` s per tick (the control period)."""
    sc = scenario
    n_abs = math.tan(math.radians(sc.misalignment_deg))
    beta = math.radians(sc.direction_deg)
    return SpringPlant(
        PlantSettings(
            dt=dt,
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


def build_pipeline(
    scenario: Scenario,
    plant: SpringPlant,
    q_start: NDArray[np.float64],
    controller: str = "estimator",
    controller_settings: ControllerSettings | None = None,
    estimator_settings: EstimatorSettings | None = None,
    admittance_gain: float = 0.02,
    admittance_filter_s: float = 1.0,
    smoother_limits: tuple[float, float] = (2.0, 20.0),
) -> AlignmentPipeline:
    """The controller as it would be configured for this set-up: its own (possibly wrong)
    calibration, sensor mounting and contact stiffness; never the plant's truth."""
    sc = scenario
    calibration = PAPER_TABLE2 if sc.controller_calibration == "exact" else KinematicCalibration()
    kinematics = Gen3Kinematics(calibration, tool_offset=plant.settings.tool_offset)
    R_base_sensor = plant.R_base_sensor @ _yaw(math.radians(sc.sensor_yaw_error_deg))
    belief = ValveContact(k=plant.settings.contact.k * sc.controller_k_factor)
    # Closed loop: follow the current misalignment (forgetting; the controller's own tilt
    # makes K observable and the gate learns it) and tolerate, in the residual monitor, the
    # first-order error of the Δn terms while the arm tilts fast.
    return AlignmentPipeline(
        kinematics,
        belief,
        R_base_sensor,
        q_start,
        PipelineSettings(
            mode=controller,
            dt=plant.settings.dt,
            admittance_gain=admittance_gain,
            admittance_filter_s=admittance_filter_s,
            max_acceleration=smoother_limits[0],
            max_jerk=smoother_limits[1],
        ),
        controller_settings or CLOSED_LOOP_CONTROLLER,
        estimator_settings or CLOSED_LOOP_ESTIMATOR,
    )


# sensor_factory(plant) -> (driver, hook run after every plant tick[, close]); see sim.emulated.
SensorFactory = Callable[[SpringPlant], tuple]


def in_process_sensor(plant: SpringPlant) -> tuple[WrenchSensor, Callable[[], None]]:
    """The plant's sensor read directly (no protocol): the driver and its per-tick hook."""
    return SimWrenchSensor(plant), lambda: None


def run_closed_loop(
    scenario: Scenario,
    controller: str = "estimator",
    controller_settings: ControllerSettings | None = None,
    estimator_settings: EstimatorSettings | None = None,
    admittance_gain: float = 0.02,
    admittance_filter_s: float = 1.0,
    record_every: int = 1,
    log=None,
    sensor_factory: SensorFactory = in_process_sensor,
    supervisor_settings: SupervisorSettings | None = None,
    runner_settings: RunnerSettings | None = None,
    smoother_limits: tuple[float, float] = (2.0, 20.0),
) -> ClosedLoopRun:
    """Run one closed-loop turn; returns the recorded arrays (truth and signals).

    ``admittance_gain`` (rad/s per N·m) and ``admittance_filter_s`` (low-pass time constant)
    are the torque-admittance baseline's knobs; ``smoother_limits`` = Ruckig's (acceleration
    rad/s², jerk rad/s³). ``log``: an open
    :class:`align_ctrl.runlog.ClosedLoopLogWriter` that receives every tick.
    ``sensor_factory(plant) -> (driver, hook[, close])``: how the F/T samples reach the loop
    (default in process; :mod:`sim.emulated` puts the device emulators, real sockets or a CAN
    bus, in between); ``hook()`` runs after every plant tick, ``close()`` at the end. The
    loop is :func:`hw.runner.run_control_loop` in lockstep, under the safety supervisor;
    after the turn it stops smoothly (not recorded: the arrays hold the control ticks; the
    log holds everything).
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}; got {controller!r}")
    sc = scenario
    plant = build_plant(sc)
    dt = plant.settings.dt
    arm = SimArm(plant)
    sensor, sensor_hook, *closers = sensor_factory(plant)
    # Everything after the sensor exists runs under the finally: an error while building the
    # controller must not leak the emulator's sockets or buses.
    try:
        state = arm.read()
        pipeline = build_pipeline(
            sc,
            plant,
            state.q,
            controller,
            controller_settings,
            estimator_settings,
            admittance_gain,
            admittance_filter_s,
            smoother_limits,
        )
        closers.append(pipeline.close)
        kin = pipeline.kinematics
        describe = getattr(sensor, "describe", None)
        supervisor = Supervisor(supervisor_settings, kin.lower_limits, kin.upper_limits, describe)
        ctrl_settings = pipeline.controller_settings
        ticks = round(abs(sc.turns) * 2.0 * math.pi / abs(ctrl_settings.turn_rate_rad_s) / dt)
        rows = ticks // record_every + 1
        # One float row per recorded tick (one write per tick instead of twelve): columns of
        # _RECORD, booleans as 0.0 / 1.0.
        table = np.zeros((rows, _RECORD_WIDTH))
        events: list[str] = []
        row = 0
        alarm_reported = False

        def record(k: int, state, reading, result) -> None:
            nonlocal row, alarm_reported
            if log is not None:
                truth = plant.truth()
                log.truth(truth.t, truth.n, truth.tilt_rad, truth.offset_m, truth.alpha_rad)
            if result is None or row >= rows:
                return
            estimate, out = result.estimate, result.output
            if estimate.alarm and not alarm_reported:
                events.append(f"t = {plant.t:.3f} s: estimator alarm: {estimate.alarm_reason}")
                alarm_reported = True
            if not out.ok and len(events) < 50:
                events.append(f"t = {plant.t:.3f} s: QP fallback: {out.status}")
            if k % record_every == 0:
                truth = plant.truth()
                fx, fy, _ = truth.force_valve_N.tolist()
                scalars = (
                    truth.t,
                    truth.tilt_rad,
                    math.hypot(fx, fy),
                    truth.alpha_rad,
                    float(estimate.ready),
                    float(out.ok),
                )
                table[row] = np.concatenate(
                    (
                        scalars,
                        truth.n,
                        truth.offset_m,
                        truth.tau_valve_Nm,
                        truth.q,
                        result.command.q,
                        estimate.n_valve,
                    )
                )
                row += 1

        def world_step() -> None:
            plant.tick()
            sensor_hook()

        arm.start_servoing()
        sensor.start()
        loop = run_control_loop(
            arm,
            sensor,
            pipeline,
            supervisor,
            duration_s=(ticks + 1) * dt,
            settings=runner_settings or RunnerSettings(rate_hz=1.0 / dt, freeze_gc=False),
            world_step=world_step,
            on_tick=record,
            log=log,
        )
    finally:
        sensor.close()
        for close in closers:
            close()
    if loop.stop_reason is not None:
        events.append(f"t = {loop.t_end:.3f} s: supervisor stop: {loop.stop_reason}")
    column = {name: table[:row, cols].copy() for name, cols in _RECORD.items()}
    return ClosedLoopRun(
        controller=controller,
        t=column["t"],
        n_true=column["n_true"],
        tilt_true_rad=column["tilt"],
        lateral_force_N=column["lat"],
        offset_m=column["offset"],
        tau_valve=column["tau"],
        alpha=column["alpha"],
        q=column["q"],
        q_ref=column["q_ref"],
        n_estimate=column["n_est"],
        estimate_ready=column["ready"] != 0.0,
        qp_ok=column["ok"] != 0.0,
        wall_s=loop.wall_s,
        events=events[:50],
        stop_reason=loop.stop_reason,
        loop=loop,
        refits_in_worker=pipeline.estimator.refits_in_worker,
    )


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
