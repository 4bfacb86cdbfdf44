"""What the control loop shows the outside: a :class:`TickRecord` per tick and a
:class:`LoopResult` at the end, given to its :class:`LoopObserver` s — the run log
(:class:`RunLogObserver`), a caller's recording, the timing (:class:`TimingObserver`)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from align_ctrl.deadlines import finite_or_none, stats_us
from align_ctrl.pipeline import AlignmentPipeline, TickResult
from align_ctrl.signals import JointCommand, JointState, WrenchReading


def _finite_stats(values: np.ndarray) -> dict[str, float | None]:
    return {k: finite_or_none(v) for k, v in stats_us(values).items()}


@dataclass
class LoopResult:
    """How a run ended and how well it kept time.

    ``stop_reason``: None when the run completed, else the supervisor's reason; ``stop_time_s``:
    when it tripped, s since the start. ``t_start``, ``t_end``: loop time (the arm state's stamp)
    of the first and last tick, s. Per tick: ``lateness_s``, start minus deadline (zeros in
    lockstep), and ``compute_s``, wall time from read to the end of the observers.
    ``deadline_misses``: deadlines no tick started within one period of; ``late_ticks``: the
    ticks after such runs; ``longest_miss_run``. ``realtime``: what
    :func:`align_ctrl.realtime.realtime_setup` obtained; ``events``: ``(t_s, level, text)``
    since the start; ``watchdog``: what the watchdog did (None: it did not fire).
    """

    ticks: int
    control_ticks: int
    stop_ticks: int
    stop_reason: str | None
    t_end: float
    lateness_s: np.ndarray
    compute_s: np.ndarray
    deadline_misses: int
    late_ticks: int = 0
    longest_miss_run: int = 0
    realtime_clock: bool = False
    rate_hz: float = math.nan
    t_start: float = math.nan
    stop_time_s: float | None = None
    wall_s: float = math.nan  # the whole loop, world steps (the simulated plant) included
    realtime: dict[str, Any] = field(default_factory=dict)
    events: list[tuple[float, str, str]] = field(default_factory=list)
    watchdog: dict[str, Any] | None = None

    def since_start(self, t: float | None) -> float | None:
        """Loop time ``t`` as s since the run started (None when either is unknown)."""
        if t is None or not (math.isfinite(t) and math.isfinite(self.t_start)):
            return None
        return t - self.t_start

    def timing_summary(self) -> dict[str, Any]:
        """Median / p99 / max of lateness and compute time, µs; the misses."""
        return {
            "ticks": self.ticks,
            "deadline_misses": self.deadline_misses,
            "late_ticks": self.late_ticks,
            "longest_miss_run": self.longest_miss_run,
            "lateness": stats_us(self.lateness_s),
            "compute": stats_us(self.compute_s),
        }

    def timing_report(self) -> dict[str, Any]:
        """The run's timing as ``run`` and ``sim`` report it (docs/closed_loop.md, "Timing");
        in lockstep there are no deadlines: their figures are None."""
        deadlines = self.ticks + self.deadline_misses
        deadline_figures = {
            "deadlines": deadlines,
            "deadline_misses": self.deadline_misses,
            "deadline_miss_fraction": self.deadline_misses / deadlines if deadlines else None,
            "longest_miss_run": self.longest_miss_run,
            "late_ticks": self.late_ticks,
            "lateness_us": _finite_stats(self.lateness_s),
        }
        return {
            "clock": "real time" if self.realtime_clock else "lockstep",
            "rate_hz": self.rate_hz,
            **{k: v if self.realtime_clock else None for k, v in deadline_figures.items()},
            "compute_us": _finite_stats(self.compute_s),
        }


@dataclass(slots=True)
class TickRecord:
    """One tick as the observers see it, after the write phase (read it, do not change it).

    ``t``: loop time, s (NaN before the first state); ``reading``: the newest F/T sample (None:
    nothing new); ``result``: the controller's tick (None while stopping or when it did not
    run); ``command``: the references (None if none could be made); ``lateness_s``: start −
    deadline; ``started_s``: :func:`time.perf_counter` at the start of the read phase.
    """

    k: int
    t: float
    state: JointState | None
    reading: WrenchReading | None
    result: TickResult | None
    command: JointCommand | None
    stopping: bool
    lateness_s: float
    started_s: float


class LoopObserver:
    """Watches :func:`align_ctrl.loop.run_control_loop`; override what you need.

    ``on_tick`` runs inside each tick after the write (its time is compute time); an observer
    whose ``on_tick`` raises is detached and the loop stops smoothly with ``"<name> failed:
    <error>"``. Exceptions from ``on_event`` and ``on_end`` are ignored.
    """

    name = "observer"  # how a failure of this observer reads in the stop reason

    def on_tick(self, record: TickRecord) -> None:
        """One tick happened."""

    def on_event(self, t: float, level: str, text: str) -> None:
        """Something happened at loop time ``t`` (s); ``level`` info / warning / error."""

    def on_end(self, result: LoopResult) -> None:
        """The run ended (servoing has stopped)."""


class TimingObserver(LoopObserver):
    """Per tick lateness and compute time (s), for ``capacity`` ticks; the loop runs one, last,
    so that ``compute`` covers read → write and every other observer."""

    name = "timing"

    def __init__(self, capacity: int) -> None:
        self.lateness_s = np.zeros(capacity)
        self.compute_s = np.zeros(capacity)

    def on_tick(self, record: TickRecord) -> None:
        self.compute_s[record.k] = time.perf_counter() - record.started_s
        self.lateness_s[record.k] = record.lateness_s


class RunLogObserver(LoopObserver):
    """Writes every tick and event to an open :class:`align_ctrl.runlog.ClosedLoopLogWriter`,
    times in s since the first tick; ``pipeline`` gives the stop ticks' references. A failed
    write stops the loop smoothly (``"log write failed: ..."``)."""

    name = "log write"

    def __init__(self, log, pipeline: AlignmentPipeline) -> None:
        self.log, self.pipeline = log, pipeline
        self.t0 = math.nan  # loop time of the first tick with a state

    def on_tick(self, record: TickRecord) -> None:
        state, reading, result = record.state, record.reading, record.result
        if state is None:
            return
        if math.isnan(self.t0):
            self.t0 = state.t
        cost_us = 1e6 * (time.perf_counter() - record.started_s)
        log, t0 = self.log, self.t0
        t = state.t - t0
        if result is not None:
            q_ref, dq_ref = result.command.q, result.command.dq
            ok, status = result.output.ok, result.output.status
        else:  # a stop tick: the references Ruckig is at
            now = self.pipeline.snapshot()
            q_ref, dq_ref, ok, status = now.q_ref, now.dq_ref, False, "stopping"
        log.tick(t, state.q, state.dq, q_ref, dq_ref, ok, status, cost_us)
        if reading is not None:
            log.wrench(reading.t - t0, reading.wrench_sensor, reading.sequence, reading.valid)
        if result is not None:
            e = result.estimate
            std = np.sqrt(np.clip(np.diag(e.n_cov), 0.0, None))
            bias, axis = e.bias_torque_xy_Nm, e.valve_axis_base
            log.estimate(t, e.n_valve, std, e.ready, e.alarm, e.alarm_reason, bias, axis)

    def on_event(self, t: float, level: str, text: str) -> None:
        self.log.event(t - self.t0 if math.isfinite(self.t0) else t, level, text)

    def on_end(self, result: LoopResult) -> None:
        self.log.flush()
