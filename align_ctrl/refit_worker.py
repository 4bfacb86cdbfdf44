"""Where and when the estimator's refits run, so that neither changes a bit of a result
(docs/estimator.md, "Where the refit runs").

A *fit function* turns a :class:`RefitProblem` into a :class:`RefitResult`, yielding between
pieces small enough for one per 1 kHz sample. :class:`RefitScheduler` runs the pieces in
process or hands the problem to a forked worker (shared memory, woken through a pipe), and
publishes the result a fixed number of samples after the start whatever ran it; a late worker
gets ``patience_s``, a dead one is not used again. Torques in {V}, N·m.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import platform
import signal
import time
import warnings
import weakref
from collections.abc import Callable, Generator
from dataclasses import dataclass, fields
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from align_ctrl.estimator_settings import EstimatorSettings


def _convert(item: object, **conversions: Callable) -> None:
    """Replace the named fields of a frozen dataclass by their conversions."""
    for name, convert in conversions.items():
        object.__setattr__(item, name, convert(getattr(item, name)))


def _owned(values: ArrayLike) -> NDArray[np.float64]:
    """A read-only float64 copy: a problem or result must not change after it is stated."""
    array = np.array(values, dtype=np.float64)
    array.flags.writeable = False
    return array


@dataclass(frozen=True)
class RefitProblem:
    """What a refit needs as of its start sample (copied, read-only): Λ (b × b), η (b × 2,
    N·m), Σ|y|², the (fractional) sample weight, the warm start p (N·m), the noise used when
    too few samples exist for the model-free estimate, and whether Δn may inform K."""

    gram: NDArray[np.float64]
    moments: NDArray[np.float64]
    sum_squares: float
    weight: float
    start: NDArray[np.float64]
    noise_Nm: float
    learning_k: bool

    def __post_init__(self) -> None:
        # Copies: the estimator folds new samples into Λ, η in place while a refit runs.
        _convert(self, gram=_owned, moments=_owned, start=_owned, sum_squares=float)
        _convert(self, weight=float, noise_Nm=float, learning_k=bool)
        b = self.gram.shape[0]
        if self.gram.shape != (b, b) or self.moments.shape != (b, 2) or self.start.ndim != 1:
            raise ValueError("RefitProblem: gram must be b × b, moments b × 2, start a vector")


@dataclass(frozen=True)
class RefitResult:
    """A solved refit (read-only): p (N·m), its covariance (with K's effect on the loop
    shape), the model's coefficients on the b regressors (b × 2, N·m) and the noise (N·m)."""

    parameters: NDArray[np.float64]
    covariance: NDArray[np.float64]
    coefficients: NDArray[np.float64]
    noise_Nm: float

    def __post_init__(self) -> None:
        _convert(self, parameters=_owned, covariance=_owned, coefficients=_owned, noise_Nm=float)
        n = self.parameters.size
        if self.covariance.shape != (n, n) or self.coefficients.ndim != 2:
            raise ValueError("RefitResult: covariance must be n × n, coefficients b × 2")


# A fit: a generator over the pieces of one refit (one ``yield`` between two), returning the
# result. Called in the worker and in process alike, so it must read nothing but its problem
# and constants fixed before the worker is forked.
FitFunction = Callable[[RefitProblem], Generator[None, None, RefitResult]]

_T = TypeVar("_T")
_DONE = object()  # sentinel: a spread refit has no more pieces


def run_to_end(generator: Generator[None, None, _T]) -> _T:
    """Drive a piece-wise generator to its end; its return value."""
    try:
        while True:
            next(generator)
    except StopIteration as stop:
        return stop.value


def refit_worker_available() -> bool:
    """True where a worker can be used: ``fork``, x86-64 (see the shared block) and 2 CPUs."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    return x86 and hasattr(os, "fork") and cpus >= 2


# The shared block, float64 slots: a stop flag, the problem's ticket, the problem, the
# result's ticket, an ok flag and the result. Each ticket is written after its data and read
# before it: an order x86-64 keeps (total store order; elsewhere no worker is offered). The
# loop waits only for the newest ticket, so a result torn by a newer problem is never read.

_STOP, _PROBLEM_SEQ, _PROBLEM = 0, 1, 2


class _Codec:
    """float64 slots for a dataclass's fields in order (arrays of fixed shapes, scalars one)."""

    def __init__(self, cls: type, shapes: dict[str, tuple[int, ...]]) -> None:
        self._cls = cls
        self._shapes = {field.name: shapes.get(field.name, ()) for field in fields(cls)}
        self._stops = np.cumsum([math.prod(shape) for shape in self._shapes.values()])
        self.size = int(self._stops[-1])

    def write(self, out: NDArray[np.float64], item: RefitProblem | RefitResult) -> None:
        out[:] = np.concatenate([np.ravel(getattr(item, name)) for name in self._shapes])

    def read(self, data: NDArray[np.float64]) -> RefitProblem | RefitResult:
        """The item in ``data`` (the dataclass copies the arrays, converts the scalars)."""
        parts = np.split(data, self._stops[:-1])
        values = zip(self._shapes.items(), parts, strict=True)
        return self._cls(**{name: part.reshape(shape) for (name, shape), part in values})


