"""The closed loop on the simulated world: read → estimate → QP → Ruckig → write → step.

One run = one configuration: the world (``[world]``) and the controller (``[controller]
mode``, :mod:`align_ctrl.modes`). The controller sees what a real one would (joint readings,
F/T samples, its own model and the nominal sensor mounting); the world's truth is recorded
next to it, for the evaluation only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl import registry
from align_ctrl.assembly import Loop, assemble, open_devices
from align_ctrl.config import AlignConfig
from align_ctrl.deadlines import RunnerSettings, runner_settings
from align_ctrl.observers import LoopObserver, RunLogObserver, TickRecord


@dataclass
class ClosedLoopRun:
    """Per-control-tick arrays of one run and its wall time (s). A run stopped before its
    first control tick holds the tick it stopped at (``qp_ok`` True: no QP ran), so every run
    has its figures. ``stop_reason`` / ``stop_time_s``: None when the turn completed."""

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
    stop_reason: str | None = None
    stop_time_s: float | None = None  # when the supervisor tripped, loop time (s)
    loop: Any = None  # align_ctrl.observers.LoopResult: timing, events
    refits_in_worker: int = 0  # estimator refits solved by its worker process (speed only)


# The recorded row: scalars first, then the vectors, in the order record() writes them.
_RECORD: dict[str, int | slice] = {
    "t": 0,
    "tilt_true_rad": 1,
    "lateral_force_N": 2,
    "alpha": 3,
    "estimate_ready": 4,
    "qp_ok": 5,
    "n_true": slice(6, 8),
    "offset_m": slice(8, 11),
    "tau_valve": slice(11, 14),
    "q": slice(14, 21),
    "q_ref": slice(21, 28),
    "n_estimate": slice(28, 30),
}
_RECORD_WIDTH = 30


def turn_rad(config: AlignConfig) -> float:
    """The gripper rotation that completes ``[runner] turns``, rad."""
    return abs(config.runner.turns) * 2.0 * math.pi


def turn_ticks(config: AlignConfig) -> int:
    """Control ticks of ``[runner] turns`` at ``[controller] turn_rate_rad_s``."""
    return round(turn_rad(config) / abs(config.controller.turn_rate_rad_s) / config.runner.dt)


def turn_limit_ticks(config: AlignConfig) -> int:
    """The most control ticks a turn may take: ``max_turn_time_factor`` × :func:`turn_ticks`
    (the torque governor slows a turn near the sensor's range)."""
    return math.ceil(config.runner.max_turn_time_factor * turn_ticks(config))


@dataclass
class ClosedLoopParts:
    """One closed-loop run as built (nothing runs yet): the assembled loop
    (:func:`align_ctrl.assembly.assemble`), its clock, the turn's tick limit and rotation."""

    loop: Loop
    loop_settings: RunnerSettings
    ticks: int
    turn_rad: float

    def __post_init__(self) -> None:
        loop = self.loop  # its arm is the world's as the loop drives it (tapped by wrist sensing)
        self.world, self.arm, self.sensor = loop.devices.world, loop.arm, loop.sensor
        self.pipeline, self.supervisor = loop.pipeline, loop.supervisor

    def close(self) -> None:
        self.loop.close()


def sensor_transport(config: AlignConfig) -> str:
    """How the world's F/T samples reach the loop (``[hardware] sensor``): in process
    (``sim``) or through that device's emulator (``emulate_sensor``)."""
    hw = config.hardware
    simulated_sensor = registry.simulated("sensor", hw.sensor)
    if not registry.simulated("arm", hw.arm) or not (simulated_sensor or hw.emulate_sensor):
        raise ValueError(
            f"the simulated world needs hardware.arm = 'sim' and a simulated or emulated sensor;"
            f" the configuration names arm = {hw.arm!r}, sensor = {hw.sensor!r}. Fix: use"
            " `align-ctrl run` for real devices, or set hardware.emulate_sensor = true."
        )
    return hw.sensor


def prepare_closed_loop(
    config: AlignConfig, *, transport: str | None = None, faults: Any = None
) -> ClosedLoopParts:
    """The loop of ``config`` on its simulated world, built as `run` builds it (shared by
    `sim`, the studies and the benchmarks); ``faults``: the device emulator's."""
    if transport is None:
        transport = sensor_transport(config)
    devices = open_devices(config, transport=transport, faults=faults)
    loop = assemble(config, devices)
    loop_settings = runner_settings(config, realtime=False)
    return ClosedLoopParts(loop, loop_settings, turn_limit_ticks(config), turn_rad(config))


class TurnRecorder(LoopObserver):
    """Records the control ticks of a turn of ``parts`` (truth next to the controller's
    signals, rows of ``_RECORD`` every ``record_every`` ticks) and the notable events (the
    supervisor's notices among them); with ``log``, the truth of every tick too."""

    name = "recording"

    def __init__(self, parts: ClosedLoopParts, rows: int, record_every: int, log=None) -> None:
        self.plant, self.log = parts.world.plant, log
        self.rows, self.record_every = rows, record_every
        self._wrist_wrench = getattr(self.plant, "wrist_wrench", None)  # worlds with a wrist F/T
        self.supervisor, self.pipeline = parts.supervisor, parts.pipeline
        self._notices_seen = 0
        # One float row per recorded tick (columns of _RECORD, booleans as 0.0 / 1.0).
        self.table = np.zeros((rows, _RECORD_WIDTH))
        self.row = 0
        self.events: list[str] = []
        self._alarm_reported = False

    def on_tick(self, record: TickRecord) -> None:
        if record.state is None:  # the arm never answered: nothing to put next to the truth
            return
        plant = self.plant
        if self.log is not None:
            truth = plant.truth()
            self.log.truth(truth.t, truth.n, truth.tilt_rad, truth.offset_m, truth.alpha_rad)
            wrist = self._wrist_wrench
            wrench = None if wrist is None else np.concatenate(wrist())
            self.log.sensing(truth.t, record.state.tau, wrench)
        notices = self.supervisor.notices
        if len(notices) > self._notices_seen:
            self.events += [f"t = {t:.3f} s: {text}" for t, text in notices[self._notices_seen :]]
            self._notices_seen = len(notices)
        result = record.result
        if result is None:
            if self.row == 0 and record.stopping and self.rows > 0:
                self._stop_row(record)  # stopped before any control tick: keep that tick
            return
        if self.row >= self.rows:
            return
        estimate, out = result.estimate, result.output
        if estimate.alarm and not self._alarm_reported:
            # A baseline's alarm that does not stop it arrives as the supervisor's notice.
            if self.supervisor.stops_on_estimator_alarm:
                self.events.append(f"t = {plant.t:.3f} s: estimator alarm: {estimate.alarm_reason}")
            self._alarm_reported = True
        if not out.ok and len(self.events) < 50:
            self.events.append(f"t = {plant.t:.3f} s: QP fallback: {out.status}")
        if record.k % self.record_every == 0:
            self._write_row(estimate.ready, out.ok, result.command.q, estimate.n_valve)

    def _write_row(self, ready: bool, ok: bool, q_ref, n_estimate) -> None:
        truth = self.plant.truth()
        fx, fy, _ = truth.force_valve_N.tolist()
        scalars = (truth.t, truth.tilt_rad, math.hypot(fx, fy), truth.alpha_rad, ready, ok)
        vectors = (truth.n, truth.offset_m, truth.tau_valve_Nm, truth.q, q_ref, n_estimate)
        self.table[self.row] = np.concatenate((scalars, *vectors))
        self.row += 1

    def _stop_row(self, record: TickRecord) -> None:
        q_ref = self.plant.truth().q if record.command is None else record.command.q
        estimate = self.pipeline.snapshot().estimate
        self._write_row(estimate.ready, True, q_ref, estimate.n_valve)

    def columns(self) -> dict[str, NDArray[np.float64]]:
        return {name: self.table[: self.row, cols].copy() for name, cols in _RECORD.items()}


def run_closed_loop(
    config: AlignConfig,
    *,
    transport: str | None = None,
    faults: Any = None,
    record_every: int = 1,
    log=None,
    loop_settings: RunnerSettings | None = None,
    on_world: Callable[[Any], Sequence[LoopObserver]] | None = None,
) -> ClosedLoopRun:
    """Run one closed-loop turn of ``config`` in lockstep with the world; the recorded arrays.

    ``transport`` / ``faults``: as :func:`prepare_closed_loop`. ``log``: an open
    :class:`align_ctrl.runlog.ClosedLoopLogWriter` (every tick, the smooth stop included).
    ``loop_settings`` replaces ``[runner]``'s. ``on_world(world)`` is called before the loop;
    the observers it returns watch the loop after the recording (e.g. `sim --view`)."""
    parts = prepare_closed_loop(config, transport=transport, faults=faults)
    try:
        recorder = TurnRecorder(parts, parts.ticks // record_every + 1, record_every, log)
        observers = [recorder] if log is None else [RunLogObserver(log, parts.pipeline), recorder]
        if on_world is not None:
            observers += on_world(parts.world)
        for driver in (parts.arm, parts.sensor):
            driver.configure()
            driver.activate()
        loop = parts.loop.run(
            (parts.ticks + 1) * parts.world.dt,
            loop_settings or parts.loop_settings,
            turn_rad=parts.turn_rad,
            observers=observers,
        )
    finally:
        parts.close()
    events = recorder.events[:50]  # then the stop, always kept
    stop_time_s = None
    if loop.stop_reason is not None:
        tripped = parts.supervisor.tripped_at
        stop_time_s = float(
            tripped if tripped is not None and math.isfinite(tripped) else loop.t_end
        )
        events.append(f"t = {stop_time_s:.3f} s: supervisor stop: {loop.stop_reason}")
    column = recorder.columns()
    for name in ("estimate_ready", "qp_ok"):
        column[name] = column[name] != 0.0
    return ClosedLoopRun(
        controller=config.controller.mode,
        **column,
        wall_s=loop.wall_s,
        events=events,
        stop_reason=loop.stop_reason,
        stop_time_s=stop_time_s,
        loop=loop,
        refits_in_worker=parts.pipeline.snapshot().refits_in_worker,
    )


def to_record(run: ClosedLoopRun, q_lower: NDArray, q_upper: NDArray):
    """The run as an :class:`align_ctrl.metrics.ClosedLoopRecord` (metrics and plots)."""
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
        supervisor_stops=() if run.stop_reason is None else (run.stop_reason,),
    )
