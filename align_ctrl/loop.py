"""The control loop: read → update → write → observe, then ``world_step``, at the configured
rate — on the robot, in the simulation and in the benchmarks alike.

Real time: absolute deadlines (:class:`align_ctrl.deadlines.DeadlineClock`), the OS set-up of
:mod:`align_ctrl.realtime`, the collector frozen, and a watchdog thread that takes the arm out
of servoing when a tick hangs. Lockstep: no sleeping; ``world_step`` advances one period a tick.
Faults never raise out of the loop: every one (exception, fault flag, supervisor trip, failing
world step or observer, missed deadlines, a signal) switches it to the smooth stop (Ruckig to
zero velocity); the watchdog alone ends it at once. Times are s since the first tick.
"""

from __future__ import annotations

import contextlib
import gc
import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

from align_ctrl.deadlines import DeadlineClock, DeadlinePolicy, RunnerSettings
from align_ctrl.observers import (
    LoopObserver,
    LoopResult,
    RunLogObserver,
    TickRecord,
    TimingObserver,
)
from align_ctrl.pipeline import AlignmentPipeline, TickResult
from align_ctrl.realtime import (
    Signals,
    Watchdog,
    allowed_cpus,
    error_text,
    realtime_setup,
    restore_scheduler,
)
from align_ctrl.signals import JointCommand, JointState, WrenchReading
from align_ctrl.supervisor import Supervisor

# What the loop needs from its devices (hw implements these; align_ctrl never imports hw).


@runtime_checkable
class LoopArm(Protocol):
    """What :func:`run_control_loop` calls on an arm (:class:`hw.interfaces.Arm` has it)."""

    @property
    def faulted(self) -> bool: ...

    @property
    def fault_reason(self) -> str: ...

    def read(self) -> JointState: ...

    def write(self, command: JointCommand) -> None: ...

    def deactivate(self) -> None: ...


