"""Real-time set-up for the loop thread, and what guards it from outside.

:func:`realtime_setup` asks for what the OS permits and falls back quietly (single-threaded
numerical libraries, timer slack, ``SCHED_FIFO``, CPU affinity); :class:`Signals` turns SIGINT
and SIGTERM into a smooth stop; :class:`Watchdog` takes the arm out of servoing when no tick has
completed for ``watchdog_s``. Nothing on the loop thread may wait without a bound (drivers'
timeouts, a capped QP, fixed-size refits with single-threaded LAPACK), or a loop at SCHED_FIFO on
a pinned CPU hangs with the arm servoing; what still blocks is the watchdog's to cut off.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from typing import Any

from align_ctrl.deadlines import RunnerSettings

_PR_SET_TIMERSLACK = 29  # linux/prctl.h
# The variables BLAS and OpenMP read when a process loads them (OpenBLAS, OpenMP, MKL).
_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# The watchdog's wait for an arm call in progress: longer than a Kortex Refresh's 3 ms timeout.
_WATCHDOG_LOCK_WAIT_S = 0.005


def error_text(error: BaseException) -> str:
    """``"<type>: <message>"``: how a caught error reads in a stop reason or a report."""
    return f"{type(error).__name__}: {error}"


_limited_pools: dict[str, dict[str, Any]] = {}  # library file → what it was before the limit


def limit_numerical_threads() -> dict[str, Any]:
    """Run BLAS and OpenMP single-threaded in this process and its children (a library's worker
    inherits the loop's CPU and priority, so waiting for it never returns); idempotent, returns
    what was limited. Call it before forking the refit worker: the environment variables only
    reach a child that starts a new interpreter."""
    for name in _THREAD_VARIABLES:
        os.environ[name] = "1"
    report: dict[str, Any] = {"environment": {name: "1" for name in _THREAD_VARIABLES}}
    try:
        from threadpoolctl import threadpool_info, threadpool_limits

        for pool in threadpool_info():
            _limited_pools.setdefault(
                pool["filepath"],
                {
                    "library": pool["internal_api"],
                    "api": pool["user_api"],
                    "file": os.path.basename(pool["filepath"]),
                    "threads_before": pool["num_threads"],
                },
            )
        threadpool_limits(limits=1)
        now = {pool["filepath"]: pool["num_threads"] for pool in threadpool_info()}
        report["pools"] = [
            {**before, "threads": now.get(path)} for path, before in _limited_pools.items()
        ]
    except Exception as error:  # threadpoolctl missing or failing: the variables still hold
        report["error"] = error_text(error)
    return report


def realtime_setup(settings: RunnerSettings) -> dict[str, Any]:
    """What a 1 kHz loop wants, asked of the OS for this thread (never raises): what it granted."""
    granted: dict[str, Any] = {
        "numerical_threads": limit_numerical_threads(),
        "sched_fifo": False,
        "timer_slack_ns": None,
        "cpu": None,
    }
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_TIMERSLACK, int(settings.timer_slack_ns), 0, 0, 0) == 0:
                granted["timer_slack_ns"] = int(settings.timer_slack_ns)
    priority = settings.sched_fifo_priority
    if priority is not None and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            granted["sched_fifo"], granted["priority"] = True, int(priority)
        except (OSError, ValueError) as error:  # not permitted here: run without it
            granted["sched_fifo_error"] = str(error)
    if settings.cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {int(settings.cpu)})
            granted["cpu"] = int(settings.cpu)
        except OSError as error:
            granted["cpu_error"] = str(error)
    return granted


def restore_scheduler(granted: dict[str, Any], allowed: set[int]) -> None:
    """Undo :func:`realtime_setup`'s scheduler and affinity for the calling thread."""
    if granted.get("sched_fifo"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if granted.get("cpu") is not None and allowed:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, allowed)


def allowed_cpus() -> set[int]:
    return set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else set()


class Watchdog:
    """A thread that takes the arm out of servoing when the loop has completed no tick for
    ``timeout_s`` (polled every ``timeout_s / 4``), and says why (``reason``, also on stderr).

    It runs off a pinned loop's CPU and one SCHED_FIFO priority above it, so that it runs while
    the loop spins. It takes ``lock`` (held by every arm call of the loop; waiting at most
    ``_WATCHDOG_LOCK_WAIT_S``, then deactivating concurrently), marks itself fired (no arm call
    follows) and deactivates. A C call holding the interpreter lock delays it by as much."""

    def __init__(
        self, arm, lock: threading.Lock, timeout_s: float, granted: dict, allowed: set[int]
    ) -> None:
        self.arm, self.lock, self.timeout_s = arm, lock, timeout_s
        self._granted, self._allowed = granted, allowed
        self.fired = False
        self.reason: str | None = None
        self.record: dict[str, Any] | None = None
        self.placement: dict[str, Any] = {}
        self.in_call = ""  # the arm call the loop is in ("" outside), for the reason
        self._done, self._ready = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, name="align-ctrl watchdog", daemon=True)

    def start(self) -> dict[str, Any]:
        """Start watching; where the thread runs (for ``LoopResult.realtime``)."""
        self._beat = time.monotonic()
        self._thread.start()
        self._ready.wait(1.0)
        return {"timeout_s": self.timeout_s, **self.placement}

    def beat(self) -> None:
        """A tick completed (the loop thread calls this once per tick)."""
        self._beat = time.monotonic()

    def call(self, name: str, call, *args):
        """The loop's arm call ``name``, holding ``lock``; none once the watchdog fired."""
        with self.lock:
            if self.fired:
                return None
            self.in_call = name
            try:
                return call(*args)
            finally:
                self.in_call = ""

    def stop(self) -> None:
        self._done.set()
        self._thread.join(1.0)

    def _place(self) -> None:
        """Where this thread runs (the class docstring says why); what it got, or why not."""
        loop_cpu, allowed = self._granted.get("cpu"), self._allowed
        others = allowed - {loop_cpu} if loop_cpu is not None else set()
        placement: dict[str, Any] = {"cpus": sorted(allowed) or None, "scheduler": "SCHED_OTHER"}
        try:
            if others:
                os.sched_setaffinity(0, others)  # not the loop's CPU, which it inherits
                placement["cpus"] = sorted(others)
            if self._granted.get("sched_fifo"):
                highest = os.sched_get_priority_max(os.SCHED_FIFO)
                priority = min(int(self._granted["priority"]) + 1, highest)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
                placement["scheduler"] = f"SCHED_FIFO {priority}"
        except (OSError, ValueError, AttributeError) as error:
            placement["error"] = str(error)
        self.placement = placement

    def _run(self) -> None:
        try:
            self._place()
        finally:
            self._ready.set()
        while not self._done.wait(self.timeout_s / 4):
            silent = time.monotonic() - self._beat
            if silent > self.timeout_s:
                self._fire(silent)
                return

    def _fire(self, silent_s: float) -> None:
        locked = self.lock.acquire(timeout=_WATCHDOG_LOCK_WAIT_S)
        try:
            how = ""
            if not locked:
                how = (
                    f" while the loop was inside {self.in_call or 'an arm call'}, which did not"
                    f" return within {1e3 * _WATCHDOG_LOCK_WAIT_S:g} ms (deactivated without"
                    " waiting for it)"
                )
            self.reason = (
                f"watchdog: no tick completed for {1e3 * silent_s:.0f} ms ([runner] watchdog_s"
                f" = {1e3 * self.timeout_s:g} ms); it took the arm out of servoing from outside"
                f" the loop{how}. Fix: find what held the loop (docs/hardware.md, 'Deadlines"
                " and the watchdog')"
            )
            self.record = {
                "silent_s": silent_s,
                "lock": "taken" if locked else "timed out",
                "in_call": self.in_call or None,
                "deactivate_error": None,
            }
            self.fired = True  # before deactivate: the loop makes no arm call from now on
            try:
                self.arm.deactivate()
            except Exception as error:
                self.record["deactivate_error"] = error_text(error)
                self.reason += f"; deactivate failed: {error_text(error)}"
        finally:
            if locked:
                self.lock.release()
        with contextlib.suppress(Exception):
            print(f"align-ctrl: {self.reason}", file=sys.stderr, flush=True)


class Signals:
    """SIGINT and SIGTERM handlers (main thread only; ``installed`` says): each sets the flag the
    loop turns into a smooth stop on its next tick; ``restore`` puts the previous ones back."""

    def __init__(self) -> None:
        self.names = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}
        self.received: str | None = None
        self._previous: dict[int, Any] = {}

    @property
    def installed(self) -> bool:
        return bool(self._previous)

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for number in self.names:
            with contextlib.suppress(ValueError, OSError):
                self._previous[number] = signal.signal(number, self._handle)

    def _handle(self, number: int, frame) -> None:
        if self.received is None:
            self.received = self.names.get(number, f"signal {number}")

    def restore(self) -> None:
        for number, previous in self._previous.items():
            with contextlib.suppress(ValueError, OSError, TypeError):
                signal.signal(number, previous)
        self._previous.clear()