class _Layout:
    """The shared block for one problem size: offsets (float64 slots) and codecs."""

    def __init__(self, n_basis: int, n_parameters: int) -> None:
        b, n = n_basis, n_parameters
        self.problem = _Codec(RefitProblem, {"gram": (b, b), "moments": (b, 2), "start": (n,)})
        self.result = _Codec(
            RefitResult, {"parameters": (n,), "covariance": (n, n), "coefficients": (b, 2)}
        )
        self.problem_end = _PROBLEM + self.problem.size
        self.result_seq = self.problem_end  # then the ok flag, then the result
        self.result_ok = self.result_seq + 1
        self.result_end = self.result_ok + 1 + self.result.size


def _refit_server(shared: mmap.mmap, layout: _Layout, fit: FitFunction, wake_fd: int) -> None:
    """The worker's loop: sleep until woken, solve the newest problem, publish the result."""
    buf = np.frombuffer(shared, dtype=np.float64)
    view = memoryview(shared).cast("B").cast("d")
    result_ok = layout.result_ok
    done = 0.0
    while True:
        ticket = view[_PROBLEM_SEQ]
        if ticket == done:
            # Sleep in read(): a spinning neighbour slows the loop's core (on a VM), and a
            # refit has samples of slack for the wake-up. EOF: the parent is gone.
            if view[_STOP] != 0.0 or not os.read(wake_fd, 4096):
                return
            continue
        data = buf[_PROBLEM : layout.problem_end].copy()
        if view[_PROBLEM_SEQ] != ticket:
            continue  # a newer problem arrived while copying: take that one
        try:
            result = run_to_end(fit(layout.problem.read(data)))
            layout.result.write(buf[result_ok + 1 : layout.result_end], result)
            buf[result_ok] = 1.0
        except Exception:  # the loop solves it in process (and meets the error there)
            buf[result_ok] = 0.0
        view[layout.result_seq] = ticket
        done = ticket


class _RefitWorker:
    """A forked process that solves refit problems on its own core through shared memory.
    A bare ``os.fork``: the child runs only :func:`_refit_server` and ``os._exit``s (no
    ``multiprocessing`` start-up, which may meet a lock another thread held at the fork)."""

    def __init__(self, fit: FitFunction, n_basis: int, n_parameters: int) -> None:
        self._layout = layout = _Layout(n_basis, n_parameters)
        self._shared = mmap.mmap(-1, 8 * layout.result_end)  # anonymous, shared; zeros
        self._buf = np.frombuffer(self._shared, dtype=np.float64)
        self._view = memoryview(self._shared).cast("d")
        wake_read, self._wake = os.pipe()
        with warnings.catch_warnings():
            # Python ≥ 3.12 warns about forking a threaded process; the child runs no code that
            # could meet a lock held by another thread.
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:  # the child
            code = 0
            try:
                with contextlib.suppress(ValueError):  # Ctrl-C is the loop's to handle
                    signal.signal(signal.SIGINT, signal.SIG_IGN)
                os.close(self._wake)
                _refit_server(self._shared, layout, fit, wake_read)
            except BaseException:
                code = 1
            finally:
                os._exit(code)
        os.close(wake_read)  # the child's copy stays open; ours would hide its EOF
        self._pid, self._ticket = pid, 0
        self.alive, self._closed = True, False

    def _exited(self) -> bool:
        try:
            pid, _ = os.waitpid(self._pid, os.WNOHANG)
        except ChildProcessError:
            return True
        return pid != 0

    def submit(self, problem: RefitProblem) -> int:
        """Hand over a problem; its ticket (a newer ticket supersedes an unfinished one)."""
        layout = self._layout
        layout.problem.write(self._buf[_PROBLEM : layout.problem_end], problem)
        self._ticket += 1
        self._view[_PROBLEM_SEQ] = float(self._ticket)
        if self.alive:
            try:
                os.write(self._wake, b"!")
            except OSError:
                self.alive = False
        return self._ticket

    def result(self, ticket: int, patience_s: float) -> RefitResult | None:
        """The result of ``ticket``, waiting up to ``patience_s`` for it; None if it is
        late, failed, or the worker is gone."""
        view, target, spins = self._view, float(ticket), 0
        result_seq = self._layout.result_seq
        deadline = time.perf_counter() + patience_s
        while self.alive and view[result_seq] != target:
            spins += 1
            if spins % 64 == 0:
                late = time.perf_counter() > deadline
                if (late or spins % 4096 == 0) and self._exited():
                    self.alive = False  # from now on the refits run in process
                if late or not self.alive:
                    return None
        if not self.alive:
            return None
        layout = self._layout
        data = self._buf[layout.result_ok : layout.result_end].copy()
        return layout.result.read(data[1:]) if data[0] == 1.0 else None

    def kill(self) -> None:
        """Kill the child at once (tests: a worker that dies mid-run)."""
        with contextlib.suppress(OSError):
            os.kill(self._pid, signal.SIGKILL)

    def close(self) -> None:
        if self._closed:
            return
        self._closed, self.alive = True, False
        self._view[_STOP] = 1.0
        with contextlib.suppress(OSError):
            os.write(self._wake, b"!")
        with contextlib.suppress(OSError):
            os.close(self._wake)
        # Yield rather than sleep: a short sleep can last many times its length on a VM.
        deadline = time.monotonic() + 2.0
        while not self._exited():
            if time.monotonic() > deadline:
                self.kill()
                with contextlib.suppress(ChildProcessError):
                    os.waitpid(self._pid, 0)
                break
            os.sched_yield()


