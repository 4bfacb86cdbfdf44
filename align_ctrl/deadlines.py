"""The loop's clock: its settings (``[runner]``), its absolute deadlines in real time, the
rules that stop a run whose deadlines are missed (docs/hardware.md, "Deadlines and the
watchdog") and the timing statistics. A deadline is *missed* when no tick starts within one
period of it (the arm gets no new command then): a tick ``L`` late misses ``floor(L/dt)`` in a
row, and the clock skips ahead to the next future deadline instead of bursting."""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

_MAX_DEADLINE_WARNINGS = 10  # then one line saying that further ones are left out


@dataclass(frozen=True)
class RunnerSettings:
    """``[runner]`` of the schema and ``realtime``: wall-clock deadlines, or lockstep (False)."""

    rate_hz: float
    realtime: bool
    spin_s: float
    sched_fifo_priority: int | None
    cpu: int | None
    freeze_gc: bool
    timer_slack_ns: int
    max_stop_s: float
    max_consecutive_misses: int
    max_miss_fraction: float
    miss_window_s: float
    watchdog_s: float

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


def runner_settings(config, realtime: bool) -> RunnerSettings:
    """``[runner]`` of an ``AlignConfig``; ``realtime``: the command's (``run``: wall clock)."""
    keys = [f.name for f in fields(RunnerSettings) if f.name != "realtime"]
    return RunnerSettings(realtime=realtime, **{k: getattr(config.runner, k) for k in keys})


def stats_us(values: np.ndarray) -> dict[str, float]:
    """Median, p99 and max of durations ``values`` (s), in µs (NaN when there are none)."""
    us = 1e6 * values
    figures = (np.median(us), np.percentile(us, 99), us.max()) if us.size else (math.nan,) * 3
    return dict(zip(("median_us", "p99_us", "max_us"), map(float, figures), strict=True))


def finite_or_none(value: float) -> float | None:
    """A figure for JSON, as a float: None when it is not finite."""
    value = float(value)
    return value if math.isfinite(value) else None


class DeadlineClock:
    """Absolute deadlines ``t0 + k·dt`` on ``time.monotonic``: sleep, then spin. The schedule
    starts when the first tick (set-up, cold caches) has ended, so its cost is no gap."""

    def __init__(self, dt: float, spin_s: float) -> None:
        self.dt, self.spin_s = dt, spin_s
        self.t0 = time.monotonic()
        self.k = 0  # the deadline the next tick is for

    def wait(self) -> tuple[float, int, int]:
        """Wait for the next deadline. Returns the lateness (s), the deadlines missed before
        this tick, and the index of the deadline the tick serves (the last one passed)."""
        if self.k <= 1:  # the first tick now; the second when the first has ended
            self.t0 = time.monotonic() - self.k * self.dt
            self.k += 1
            return 0.0, 0, self.k - 1
        deadline = self.t0 + self.k * self.dt
        now = time.monotonic()
        if deadline - now > self.spin_s:
            time.sleep(deadline - now - self.spin_s)
        while (now := time.monotonic()) < deadline:
            pass
        lateness = now - deadline
        missed = int(lateness / self.dt) if lateness > self.dt else 0
        served = self.k + missed
        self.k = served + 1
        return lateness, missed, served


class DeadlinePolicy:
    """Counts missed deadlines (a stall of M periods is M misses) and decides, per tick that
    follows misses, whether to warn or to stop the turn smoothly: after ``max_consecutive_misses``
    in a row, or above ``max_miss_fraction`` of the last ``miss_window_s`` (a dry run: warns)."""

    def __init__(self, settings: RunnerSettings) -> None:
        self.settings = settings
        self.window = max(1, round(settings.miss_window_s * settings.rate_hz))
        self.misses = self.late_ticks = self.longest_run = 0
        self._recent: deque[int] = deque()  # the missed deadlines within the window
        self._warnings, self._last_warning_k = 0, -(10**9)

    def judge(
        self, k: int, missed: int, served: int, lateness_s: float, why_not_a_stop: str | None
    ) -> tuple[str | None, str | None]:
        """(reason to stop, else a warning: one per window at most) after ``missed`` deadlines;
        ``why_not_a_stop``: why a stop would not act (a dry run, the stop under way), or None."""
        reason = self.observe(missed, served, lateness_s)
        if reason is not None and why_not_a_stop is None:
            return reason, None
        if k - self._last_warning_k < self.window:
            return None, None
        self._last_warning_k = k
        self._warnings += 1
        if self._warnings > _MAX_DEADLINE_WARNINGS:
            if self._warnings == _MAX_DEADLINE_WARNINGS + 1:
                return None, "further deadline warnings left out (the summary counts all)"
            return None, None
        if reason is not None:  # said, not acted on
            return None, f"{reason} (not a stop: {why_not_a_stop})"
        s = self.settings
        return None, (
            f"deadline missed: {missed} in a row (the tick started {1e3 * lateness_s:.1f} ms"
            f" late), {self.misses} so far; a stop at [runner] max_consecutive_misses ="
            f" {s.max_consecutive_misses} in a row or above max_miss_fraction ="
            f" {s.max_miss_fraction:g} of miss_window_s = {s.miss_window_s:g} s"
        )

    def observe(self, missed: int, served: int, lateness_s: float) -> str | None:
        """The tick that serves deadline ``served`` started ``lateness_s`` after its own,
        ``missed`` deadlines late; the reason to stop, if it is one."""
        if missed == 0:
            return None
        s = self.settings
        self.misses += missed
        self.late_ticks += 1
        self.longest_run = max(self.longest_run, missed)
        start = served - self.window + 1  # the window: deadlines start … served
        self._recent.extend(range(max(served - missed, start), served))
        while self._recent and self._recent[0] < start:
            self._recent.popleft()
        in_window = len(self._recent)
        fix = (
            f" This host does not keep the {s.rate_hz:g} Hz deadlines. Fix: give the loop a CPU"
            " of its own with SCHED_FIFO ([runner] cpu, sched_fifo_priority; docs/hardware.md)"
            " and keep other load off that CPU"
        )
        if missed >= s.max_consecutive_misses:
            return (
                f"deadline misses: {missed} deadlines in a row (the tick started"
                f" {1e3 * lateness_s:.1f} ms late) reached [runner] max_consecutive_misses ="
                f" {s.max_consecutive_misses}.{fix}"
            )
        if in_window > s.max_miss_fraction * self.window:
            return (
                f"deadline misses: {in_window} in the last {s.miss_window_s:g} s ([runner]"
                f" miss_window_s: {self.window} deadlines, {in_window / self.window:.0%} of them)"
                f" is above [runner] max_miss_fraction = {s.max_miss_fraction:g}.{fix}"
            )
        return None
