"""The control loop: read → supervise → update → write, at 1 kHz from Python.

:func:`run_control_loop` drives any :class:`hw.interfaces.Arm` and
:class:`hw.interfaces.WrenchSensor` (it needs only their methods, so it imports neither) with an :class:`align_ctrl.pipeline.AlignmentPipeline`
under an :class:`align_ctrl.supervisor.Supervisor`. Two clocks:

* **real time** (``RunnerSettings.realtime=True``): ticks on absolute deadlines
  ``t0 + k·dt`` of ``time.monotonic`` — sleep until shortly before the deadline, then spin —
  so lateness never accumulates; a tick that starts later than one period after its
  deadline is a *miss*, and the loop skips ahead to the next future deadline instead of
  bursting. Set-up asks for what the OS permits and falls back quietly: ``gc.freeze()`` after
  set-up (and the collector off during the loop, collected once afterwards), timer slack
  1 µs (``prctl``), ``SCHED_FIFO`` priority, CPU affinity. What was granted is reported.
* **lockstep** (``realtime=False``): no sleeping; after each write the caller's
  ``world_step`` advances the world (the simulated plant, the device emulators) by one
  period. Deterministic, and as fast as the machine goes (CI, gain studies).

Faults never raise out of the loop: a driver or controller exception, a supervisor trip, a
failed log write or Ctrl-C all switch the loop to the smooth stop (Ruckig to zero velocity,
:meth:`AlignmentPipeline.stop_step`), which runs until the references are at rest; then
servoing ends and the reason is returned, logged and flushed.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from align_ctrl.pipeline import AlignmentPipeline, TickResult
from align_ctrl.signals import JointCommand, JointState, WrenchReading
from align_ctrl.supervisor import Supervisor

__all__ = [
    "LoopResult",
    "RunnerSettings",
    "realtime_setup",
    "run_control_loop",
    "runner_settings",
]

_PR_SET_TIMERSLACK = 29  # linux/prctl.h


@dataclass(frozen=True)
class RunnerSettings:
    """How the loop keeps time (built from ``[runner]`` by :func:`runner_settings`).

    Attributes:
        rate_hz: Control rate, Hz.
        realtime: Absolute wall-clock deadlines (True) or lockstep with ``world_step``.
        spin_s: Real time: sleep until this long before the deadline, then busy-wait, s.
        sched_fifo_priority: SCHED_FIFO priority to request (None: leave the scheduler).
        cpu: CPU to pin the loop to (None: leave the affinity).
        freeze_gc: ``gc.freeze()`` after set-up and no automatic collection in the loop.
        timer_slack_ns: Timer slack to request via ``prctl`` (Linux), ns.
        max_stop_s: Longest smooth stop before servoing is left anyway, s.
    """

    rate_hz: float
    realtime: bool
    spin_s: float
    sched_fifo_priority: int | None
    cpu: int | None
    freeze_gc: bool
    timer_slack_ns: int
    max_stop_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"RunnerSettings.rate_hz must be > 0; got {self.rate_hz}")
        if not 0 <= self.spin_s < 1.0 / self.rate_hz:
            raise ValueError("RunnerSettings.spin_s must be in [0, one period)")
        if not self.max_stop_s > 0:
            raise ValueError("RunnerSettings.max_stop_s must be > 0 s")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


@dataclass
class LoopResult:
    """How a run ended and how well it kept time.

    ``stop_reason``: None when the run completed its duration, else the supervisor's reason.
    ``lateness_s``: per tick, start time minus deadline (real time; zeros in lockstep).
    ``compute_s``: per tick, wall time from read to the end of write (and logging).
    ``deadline_misses``: ticks started more than one period late (skipped deadlines count
    once each). ``realtime``: what :func:`realtime_setup` obtained.
    """

    ticks: int
    control_ticks: int
    stop_ticks: int
    stop_reason: str | None
    t_end: float
    lateness_s: np.ndarray
    compute_s: np.ndarray
    deadline_misses: int
    skipped_deadlines: int
    wall_s: float = math.nan  # the whole loop, world steps (the simulated plant) included
    realtime: dict[str, Any] = field(default_factory=dict)
    events: list[tuple[float, str, str]] = field(default_factory=list)

    def timing_summary(self) -> dict[str, float]:
        """Median / p99 / max of lateness and compute time, µs; misses."""

        def stats(values: np.ndarray) -> dict[str, float]:
            if values.size == 0:
                return {"median_us": math.nan, "p99_us": math.nan, "max_us": math.nan}
            us = 1e6 * values
            return {
                "median_us": float(np.median(us)),
                "p99_us": float(np.percentile(us, 99)),
                "max_us": float(us.max()),
            }

        return {
            "ticks": self.ticks,
            "deadline_misses": self.deadline_misses,
            "skipped_deadlines": self.skipped_deadlines,
            "lateness": stats(self.lateness_s),
            "compute": stats(self.compute_s),
        }


def realtime_setup(settings: RunnerSettings) -> dict[str, Any]:
    """Ask the OS for what a 1 kHz loop wants; never raise. Returns what was granted."""
    granted: dict[str, Any] = {"sched_fifo": False, "timer_slack_ns": None, "cpu": None}
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_TIMERSLACK, int(settings.timer_slack_ns), 0, 0, 0) == 0:
                granted["timer_slack_ns"] = int(settings.timer_slack_ns)
    if settings.sched_fifo_priority is not None and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(
                0, os.SCHED_FIFO, os.sched_param(int(settings.sched_fifo_priority))
            )
            granted["sched_fifo"] = True
            granted["priority"] = int(settings.sched_fifo_priority)
        except (OSError, ValueError) as error:  # not permitted here: run without it
            granted["sched_fifo_error"] = str(error)
    if settings.cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {int(settings.cpu)})
            granted["cpu"] = int(settings.cpu)
        except OSError as error:
            granted["cpu_error"] = str(error)
    return granted


def _restore_scheduler(granted: dict[str, Any]) -> None:
    if granted.get("sched_fifo"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


class _DeadlineClock:
    """Absolute deadlines ``t0 + k·dt`` on ``time.monotonic``: sleep, then spin."""

    def __init__(self, dt: float, spin_s: float) -> None:
        self.dt, self.spin_s = dt, spin_s
        self.t0 = time.monotonic()
        self.k = 0
        self.skipped = 0

    def wait(self) -> tuple[float, bool]:
        """Wait for the next deadline; returns (lateness s, missed)."""
        deadline = self.t0 + self.k * self.dt
        now = time.monotonic()
        if deadline - now > self.spin_s:
            time.sleep(deadline - now - self.spin_s)
        while (now := time.monotonic()) < deadline:
            pass
        lateness = now - deadline
        missed = lateness > self.dt
        if missed:  # skip the deadlines already gone instead of bursting to catch up
            behind = int(lateness / self.dt)
            self.k += behind
            self.skipped += behind
        self.k += 1
        return lateness, missed


def runner_settings(config, realtime: bool) -> RunnerSettings:
    """The loop's clock from ``[runner]`` of an :class:`align_ctrl.config.AlignConfig`;
    ``realtime`` is the command's choice (``run``: wall clock; ``sim``, ``--lockstep``: the
    world's steps)."""
    rc = config.runner
    return RunnerSettings(
        rate_hz=rc.rate_hz,
        realtime=realtime,
        spin_s=rc.spin_s,
        sched_fifo_priority=rc.sched_fifo_priority,
        cpu=rc.cpu,
        freeze_gc=rc.freeze_gc,
        timer_slack_ns=rc.timer_slack_ns,
        max_stop_s=rc.max_stop_s,
    )


