"""The control loop: read → update → write, at 1 kHz from Python — on the robot, in the
simulation and in the benchmarks alike.

:func:`run_control_loop` drives any arm and wrench sensor that have what :class:`LoopArm` and
:class:`LoopSensor` state (the :class:`hw.interfaces.Arm` / :class:`hw.interfaces.WrenchSensor`
drivers; this package never imports ``hw``) with an
:class:`align_ctrl.pipeline.AlignmentPipeline` under an :class:`align_ctrl.supervisor.Supervisor`.
Each tick has explicit phases:

1. **read**: the arm's joint state and the newest F/T sample (failed reads, a frozen state
   and the drivers' ``faulted`` flags trip the supervisor);
2. **update**: the supervisor's checks and :meth:`AlignmentPipeline.update` — or, once
   tripped, :meth:`AlignmentPipeline.stop_step`;
3. **write**: ``arm.write`` of this tick's references;
4. **observe**: each :class:`LoopObserver` gets the :class:`TickRecord` — the MCAP run log
   (:class:`RunLogObserver`), a caller's recording (``sim.closed_loop``), the timing
   (:class:`TimingObserver`, built in, last);

then, in lockstep, ``world_step``. Two clocks:

* **real time** (``RunnerSettings.realtime=True``): ticks on absolute deadlines
  ``t0 + k·dt`` of ``time.monotonic`` — sleep until shortly before the deadline, then spin —
  so lateness never accumulates; a tick that starts later than one period after its
  deadline is a *miss*, and the loop skips ahead to the next future deadline instead of
  bursting. Set-up asks for what the OS permits and falls back quietly: ``gc.freeze()`` after
  set-up (and the collector off during the loop, collected once afterwards), timer slack
  1 µs (``prctl``), ``SCHED_FIFO`` priority, CPU affinity. What was granted is reported.
* **lockstep** (``realtime=False``): no sleeping; after each write and the observers the
  caller's ``world_step`` advances the world (the simulated plant, the device emulators) by
  one period. Deterministic, and as fast as the machine goes (CI, gain studies).

Faults never raise out of the loop: a driver or controller exception, a driver's fault flag,
a supervisor trip, a failing world step, a failing observer (e.g. a log write) or Ctrl-C all
switch the loop to the smooth stop (Ruckig to zero velocity), which runs until the
references are at rest; then the arm is deactivated and the reason is returned, given to
the observers (``on_event``, ``on_end``: the log is flushed).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from align_ctrl.pipeline import AlignmentPipeline, TickResult
from align_ctrl.signals import JointCommand, JointState, WrenchReading
from align_ctrl.supervisor import Supervisor

__all__ = [
    "LoopArm",
    "LoopObserver",
    "LoopResult",
    "LoopSensor",
    "RunLogObserver",
    "RunnerSettings",
    "TickRecord",
    "TimingObserver",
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
    ``compute_s``: per tick, wall time from read to the end of the observers (write, logging,
    recording; not the world step).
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


# -- what the loop needs from its devices -------------------------------------------------------
# align_ctrl never imports hw (hw implements these; tests/test_interfaces.py checks that every
# registered driver satisfies them), so the loop states its needs as protocols.


@runtime_checkable
class LoopArm(Protocol):
    """What :func:`run_control_loop` calls on an arm (:class:`hw.interfaces.Arm` has it)."""

    @property
    def faulted(self) -> bool:
        """A fault latched by the driver (watchdog, refused command): stop."""
        ...

    @property
    def fault_reason(self) -> str: ...

    def read(self) -> JointState: ...

    def write(self, command: JointCommand) -> None: ...

    def deactivate(self) -> None:
        """Leave servoing; the loop calls it once, at the end."""
        ...


@runtime_checkable
class LoopSensor(Protocol):
    """What :func:`run_control_loop` calls on a wrench sensor
    (:class:`hw.interfaces.WrenchSensor` has it)."""

    @property
    def faulted(self) -> bool: ...

    @property
    def fault_reason(self) -> str: ...

    def read(self) -> WrenchReading | None: ...


# -- observers ------------------------------------------------------------------------------------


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
    """Watches :func:`run_control_loop`; override what you need (every method is a no-op).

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

    ``pipeline``: the loop's, for the references and estimate of the stop ticks. A failed
    write stops the loop smoothly (``"log write failed: ..."``); what was written stays."""

    name = "log write"

    def __init__(self, log, pipeline: AlignmentPipeline) -> None:
        self.log, self.pipeline = log, pipeline

    def on_tick(self, record: TickRecord) -> None:
        if record.state is not None:
            cost_us = 1e6 * (time.perf_counter() - record.started_s)
            _log_tick(self.log, record.state, record.reading, record.result, self.pipeline, cost_us)

    def on_event(self, t: float, level: str, text: str) -> None:
        self.log.event(t, level, text)

    def on_end(self, result: LoopResult) -> None:
        self.log.flush()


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
        self.misses = 0  # ticks started more than one period late
        self.skipped = 0

    def wait(self) -> float:
        """Wait for the next deadline; returns the lateness, s."""
        deadline = self.t0 + self.k * self.dt
        now = time.monotonic()
        if deadline - now > self.spin_s:
            time.sleep(deadline - now - self.spin_s)
        while (now := time.monotonic()) < deadline:
            pass
        lateness = now - deadline
        if lateness > self.dt:  # skip the deadlines already gone instead of bursting to catch up
            behind = int(lateness / self.dt)
            self.k += behind
            self.skipped += behind
            self.misses += 1
        self.k += 1
        return lateness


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
    arm: LoopArm,
    sensor: LoopSensor,
    pipeline: AlignmentPipeline,
    supervisor: Supervisor,
    duration_s: float,
    settings: RunnerSettings,
    world_step: Callable[[], None] | None = None,
    *,
    observers: Sequence[LoopObserver] = (),
    log=None,
    move: bool = True,
    turn_rad: float | None = None,
) -> LoopResult:
    """Run the loop for ``duration_s`` of loop time (then stop smoothly), or until the supervisor
    trips. With ``turn_rad`` the run is a turn: it ends (``completed``) once the gripper angle θ of
    the controller's ticks has moved ``turn_rad`` from its first value, and ``duration_s`` is then
    the longest the turn may take — reaching it first trips the supervisor with a ``time limit``
    stop that says how far the turn got (the torque governor may slow a turn; a turn cut short is
    never reported as completed). ``arm`` and ``sensor`` must be active (servoing / streaming) when
    called; this function deactivates the arm at the end. Each tick: **read** (arm state, newest F/T
    sample), **update** (supervisor checks, :meth:`AlignmentPipeline.update`, or the stop step),
    **write** (``arm.write``), then the ``observers`` (:class:`LoopObserver`: logging, recording;
    timing is built in), then ``world_step`` (lockstep: as fast as it goes; real time: a simulation
    paced by the wall clock, as the runner benchmark uses).

    ``log``: shorthand for a first observer ``RunLogObserver(log, pipeline)`` (an open
    :class:`align_ctrl.runlog.ClosedLoopLogWriter`). ``move=False`` (dry run) streams, checks
    and observes but writes no command.
    """
    if log is not None:
        observers = (RunLogObserver(log, pipeline), *observers)
    loop = _ControlLoop(arm, sensor, pipeline, supervisor, duration_s, settings, world_step, move)
    loop.turn_rad = turn_rad
    return loop.run(observers)


class _ControlLoop:
    """One run of :func:`run_control_loop`: the phases of a tick and what they share."""

    def __init__(
        self, arm, sensor, pipeline, supervisor, duration_s, settings, world_step, move
    ) -> None:
        dt = settings.dt
        self.arm, self.sensor, self.pipeline, self.supervisor = arm, sensor, pipeline, supervisor
        self.settings, self.world_step, self.move = settings, world_step, move
        self.n_control = max(round(duration_s / dt), 0)
        self.n_stop_max = max(round(settings.max_stop_s / dt), 1)
        self.capacity = self.n_control + self.n_stop_max + 1
        # A driver that lost its link keeps returning its last state (it never raises from
        # read/write); its stamp stops moving. Counted on the loop's own ticks, since every
        # time check of the supervisor uses that stamp.
        self.stale_ticks = max(1, math.ceil(supervisor.settings.sensor_timeout_s / dt))
        self.frozen_ticks = 0  # ticks in a row whose arm state carried the same time stamp
        self.t_state_prev = math.nan
        self.state: JointState | None = None  # the newest the arm delivered (kept on failure)
        self.t_now = math.nan
        self.control_ticks = 0
        self.turn_rad: float | None = None  # the turn that ends the run (None: the duration)
        self.theta_start: float | None = None  # θ of the first controller tick, rad
        self.turned_rad = 0.0  # |θ − θ_start| of the newest controller tick
        self.stop_k = 0
        self.stop_started = False
        self.events: list[tuple[float, str, str]] = []
        self.observers: tuple[LoopObserver, ...] = ()
        # This tick's working values, reset at its start.
        self.reading: WrenchReading | None = None
        self.result: TickResult | None = None
        self.command: JointCommand | None = None  # set once per tick: never a second Ruckig step

    # -- the run ----------------------------------------------------------------------------------

    def run(self, observers: Sequence[LoopObserver]) -> LoopResult:
        settings = self.settings
        timing = TimingObserver(self.capacity)
        self.observers = (*observers, timing)
        granted: dict[str, Any] = realtime_setup(settings) if settings.realtime else {}
        if settings.freeze_gc:
            gc.collect()
            gc.freeze()
            gc.disable()
        clock = _DeadlineClock(settings.dt, settings.spin_s) if settings.realtime else None
        wall_start = time.perf_counter()
        k = 0
        try:
            while k < self.capacity:
                # Ctrl-C anywhere in a tick trips the supervisor; the following ticks then run
                # the stop like any other (timed, logged, counted). Further Ctrl-Cs change
                # nothing: the first reason is kept and the stop goes on to rest.
                try:
                    lateness = clock.wait() if clock is not None else 0.0
                    self._tick(k, lateness)
                    k += 1
                    self._step_world()
                    if self._finished():
                        break
                except KeyboardInterrupt:
                    if not self.stop_started:
                        self.supervisor.trip(self.t_now, "interrupted (Ctrl-C)")
                        self._event("warning", "interrupted: smooth stop")
        finally:
            if settings.freeze_gc:
                gc.enable()
                gc.unfreeze()
            if settings.realtime:
                _restore_scheduler(granted)
            with contextlib.suppress(Exception):
                self.arm.deactivate()
        wall_s = time.perf_counter() - wall_start
        self._final_event()
        result = LoopResult(
            ticks=k,
            control_ticks=self.control_ticks,
            stop_ticks=self.stop_k,
            stop_reason=None if self.supervisor.reason == "completed" else self.supervisor.reason,
            t_end=self.t_now,
            lateness_s=timing.lateness_s[:k],
            compute_s=timing.compute_s[:k],
            deadline_misses=clock.misses if clock is not None else 0,
            skipped_deadlines=clock.skipped if clock is not None else 0,
            wall_s=wall_s,
            realtime=granted,
            events=self.events,
        )
        for observer in self.observers:
            with contextlib.suppress(Exception):
                observer.on_end(result)
        return result

    def _tick(self, k: int, lateness: float) -> None:
        started = time.perf_counter()
        self.reading = self.result = self.command = None
        try:
            self._read()
            self._update(k)
            self._write()
        except Exception as error:  # a bug in a piece: the stop path must still run
            self._stop_after(error)
        self._observe(
            TickRecord(
                k,
                self.t_now,
                self.state,
                self.reading,
                self.result,
                self.command,
                self.stop_started,
                lateness,
                started,
            )
        )

    def _finished(self) -> bool:
        # A dry run sent nothing, so there is nothing to bring to rest.
        return self.stop_started and (
            not self.move or self.pipeline.stopped or self.stop_k >= self.n_stop_max
        )

    # -- the phases of a tick ---------------------------------------------------------------------

    def _read(self) -> None:
        """The arm's state and the newest F/T sample; what cannot be trusted trips the
        supervisor (a failed read, a frozen state, a driver's fault flag)."""
        arm, supervisor = self.arm, self.supervisor
        try:
            self.state = arm.read()
        except Exception as error:
            t_error = self.t_now if self.state is None else self.state.t
            supervisor.trip(t_error, f"arm read failed: {_what(error)}")
        if self.state is not None:
            self._watch_stamp(self.state.t)
        if arm.faulted:
            supervisor.trip(self.t_now, f"arm fault: {arm.fault_reason or 'unknown'}")
        sensor = self.sensor
        try:
            self.reading = sensor.read()
        except Exception as error:
            supervisor.trip(self.t_now, f"sensor read failed: {_what(error)}")
        if sensor.faulted:
            supervisor.trip(self.t_now, f"sensor fault: {sensor.fault_reason or 'unknown'}")

    def _watch_stamp(self, t: float) -> None:
        self.t_now = t
        self.frozen_ticks = self.frozen_ticks + 1 if t == self.t_state_prev else 0
        self.t_state_prev = t
        if self.frozen_ticks >= self.stale_ticks:
            stale = f"arm feedback stale: the same state for {self.frozen_ticks} ticks"
            self.supervisor.trip(t, stale)

    def _update(self, k: int) -> None:
        """Supervisor checks and the controller's tick, or the stop step once tripped."""
        supervisor, state = self.supervisor, self.state
        if not supervisor.tripped:
            self._check_end(k)
        if not supervisor.tripped and state is not None:
            supervisor.check_inputs(state, self.reading)
        if not supervisor.tripped and state is not None:
            self.result = self.pipeline.update(state, self.reading)
            self.command = self.result.command  # Ruckig-limited: sent even if a check trips now
            self.control_ticks += 1
            self._measure_turn(self.result.theta_rad)
            supervisor.check_result(self.t_now, self.result)
        if supervisor.tripped:
            if not self.stop_started:
                self.stop_started = True
                level = "info" if supervisor.reason == "completed" else "error"
                self._event(level, f"stopping: {supervisor.reason}")
            if self.command is None:  # the stop starts on a tick Ruckig has not stepped yet
                self._stop_step()

    def _check_end(self, k: int) -> None:
        """The normal end (stop smoothly too): the turn done, or the duration over."""
        turn = self.turn_rad
        if turn is not None and self.turned_rad >= turn:
            self.supervisor.trip(self.t_now, "completed")
        elif k >= self.n_control:
            if turn is None:
                self.supervisor.trip(self.t_now, "completed")
            else:
                done, planned = self.turned_rad / (2 * math.pi), turn / (2 * math.pi)
                self.supervisor.trip(
                    self.t_now,
                    f"time limit: the turn reached {done:.3f} of {planned:g} turn in"
                    f" {self.n_control * self.settings.dt:.3g} s, the longest a turn may take"
                    " ([runner] max_turn_time_factor × its nominal time); the torque governor"
                    " slowed it near the sensor's range: fix: reduce the misalignment before"
                    " the run, or raise [controller] turn_torque_limit_Nm with a sensor of a"
                    " larger range",
                )

    def _measure_turn(self, theta_rad: float) -> None:
        if self.theta_start is None:
            self.theta_start = theta_rad
        self.turned_rad = abs(theta_rad - self.theta_start)

    def _write(self) -> None:
        if self.move:
            self.arm.write(self.command)

    def _stop_after(self, error: Exception) -> None:
        """An exception in a phase: trip, and still send this tick's reference."""
        self.supervisor.trip(self.t_now, f"loop exception: {_what(error)}")
        with contextlib.suppress(Exception):
            if self.command is None:
                self._stop_step()
            if self.move:
                self.arm.write(self.command)  # resend this tick's reference, never step twice
        if not self.stop_started:
            self.stop_started = True
            self._event("error", f"stopping: {self.supervisor.reason}")

    def _stop_step(self) -> None:
        self.command = self.pipeline.stop_step(self.t_now)
        self.stop_k += 1

    def _observe(self, record: TickRecord) -> None:
        for observer in self.observers:
            try:
                observer.on_tick(record)
            except Exception as error:  # disk full, closed file...: stop, keep the rest
                self.observers = tuple(o for o in self.observers if o is not observer)
                self.supervisor.trip(self.t_now, f"{observer.name} failed: {_what(error)}")

    def _step_world(self) -> None:
        if self.world_step is not None:
            try:
                self.world_step()
            except Exception as error:  # the simulated world or an emulator broke
                self.supervisor.trip(self.t_now, f"world step failed: {_what(error)}")

    # -- events -----------------------------------------------------------------------------------

    def _event(self, level: str, text: str) -> None:
        t = self.t_now
        self.events.append((t, level, text))
        for observer in self.observers:
            with contextlib.suppress(Exception):
                observer.on_event(t, level, text)

    def _final_event(self) -> None:
        if not self.move:
            self._event("info", "dry run ended: no command was sent")
        elif self.pipeline.stopped:
            self._event("info", "at rest; servoing stopped")
        else:
            self._event("error", "stop did not reach rest within max_stop_s; servoing stopped")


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
