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

__all__ = ["LoopObserver", "LoopResult", "RunLogObserver", "TickRecord", "TimingObserver"]


@dataclass
class LoopResult:
    """How a run ended and how well it kept time.

    ``stop_reason``: None when the run completed its duration, else the supervisor's reason.
    ``stop_time_s``: when the supervisor tripped, s since the run started (None when it
    completed, or when no tick had a time). ``t_start``, ``t_end``: the loop time (the arm
    state's stamp) of the first and the last tick, s.
    ``lateness_s``: per tick, start time minus its deadline (real time; zeros in lockstep).
    ``compute_s``: per tick, wall time from read to the end of the observers (write, logging,
    recording; not the world step).
    ``deadline_misses``: deadlines no tick started within one period of (real time): the arm
    got no new command for them; ``late_ticks``: the ticks that started that late, each after
    a run of misses; ``longest_miss_run``: the longest such run.
    ``realtime``: what :func:`align_ctrl.realtime.realtime_setup` obtained (with the watchdog
    and the signals).
    ``events``: ``(t_s, level, text)``, t_s in s since the run started.
    ``watchdog``: what the watchdog did (None: it did not fire, or there was none).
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
        """The run's timing as ``run`` and ``sim`` report it (keys: docs/closed_loop.md,
        "Timing"); ``deadlines`` = the loop's ticks + ``deadline_misses``. In lockstep there
        are no deadlines: their figures are None."""
        compute = stats_us(self.compute_s)
        out: dict[str, Any] = {
            "clock": "real time" if self.realtime_clock else "lockstep",
            "rate_hz": self.rate_hz,
            "deadlines": None,
            "deadline_misses": None,
            "deadline_miss_fraction": None,
            "longest_miss_run": None,
            "late_ticks": None,
            "lateness_us": None,
            "compute_us": {k: finite_or_none(v) for k, v in compute.items()},
        }
        if self.realtime_clock:
            deadlines = self.ticks + self.deadline_misses
            out.update(
                deadlines=deadlines,
                deadline_misses=self.deadline_misses,
                deadline_miss_fraction=self.deadline_misses / deadlines if deadlines else None,
                longest_miss_run=self.longest_miss_run,
                late_ticks=self.late_ticks,
                lateness_us={k: finite_or_none(v) for k, v in stats_us(self.lateness_s).items()},
            )
        return out


@dataclass(slots=True)
class TickRecord:
    """One tick as the observers see it, after the write phase (read it, do not change it).

    ``k``: tick index from 0; ``t``: loop time, s (the arm state's stamp; NaN before the
    first state); ``state``: the arm's joint state (None only while the arm never delivered
    one); ``reading``: the newest F/T sample (None: nothing new); ``result``: the controller's
    tick (None while stopping, or when it did not run); ``command``: this tick's references
    (None if none could be made); ``stopping``: the smooth stop is under way;
    ``lateness_s``: start − deadline (0 in lockstep); ``started_s``:
    :func:`time.perf_counter` at the start of the read phase (an observer's
    ``perf_counter() − started_s`` is the tick's cost so far, itself included).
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
    """Watches :func:`align_ctrl.loop.run_control_loop`; override what you need (every method
    is a no-op).

    ``on_tick`` runs once per tick after the write, in the order the observers were given,
    inside the tick (its time counts as compute time: keep it short); ``on_event`` for each
    event of the run (``level`` info / warning / error; e.g. ``"stopping: <reason>"``);
    ``on_end`` once with the result, after servoing ended. An observer whose ``on_tick``
    raises is detached and the loop stops smoothly with ``"<name> failed: <error>"``;
    exceptions from ``on_event`` and ``on_end`` are ignored (the run is over or stopping).
    """

    name = "observer"  # how a failure of this observer reads in the stop reason

    def on_tick(self, record: TickRecord) -> None:
        """One tick happened (see :class:`TickRecord`)."""

    def on_event(self, t: float, level: str, text: str) -> None:
        """Something happened at loop time ``t`` (s)."""

    def on_end(self, result: LoopResult) -> None:
        """The run ended (servoing has stopped)."""


class TimingObserver(LoopObserver):
    """Per tick lateness and compute time (s), preallocated for ``capacity`` ticks.

    The loop always runs one, last, so that ``compute`` covers read → write and every other
    observer (logging, recording) — what a tick costs the control period."""

    name = "timing"

    def __init__(self, capacity: int) -> None:
        self.lateness_s = np.zeros(capacity)
        self.compute_s = np.zeros(capacity)

    def on_tick(self, record: TickRecord) -> None:
        self.compute_s[record.k] = time.perf_counter() - record.started_s
        self.lateness_s[record.k] = record.lateness_s


class RunLogObserver(LoopObserver):
    """Writes every tick and event to an open :class:`align_ctrl.runlog.ClosedLoopLogWriter`
    (``/tick``, ``/wrench``, ``/estimate``, ``/event``) and flushes it at the end.

    Times are seconds since the run started: the loop time less that of the first tick (a
    real arm's stamps are the host clock). ``pipeline``: the loop's, for the references of the
    stop ticks (:meth:`AlignmentPipeline.snapshot`). A failed write stops the loop smoothly
    (``"log write failed: ..."``); what was written stays."""

    name = "log write"

    def __init__(self, log, pipeline: AlignmentPipeline) -> None:
        self.log, self.pipeline = log, pipeline
        self.t0 = math.nan  # loop time of the first tick with a state

    def on_tick(self, record: TickRecord) -> None:
        if record.state is not None:
            if math.isnan(self.t0):
                self.t0 = record.state.t
            cost_us = 1e6 * (time.perf_counter() - record.started_s)
            _log_tick(
                self.log,
                self.t0,
                record.state,
                record.reading,
                record.result,
                self.pipeline,
                cost_us,
            )

    def on_event(self, t: float, level: str, text: str) -> None:
        self.log.event(t - self.t0 if math.isfinite(self.t0) else t, level, text)

    def on_end(self, result: LoopResult) -> None:
        self.log.flush()


def _log_tick(log, t0, state, reading, result, pipeline, cost_us) -> None:
    t = state.t - t0
    if result is not None:
        q_ref, dq_ref = result.command.q, result.command.dq
        ok, status = result.output.ok, result.output.status
    else:  # a stop tick: the references Ruckig is at
        now = pipeline.snapshot()
        q_ref, dq_ref, ok, status = now.q_ref, now.dq_ref, False, "stopping"
    log.tick(t, state.q, state.dq, q_ref, dq_ref, ok, status, cost_us)
    if reading is not None:
        log.wrench(reading.t - t0, reading.wrench_sensor, reading.sequence, reading.valid)
    if result is not None:
        estimate = result.estimate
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