def run_control_loop(
    arm,
    sensor,
    pipeline: AlignmentPipeline,
    supervisor: Supervisor,
    duration_s: float,
    settings: RunnerSettings,
    world_step: Callable[[], None] | None = None,
    on_tick: Callable[[int, JointState, WrenchReading | None, TickResult | None], None]
    | None = None,
    log=None,
    move: bool = True,
) -> LoopResult:
    """Run the loop for ``duration_s`` of loop time (then stop smoothly), or until the
    supervisor trips. ``arm`` and ``sensor`` must be started (servoing / streaming) by the
    caller; this function leaves servoing at the end. ``world_step`` advances the simulated
    world one period after each write (lockstep: as fast as it goes; real time: a simulation
    paced by the wall clock, as the runner benchmark uses). ``on_tick(k, state, reading, result)``
    is called after each write (``result`` None during the stop). ``log``: an open
    :class:`align_ctrl.runlog.ClosedLoopLogWriter`. ``move=False`` (dry run) streams, checks
    and logs but writes no command.
    """
    dt = settings.dt
    n_control = max(round(duration_s / dt), 0)
    n_stop_max = max(round(settings.max_stop_s / dt), 1)
    capacity = n_control + n_stop_max + 1
    lateness = np.zeros(capacity)
    compute = np.zeros(capacity)
    events: list[tuple[float, str, str]] = []

    def event(t: float, level: str, text: str) -> None:
        events.append((t, level, text))
        if log is not None:
            with contextlib.suppress(Exception):
                log.event(t, level, text)

    granted: dict[str, Any] = {}
    frozen = False
    if settings.realtime:
        granted = realtime_setup(settings)
    if settings.freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        frozen = True
    clock = _DeadlineClock(dt, settings.spin_s) if settings.realtime else None
    perf = time.perf_counter
    state: JointState | None = None
    misses = 0
    k = 0
    stop_k = 0
    control_ticks = 0
    stop_started = False
    t_now = math.nan
    wall_start = perf()
    frozen_ticks = 0  # ticks in a row whose arm state carried the same time stamp
    t_state_prev = math.nan
    stale_ticks = max(1, math.ceil(supervisor.settings.sensor_timeout_s / dt))
    try:
        while k < capacity:
            # Ctrl-C anywhere in a tick trips the supervisor; the following ticks then run the
            # stop like any other (timed, logged, counted). Further Ctrl-Cs change nothing: the
            # first reason is kept and the stop goes on to rest.
            try:
                if clock is not None:
                    late, missed = clock.wait()
                    lateness[k] = late
                    misses += missed
                start = perf()
                reading = None
                result = None
                command = None  # what this tick sends: set once, never a second Ruckig step
                try:
                    try:
                        state = arm.read()
                    except Exception as error:
                        t_err = t_now if state is None else state.t
                        supervisor.trip(t_err, f"arm read failed: {_what(error)}")
                    if state is not None:
                        t_now = state.t
                        # A driver that lost its link keeps returning its last state (it never
                        # raises from read/write); its stamp stops moving. Count on the loop's
                        # own ticks, since every time check of the supervisor uses that stamp.
                        frozen_ticks = frozen_ticks + 1 if t_now == t_state_prev else 0
                        t_state_prev = t_now
                        if frozen_ticks >= stale_ticks:
                            stale = f"arm feedback stale: the same state for {frozen_ticks} ticks"
                            supervisor.trip(t_now, stale)
                    if getattr(arm, "faulted", False):
                        reason = getattr(arm, "fault_reason", "") or "unknown"
                        supervisor.trip(t_now, f"arm fault: {reason}")
                    try:
                        reading = sensor.read()
                    except Exception as error:
                        supervisor.trip(t_now, f"sensor read failed: {_what(error)}")
                    if not supervisor.tripped and k >= n_control:
                        supervisor.trip(t_now, "completed")  # the normal end: stop smoothly too
                    if not supervisor.tripped and state is not None:
                        supervisor.check_inputs(state, reading)
                    if not supervisor.tripped and state is not None:
                        result = pipeline.update(state, reading)
                        command = result.command  # Ruckig-limited: sent even if a check trips now
                        control_ticks += 1
                        supervisor.check_result(t_now, result)
                    if supervisor.tripped:
                        if not stop_started:
                            stop_started = True
                            level = "info" if supervisor.reason == "completed" else "error"
                            event(t_now, level, f"stopping: {supervisor.reason}")
                        if command is None:  # the stop starts on a tick Ruckig has not stepped yet
                            command = pipeline.stop_step(t_now)
                            stop_k += 1
                    if move:
                        arm.write(command)
                except Exception as error:  # a bug in a piece: the stop path must still run
                    supervisor.trip(t_now, f"loop exception: {_what(error)}")
                    with contextlib.suppress(Exception):
                        if command is None:
                            command = pipeline.stop_step(t_now)
                            stop_k += 1
                        if move:
                            arm.write(command)  # resend this tick's reference, never step twice
                    if not stop_started:
                        stop_started = True
                        event(t_now, "error", f"stopping: {supervisor.reason}")
                if log is not None and state is not None:
                    try:
                        _log_tick(log, state, reading, result, pipeline, 1e6 * (perf() - start))
                    except Exception as error:  # disk full, closed file...: stop, keep the rest
                        log = None
                        supervisor.trip(t_now, f"log write failed: {_what(error)}")
                if on_tick is not None and state is not None:
                    try:
                        on_tick(k, state, reading, result)
                    except Exception as error:
                        supervisor.trip(t_now, f"on_tick failed: {_what(error)}")
                compute[k] = perf() - start
                k += 1
                if world_step is not None:
                    try:
                        world_step()
                    except Exception as error:  # the simulated world or an emulator broke
                        supervisor.trip(t_now, f"world step failed: {_what(error)}")
                # A dry run sent nothing, so there is nothing to bring to rest.
                if stop_started and (not move or pipeline.stopped or stop_k >= n_stop_max):
                    break
            except KeyboardInterrupt:
                if not stop_started:
                    supervisor.trip(t_now, "interrupted (Ctrl-C)")
                    event(t_now, "warning", "interrupted: smooth stop")
    finally:
        if frozen:
            gc.enable()
            gc.unfreeze()
        if settings.realtime:
            _restore_scheduler(granted)
        with contextlib.suppress(Exception):
            arm.stop_servoing()
    wall_s = perf() - wall_start
    reason = supervisor.reason
    if not move:
        event(t_now, "info", "dry run ended: no command was sent")
    elif pipeline.stopped:
        event(t_now, "info", "at rest; servoing stopped")
    else:
        event(t_now, "error", "stop did not reach rest within max_stop_s; servoing stopped")
    if log is not None:
        with contextlib.suppress(Exception):
            log.flush()
    return LoopResult(
        ticks=k,
        control_ticks=control_ticks,
        stop_ticks=stop_k,
        stop_reason=None if reason == "completed" else reason,
        t_end=t_now,
        lateness_s=lateness[:k],
        compute_s=compute[:k],
        deadline_misses=misses,
        skipped_deadlines=clock.skipped if clock is not None else 0,
        wall_s=wall_s,
        realtime=granted,
        events=events,
    )


def _what(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"


def _log_tick(log, state, reading, result, pipeline, cost_us) -> None:
    t = state.t
    if result is not None:
        command, out, estimate = result.command, result.output, result.estimate
        ok, status = out.ok, out.status
    else:
        command = JointCommand(t=t, q=pipeline.smoother.q, dq=pipeline.smoother.dq)
        estimate = pipeline.estimator.latest()
        ok, status = False, "stopping"
    log.tick(t, state.q, state.dq, command.q, command.dq, ok, status, cost_us)
    if reading is not None:
        log.wrench(reading.t, reading.wrench_sensor, reading.sequence, reading.valid)
    if result is not None:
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