@runtime_checkable
class LoopSensor(Protocol):
    """What :func:`run_control_loop` calls on a wrench sensor (``hw.interfaces.WrenchSensor``)."""

    @property
    def faulted(self) -> bool: ...

    @property
    def fault_reason(self) -> str: ...

    def read(self) -> WrenchReading | None: ...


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
    """Run for ``duration_s`` of loop time (then stop smoothly) or until the supervisor trips, on
    an active arm and sensor; the arm is deactivated at the end. With ``turn_rad`` the run ends
    (``completed``) once θ has moved that far, and ``duration_s`` is the longest the turn may
    take (a ``time limit`` stop). ``log``: a first ``RunLogObserver(log, pipeline)``;
    ``move=False`` (dry run): no command written, missed deadlines only warn, no watchdog."""
    if log is not None:
        observers = (RunLogObserver(log, pipeline), *observers)
    loop = _ControlLoop(arm, sensor, pipeline, supervisor, duration_s, settings, world_step, move)
    loop.turn_rad = turn_rad  # the turn that ends the run (None: the duration)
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
        # A driver that lost its link returns its last state: its stamp stops moving.
        self.stale_ticks = max(1, math.ceil(supervisor.settings.sensor_timeout_s / dt))
        self.frozen_ticks = 0  # ticks in a row whose arm state carried the same time stamp
        self.t_state_prev = math.nan
        self.state: JointState | None = None  # the newest the arm delivered (kept on failure)
        self.t_now = self.t_start = math.nan  # t_start: loop time of the first state
        self.control_ticks = self.stop_k = 0  # controller ticks; stop steps
        self.theta_start: float | None = None  # θ of the first controller tick, rad
        self.turned_rad = 0.0  # |θ − θ_start| of the newest controller tick
        self.stop_started = False
        self.events: list[tuple[float, str, str]] = []
        self.timing = TimingObserver(self.capacity)  # the built-in last observer
        self.observers: tuple[LoopObserver, ...] = (self.timing,)
        self.policy = DeadlinePolicy(settings)
        self.arm_lock = threading.Lock()
        self.watchdog: Watchdog | None = None
        self.signals: Signals | None = None
        self._watchdog_noticed = False
        self.reading: WrenchReading | None = None
        self.result: TickResult | None = None
        self.command: JointCommand | None = None  # set once per tick: never a second Ruckig step

    def run(self, observers: Sequence[LoopObserver]) -> LoopResult:
        self.observers = (*observers, self.timing)
        settings = self.settings
        allowed = allowed_cpus()  # before the loop thread pins itself
        granted = self._start(allowed)
        clock = DeadlineClock(settings.dt, settings.spin_s) if settings.realtime else None
        wall_start = time.perf_counter()
        try:
            k = self._ticks(clock)
        finally:
            self._restore(granted, allowed)
        wall_s = time.perf_counter() - wall_start
        self._notice_watchdog()
        self._final_event()
        result = self._result(k, wall_s, granted)
        for observer in self.observers:
            with contextlib.suppress(Exception):
                observer.on_end(result)
        return result

    def _start(self, allowed: set[int]) -> dict[str, Any]:
        """Real time: OS set-up, signals, watchdog, gc frozen; returns what was granted."""
        settings = self.settings
        granted: dict[str, Any] = {}
        if settings.realtime:
            granted = realtime_setup(settings)
            self.signals = Signals()
            self.signals.install()
            no = "not installed (not the main thread)"
            granted["signals"] = "SIGINT, SIGTERM: smooth stop" if self.signals.installed else no
            if self.move:  # a dry run never servoed: nothing to take out of servoing
                self.watchdog = Watchdog(
                    self.arm, self.arm_lock, settings.watchdog_s, granted, allowed
                )
        if settings.freeze_gc:
            gc.collect()
            gc.freeze()
            gc.disable()
        if self.watchdog is not None:
            granted["watchdog"] = self.watchdog.start()
        return granted

    def _ticks(self, clock: DeadlineClock | None) -> int:
        """Tick until the stop is done (or the capacity is used up); returns how many ran."""
        k = 0
        while k < self.capacity:
            # Ctrl-C trips the supervisor; later ticks run the stop (the first reason is kept).
            try:
                lateness, missed, served = clock.wait() if clock is not None else (0.0, 0, k)
                self._tick(k, lateness, missed, served)
                k += 1
                self._step_world()
                if self.watchdog is not None:
                    self.watchdog.beat()
                if self._finished():
                    break
            except KeyboardInterrupt as interrupt:  # `run` raises ("SIGTERM",) for SIGTERM
                self._interrupted("SIGTERM" if interrupt.args == ("SIGTERM",) else "Ctrl-C")
        return k

    def _restore(self, granted: dict[str, Any], allowed: set[int]) -> None:
        """Undo :meth:`_start` and take the arm out of servoing, whatever happened."""
        if self.watchdog is not None:
            self.watchdog.stop()
        if self.signals is not None:
            self.signals.restore()
        if self.settings.freeze_gc:
            gc.enable()
            gc.unfreeze()
        if self.settings.realtime:
            restore_scheduler(granted, allowed)
        with contextlib.suppress(Exception), self.arm_lock:
            self.arm.deactivate()

    def _result(self, k: int, wall_s: float, granted: dict[str, Any]) -> LoopResult:
        settings, reason, wd = self.settings, self.supervisor.reason, self.watchdog
        return LoopResult(
            ticks=k,
            control_ticks=self.control_ticks,
            stop_ticks=self.stop_k,
            stop_reason=None if reason == "completed" else reason,
            t_end=self.t_now,
            lateness_s=self.timing.lateness_s[:k],
            compute_s=self.timing.compute_s[:k],
            deadline_misses=self.policy.misses,
            late_ticks=self.policy.late_ticks,
            longest_miss_run=self.policy.longest_run,
            realtime_clock=settings.realtime,
            rate_hz=settings.rate_hz,
            t_start=self.t_start,
            stop_time_s=self._stop_time_s(reason),
            wall_s=wall_s,
            realtime=granted,
            events=self.events,
            watchdog=None if wd is None or not wd.fired else {"reason": wd.reason, **wd.record},
        )

    def _stop_time_s(self, reason: str | None) -> float | None:
        """When the supervisor tripped, s since the run started (None: completed, or no time)."""
        if reason is None or reason == "completed":
            return None
        t_stop = self.supervisor.tripped_at
        if t_stop is None or not math.isfinite(t_stop):
            t_stop = self.t_now
        since = t_stop - self.t_start
        return since if math.isfinite(since) else None

    def _tick(self, k: int, lateness: float, missed: int, served: int) -> None:
        started = time.perf_counter()
        self.reading = self.result = self.command = None
        try:
            self._read()
            self._notice_watchdog()
            if self.signals is not None and self.signals.received is not None:
                self._interrupted(self.signals.received)
            if missed:
                self._deadlines_missed(k, missed, served, lateness)
            self._update(k)
            self._write()
        except Exception as error:  # a bug in a piece: the stop path must still run
            self._stop_after(error)
        tick = (k, self.t_now, self.state, self.reading, self.result, self.command)
        self._observe(TickRecord(*tick, self.stop_started, lateness, started))

    def _finished(self) -> bool:
        if self.watchdog is not None and self.watchdog.fired:
            return True  # the arm is out of servoing: there is no stop to run
        # A dry run sent nothing, so there is nothing to bring to rest.
        return self.stop_started and (
            not self.move or self.pipeline.stopped or self.stop_k >= self.n_stop_max
        )

    def _interrupted(self, how: str) -> None:
        if not self.stop_started:
            self.supervisor.trip(self.t_now, f"interrupted ({how})")
            self._event("warning", "interrupted: smooth stop")

    def _deadlines_missed(self, k: int, missed: int, served: int, lateness: float) -> None:
        """The policy's stop for ``missed`` deadlines while servoing, else its warning."""
        why_not = "a dry run sends no command" if not self.move else None
        if self.move and self.stop_started:
            why_not = "the stop is under way"
        reason, warning = self.policy.judge(k, missed, served, lateness, why_not)
        if reason is not None:
            self.supervisor.trip(self.t_now, reason)
        elif warning is not None:
            self._event("warning", warning)

    def _arm_call(self, name: str, call, *args):
        """An arm call; with a watchdog, through it (holding its lock; none once it fired)."""
        if self.watchdog is None:
            return call(*args)
        return self.watchdog.call(name, call, *args)

    def _notice_watchdog(self) -> None:
        """The watchdog fired: its reason is the run's (unless another came first), said once."""
        watchdog = self.watchdog
        if watchdog is None or not watchdog.fired or self._watchdog_noticed:
            return
        self._watchdog_noticed = True
        reason = watchdog.reason or "watchdog"
        self.supervisor.trip_after_completion(self.t_now, reason)
        if not self._begin_stop("error", reason):  # a stop was under way: cut short
            self._event("error", reason)

    def _read(self) -> None:
        """The arm's state and the newest F/T sample; a failed read, a frozen state or a fault
        flag trips the supervisor."""
        arm, supervisor = self.arm, self.supervisor
        try:
            state = self._arm_call("arm.read", arm.read)
            if state is not None:
                self.state = state
        except Exception as error:
            t_error = self.t_now if self.state is None else self.state.t
            supervisor.trip(t_error, f"arm read failed: {error_text(error)}")
        if self.state is not None:
            self._watch_stamp(self.state.t)
        if arm.faulted:
            supervisor.trip(self.t_now, f"arm fault: {arm.fault_reason or 'unknown'}")
        sensor = self.sensor
        try:
            self.reading = sensor.read()
        except Exception as error:
            supervisor.trip(self.t_now, f"sensor read failed: {error_text(error)}")
        if sensor.faulted:
            supervisor.trip(self.t_now, f"sensor fault: {sensor.fault_reason or 'unknown'}")

    def _watch_stamp(self, t: float) -> None:
        self.t_now = t
        if math.isnan(self.t_start):
            self.t_start = t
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
            if self.theta_start is None:
                self.theta_start = self.result.theta_rad
            self.turned_rad = abs(self.result.theta_rad - self.theta_start)
            supervisor.check_result(self.t_now, self.result)
        if supervisor.tripped:
            level = "info" if supervisor.reason == "completed" else "error"
            self._begin_stop(level, supervisor.reason)
            if self.command is None:  # the stop starts on a tick Ruckig has not stepped yet
                self._stop_step()

    def _check_end(self, k: int) -> None:
        """The normal end (stop smoothly too): the turn done, or the duration over."""
        turn = self.turn_rad
        finished = k >= self.n_control if turn is None else self.turned_rad >= turn
        if finished:
            self.supervisor.trip(self.t_now, "completed")
        elif k >= self.n_control:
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

    def _write(self) -> None:
        if self.move:
            self._arm_call("arm.write", self.arm.write, self.command)

    def _stop_after(self, error: Exception) -> None:
        """An exception in a phase: trip, and still send this tick's reference."""
        self.supervisor.trip(self.t_now, f"loop exception: {error_text(error)}")
        with contextlib.suppress(Exception):
            if self.command is None:
                self._stop_step()
            self._write()  # resend this tick's reference, never step twice
        self._begin_stop("error", self.supervisor.reason)

    def _begin_stop(self, level: str, reason: str | None) -> bool:
        """Say that the stop starts, once; False if it had started already."""
        if self.stop_started:
            return False
        self.stop_started = True
        self._event(level, f"stopping: {reason}")
        return True

    def _stop_step(self) -> None:
        self.command = self.pipeline.stop_step(self.t_now)
        self.stop_k += 1

    def _observe(self, record: TickRecord) -> None:
        for observer in self.observers:
            try:
                observer.on_tick(record)
            except Exception as error:  # disk full, closed file...: stop, keep the rest
                self.observers = tuple(o for o in self.observers if o is not observer)
                self.supervisor.trip(self.t_now, f"{observer.name} failed: {error_text(error)}")

    def _step_world(self) -> None:
        if self.world_step is not None:
            try:
                self.world_step()
            except Exception as error:  # the simulated world or an emulator broke
                self.supervisor.trip(self.t_now, f"world step failed: {error_text(error)}")

    def _event(self, level: str, text: str) -> None:
        """An event at the loop time of now; kept as s since the run started."""
        t = self.t_now
        since = t - self.t_start if math.isfinite(self.t_start) else t
        self.events.append((since, level, text))
        for observer in self.observers:
            with contextlib.suppress(Exception):
                observer.on_event(t, level, text)

    def _final_event(self) -> None:
        if self.watchdog is not None and self.watchdog.fired:
            self._event("error", "the watchdog took the arm out of servoing: no smooth stop")
        elif not self.move:
            self._event("info", "dry run ended: no command was sent")
        elif self.pipeline.stopped:
            self._event("info", "at rest; servoing stopped")
        else:
            self._event("error", "stop did not reach rest within max_stop_s; servoing stopped")
