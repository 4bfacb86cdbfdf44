"""The closed loop on the simulated world: read → estimate → QP → Ruckig → write → step.

One run = one configuration: the world (``[world]``: misalignment, offset, valve, sensor
errors) and the controller (``[controller] mode``, :mod:`align_ctrl.modes`; its beliefs and
tuning).

The controller sees what a real one would: joint readings, the F/T samples, its own
(calibrated, possibly wrong) model and the nominal sensor mounting. The world's truth is
recorded next to it, for the evaluation only.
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

__all__ = [
    "ClosedLoopParts",
    "ClosedLoopRun",
    "prepare_closed_loop",
    "run_closed_loop",
    "sensor_transport",
    "to_record",
    "turn_limit_ticks",
    "turn_rad",
    "turn_ticks",
]


@dataclass
class ClosedLoopRun:
    """Per-tick arrays of one run plus its wall time (s).

    The arrays hold the control ticks; a run the supervisor stopped before its first control
    tick holds the one tick it stopped at instead (the truth then, the stop's reference, the
    estimate as it was; ``qp_ok`` True: no QP ran, none failed), so that every run has its
    figures. ``stop_reason`` / ``stop_time_s``: the supervisor's reason and the loop time (s)
    it tripped at, both None when the turn completed.
    """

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
    stop_time_s: float | None = None  # when the supervisor tripped, s; None when completed
    loop: Any = None  # align_ctrl.observers.LoopResult: timing, events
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


def turn_ticks(config: AlignConfig) -> int:
    """Control ticks of ``[runner] turns`` at ``[controller] turn_rate_rad_s``."""
    turn = abs(config.runner.turns) * 2.0 * math.pi / abs(config.controller.turn_rate_rad_s)
    return round(turn / config.runner.dt)


def turn_limit_ticks(config: AlignConfig) -> int:
    """The most control ticks a turn may take: ``[runner] max_turn_time_factor`` × its
    nominal :func:`turn_ticks` (the torque governor slows a turn near the sensor's range)."""
    return math.ceil(config.runner.max_turn_time_factor * turn_ticks(config))


def turn_rad(config: AlignConfig) -> float:
    """The gripper rotation that completes ``[runner] turns``, rad."""
    return abs(config.runner.turns) * 2.0 * math.pi


@dataclass
class ClosedLoopParts:
    """One closed-loop run as built from the configuration (nothing runs yet): the assembled
    loop (:func:`align_ctrl.assembly.assemble`: the world, its sensor as the loop reads it,
    the controller, its supervisor), the loop's clock, the most control ticks the turn may
    take and the rotation that completes it."""

    loop: Loop
    loop_settings: RunnerSettings
    ticks: int
    turn_rad: float

    @property
    def world(self) -> Any:
        return self.loop.devices.world

    @property
    def arm(self) -> Any:  # the world's arm as the loop drives it (tapped by wrist sensing)
        return self.loop.arm

    @property
    def sensor(self) -> Any:
        return self.loop.sensor

    @property
    def pipeline(self) -> Any:
        return self.loop.pipeline

    @property
    def supervisor(self) -> Any:
        return self.loop.supervisor

    def close(self) -> None:
        self.loop.close()


def sensor_transport(config: AlignConfig) -> str:
    """How the simulated world's F/T samples reach the loop, from ``[hardware]``: in process
    (``sensor = "sim"``) or through the device emulator of ``sensor`` (``emulate_sensor``)."""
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
    """The loop of ``config`` on its simulated world (:mod:`align_ctrl.assembly`, as `run`
    builds it) — what `align-ctrl sim`, the studies and the benchmarks share. ``transport``
    (default: the one ``[hardware]`` names, :func:`sensor_transport`); ``faults``: the device
    emulator's."""
    if transport is None:
        transport = sensor_transport(config)
    devices = open_devices(config, transport=transport, faults=faults)
    loop = assemble(config, devices)
    loop_settings = runner_settings(config, realtime=False)
    return ClosedLoopParts(loop, loop_settings, turn_limit_ticks(config), turn_rad(config))


class TurnRecorder(LoopObserver):
    """The loop's recording observer: the control ticks of a turn, the world's truth next to
    the controller's signals, as rows of ``_RECORD`` every ``record_every`` ticks (``rows``
    at most), and the notable events; with ``log`` (an open run log), also the truth of
    every tick, the stop included (``/truth``). A stop before the first control tick is
    recorded as one row, the tick it stopped at (see :class:`ClosedLoopRun`).

    ``supervisor``: the loop's, for its notices (what did not stop the run, e.g. an estimator
    alarm in a baseline run); ``pipeline``: the loop's, for the estimate at such a stop."""

    name = "recording"

    def __init__(
        self, plant, rows: int, record_every: int, log=None, *, supervisor=None, pipeline=None
    ) -> None:
        self.plant, self.rows, self.record_every, self.log = plant, rows, record_every, log
        self._wrist_wrench = getattr(plant, "wrist_wrench", None)  # worlds with a wrist F/T
        self.supervisor, self.pipeline = supervisor, pipeline
        self._notices_seen = 0
        # One float row per recorded tick (one write per tick instead of twelve): columns of
        # _RECORD, booleans as 0.0 / 1.0.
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
            # What the robot senses itself (joint torques; the wrist F/T where the world has
            # one), for sensing away from the valve.
            wrist = self._wrist_wrench
            wrench = None if wrist is None else np.concatenate(wrist())
            self.log.sensing(truth.t, record.state.tau, wrench)
        supervisor = self.supervisor
        if supervisor is not None and len(supervisor.notices) > self._notices_seen:
            for t, text in supervisor.notices[self._notices_seen :]:
                self.events.append(f"t = {t:.3f} s: {text}")
            self._notices_seen = len(supervisor.notices)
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
            if supervisor is None or supervisor.stops_on_estimator_alarm:
                self.events.append(f"t = {plant.t:.3f} s: estimator alarm: {estimate.alarm_reason}")
            self._alarm_reported = True
        if not out.ok and len(self.events) < 50:
            self.events.append(f"t = {plant.t:.3f} s: QP fallback: {out.status}")
        if record.k % self.record_every == 0:
            self._write_row(estimate.ready, out.ok, result.command.q, estimate.n_valve)

    def _write_row(self, ready: bool, ok: bool, q_ref, n_estimate) -> None:
        truth = self.plant.truth()
        fx, fy, _ = truth.force_valve_N.tolist()
        scalars = (
            truth.t,
            truth.tilt_rad,
            math.hypot(fx, fy),
            truth.alpha_rad,
            float(ready),
            float(ok),
        )
        self.table[self.row] = np.concatenate(
            (scalars, truth.n, truth.offset_m, truth.tau_valve_Nm, truth.q, q_ref, n_estimate)
        )
        self.row += 1

    def _stop_row(self, record: TickRecord) -> None:
        """The tick a run stopped at before its first control tick (no controller result)."""
        truth_q = self.plant.truth().q
        q_ref = truth_q if record.command is None else record.command.q
        estimate = None if self.pipeline is None else self.pipeline.snapshot().estimate
        if estimate is None:
            self._write_row(False, True, q_ref, np.full(2, np.nan))
        else:
            self._write_row(estimate.ready, True, q_ref, estimate.n_valve)

    def columns(self) -> dict[str, NDArray[np.float64]]:
        """The recorded rows, one array per name of ``_RECORD``."""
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
    """Run one closed-loop turn of ``config``; returns the recorded arrays (truth, signals).

    ``transport``: how the F/T samples reach the loop (default: what ``[hardware]`` says, see
    :func:`sensor_transport`; ``sim``: in process; ``netft-udp`` /
    ``netft-can``: through the device emulator and the real driver, with optional
    :class:`sim.faults.FaultSpec` ``faults``). ``log``: an open
    :class:`align_ctrl.runlog.ClosedLoopLogWriter` that receives every tick. The loop is
    :func:`align_ctrl.loop.run_control_loop` in lockstep with the world (``loop_settings``
    replaces the one of ``[runner]``, e.g. for the benchmarks), under the safety supervisor;
    after the turn it stops smoothly (not recorded: the arrays hold the control ticks; the
    log holds everything). ``on_world``: called once with the built world before the loop
    starts (e.g. `sim --snapshot` renders the start); the observers it returns watch the loop
    after the recording (e.g. `sim --view`'s viewer).
    """
    controller = config.controller.mode
    parts = prepare_closed_loop(config, transport=transport, faults=faults)
    world, pipeline, supervisor = parts.world, parts.pipeline, parts.supervisor
    plant, dt = world.plant, world.dt
    try:
        ticks = parts.ticks
        recorder = TurnRecorder(
            plant,
            ticks // record_every + 1,
            record_every,
            log,
            supervisor=supervisor,
            pipeline=pipeline,
        )
        observers = [recorder] if log is None else [RunLogObserver(log, pipeline), recorder]
        if on_world is not None:
            observers += on_world(world)
        for driver in (parts.arm, parts.sensor):
            driver.configure()
            driver.activate()
        loop = parts.loop.run(
            (ticks + 1) * dt,
            loop_settings or parts.loop_settings,
            turn_rad=parts.turn_rad,
            observers=observers,
        )
    finally:
        parts.close()
    events = recorder.events[:50]  # then the stop, always kept
    stop_time_s = None
    if loop.stop_reason is not None:
        stop_time_s = supervisor.tripped_at
        if stop_time_s is None or not math.isfinite(stop_time_s):
            stop_time_s = loop.t_end
        stop_time_s = float(stop_time_s)
        events.append(f"t = {stop_time_s:.3f} s: supervisor stop: {loop.stop_reason}")
    column = recorder.columns()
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
        events=events,
        stop_reason=loop.stop_reason,
        stop_time_s=stop_time_s,
        loop=loop,
        refits_in_worker=pipeline.snapshot().refits_in_worker,
    )


def to_record(run: ClosedLoopRun, q_lower: NDArray, q_upper: NDArray):
    """The run as an :class:`align_ctrl.metrics.ClosedLoopRecord` (for metrics and plots;
    a supervisor stop is its ``supervisor_stops``)."""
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