class RefitScheduler:
    """One refit every ``solve_interval`` samples of ``fit`` (which yields ``pieces`` times),
    published ``max(refit_publish_samples, pieces)`` samples after its start (the settings
    ``s``). ``refit_worker`` forks the worker now (a fork mid-run costs a 1 kHz loop
    milliseconds); ``spread_refit`` runs one piece per sample, and so does a worker asked for
    but not available, so results never depend on the machine.
    """

    patience_s = 1e-3  # the longest wait for a late worker before solving in process, s

    def __init__(
        self, fit: FitFunction, n_basis: int, n_parameters: int, pieces: int, s: EstimatorSettings
    ) -> None:
        self._fit = fit
        self._pieces = int(pieces)
        self._samples = max(int(s.refit_publish_samples), self._pieces)
        self.interval = s.solve_interval
        self.spread = s.spread_refit or s.refit_worker
        self.refits_in_worker = 0  # refits the worker solved (the others ran in process)
        self._worker: _RefitWorker | None = None
        if s.refit_worker and refit_worker_available():
            self._worker = _RefitWorker(fit, n_basis, n_parameters)
            weakref.finalize(self, self._worker.close)
        self.reset()

    def reset(self) -> None:
        """Drop the refit in progress; count samples from zero."""
        self._since = 0
        self._refit: Generator[None, None, None] | None = None
        self.dirty = False  # samples arrived since the last refit started

    @property
    def in_worker(self) -> bool:
        """True while refits go to the worker (false without one, once closed or dead)."""
        return self._worker is not None and self._worker.alive

    def sample(self, refit: Callable[[], Generator[None, None, None]]) -> None:
        """Count one sample: the next piece of the refit in progress, and every ``interval``
        samples a new ``refit()`` (its first piece states the problem, its end publishes)."""
        self._since += 1
        self.dirty = True
        if self._refit is not None and next(self._refit, _DONE) is _DONE:
            self._refit = None
        if self._since >= self.interval:
            if self.spread:
                self.finish()
                self._since, self.dirty = 0, False
                self._refit = refit()
                next(self._refit, None)
            else:
                self.run(refit)

    def run(self, refit: Callable[[], Generator[None, None, None]]) -> None:
        """One whole refit now (after the one in progress)."""
        self.finish()
        self._since, self.dirty = 0, False
        run_to_end(refit())

    def finish(self) -> None:
        """Run the refit in progress to its end."""
        if self._refit is not None:
            run_to_end(self._refit)
            self._refit = None

    def solve(self, problem: RefitProblem) -> Generator[None, None, RefitResult]:
        """One refit, advanced once per sample; returns the result at the publication sample."""
        worker = self._worker if self.in_worker else None
        if worker is None:
            result = yield from self._fit(problem)
        else:
            ticket = worker.submit(problem)
            for _ in range(self._pieces):
                yield
        for _ in range(self._samples - self._pieces):  # the result waits for its sample
            yield
        if worker is not None:
            result = worker.result(ticket, self.patience_s)
            if result is None:  # late, failed or gone: solve here (the same result)
                result = run_to_end(self._fit(problem))
            else:
                self.refits_in_worker += 1
        return result

    def kill_worker(self) -> None:
        """Kill the worker at once (tests: a worker that dies mid-run)."""
        if self._worker is not None:
            self._worker.kill()

    def close(self) -> None:
        """Stop the worker, if any (idempotent; later refits run in process)."""
        if self._worker is not None:
            self._worker.close()
