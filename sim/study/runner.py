"""Run a gain study: points in chunks on local processes or a Dask cluster, streamed to CSV.

The output folder and how it survives a kill: :mod:`sim.study.output`. A rerun skips the
points that have a row without ``error`` and retries those that raised. Chunks are cut from
the whole study in a fixed order, so every run evaluates the same batches and results do not
depend on the executor, the worker count or a resume; only the timing columns differ.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing
import os
import pickle
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from align_ctrl.config import AlignConfig
from align_ctrl.configure import robot_kinematics
from sim.study.output import (
    METRIC_COLUMNS,
    RESULTS_NAME,
    ResultsFile,
    StudyError,
    StudyInputError,
    locked_output,
    one_line,
    prepare_folder,
    result_row,
)
from sim.study.params import Point, point_config
from sim.study.spec import StudySpec, base_config, expand_points, spec_hash

# evaluate(points, turns, base) -> one metrics dict per point, in order (points: complete
# parameter dicts without point_id, overlays on base; turns: valve turns per episode).
Evaluate = Callable[[Sequence[dict[str, Any]], float, AlignConfig], list[dict[str, Any]]]


@dataclass(frozen=True)
class StudyRun:
    """What :func:`run_study` did. Counts are points; ``wall_s`` is the run's wall clock, s."""

    out_dir: Path
    results_csv: Path
    total: int
    skipped: int
    computed: int
    failed: int
    wall_s: float
    executor: str
    failures: tuple[str, ...] = ()  # "point_id: error" of this run's failures


def evaluate_full(points: Sequence[Point], turns: float, base: AlignConfig) -> list[dict]:
    """Each point on the full-stack closed loop, one after the other."""
    from align_ctrl.metrics import closed_loop_metrics
    from sim.closed_loop import run_closed_loop, to_record

    out = []
    for point in points:
        config = point_config(point, base).overlay({"runner.turns": float(turns)})
        run = run_closed_loop(config)
        limits = robot_kinematics(config)  # joint limits are the same on every model
        record = to_record(run, limits.lower_limits, limits.upper_limits)
        metrics = closed_loop_metrics(record, config.controller.mode, run.wall_s)
        out.append({**metrics, "stop_reason": run.stop_reason, "path": "full"})
    return out


def evaluate_reduced(points: Sequence[Point], turns: float, base: AlignConfig) -> list[dict]:
    """All points at once on the vectorised reduced model (sim/study/reduced.py)."""
    from sim.study.reduced import simulate_reduced  # lazy: only this path needs it

    return simulate_reduced(points, base.overlay({"runner.turns": float(turns)}))


def default_evaluate(path: str, base: AlignConfig) -> Evaluate:
    """The evaluation function of ``path``, checked here (it imports; the reduced path models
    ``base``), so a study it cannot run fails before it starts."""
    if path == "full":
        return evaluate_full
    try:
        from sim.study.compliance import check_reduced_config
        from sim.study.reduced import simulate_reduced  # noqa: F401 (the path must import)
    except ImportError as error:
        raise StudyInputError(
            f"path = 'reduced' needs sim/study/reduced.py with simulate_reduced(points, base),"
            f" which cannot be imported here ({error}). Fix: install/finish sim/study/reduced.py,"
            ' or set path = "full" in [study] (the full stack, about 2-3 s per point per turn).'
        ) from None
    try:
        check_reduced_config(base)
    except ValueError as error:
        raise StudyInputError(str(error)) from None
    return evaluate_reduced


def _check_result(result: Any, n: int) -> list[dict[str, Any]]:
    """The contract of an evaluate function; a breach is a bug, so it stops the study."""
    if not isinstance(result, list | tuple) or len(result) != n:
        got = type(result).__name__
        if hasattr(result, "__len__"):
            got += f" of length {len(result)}"
        raise StudyError(
            f"evaluate must return a list of {n} metrics dicts, one per point; got {got}"
        )
    for metrics in result:
        if not isinstance(metrics, dict):
            raise StudyError(f"evaluate returned a {type(metrics).__name__}, not a metrics dict")
        if missing := [key for key in METRIC_COLUMNS if key not in metrics]:
            raise StudyError(
                f"evaluate's metrics lack the keys {missing} (see align_ctrl.metrics."
                "closed_loop_metrics and sim/study/runner.py METRIC_COLUMNS); fix the evaluator"
            )
    return list(result)


def _timed(evaluate: Evaluate, params: list[dict], turns: float, base: AlignConfig) -> list:
    """``(metrics or None, error, wall_s)`` of each of ``params`` from one call, its wall clock
    shared; a broken contract raises."""
    start = time.perf_counter()
    try:
        results = evaluate(params, turns, base)
    except Exception as error:
        return [(None, one_line(error), time.perf_counter() - start)] * len(params)
    share = (time.perf_counter() - start) / len(params)
    return [(metrics, "", share) for metrics in _check_result(results, len(params))]


def _run_chunk(
    evaluate: Evaluate, turns: float, base: AlignConfig, path: str, chunk: Sequence[Point]
) -> list[tuple[list, str]]:
    """One chunk in a worker: each point's row and its failure ("point_id: error", or ""). If
    the batched call raises, its points are retried one by one, so a failing point costs one
    row."""
    params = [{k: v for k, v in p.items() if k != "point_id"} for p in chunk]
    timed = _timed(evaluate, params, turns, base)
    if len(chunk) > 1 and timed[0][0] is None:  # the batch raised: each point on its own
        timed = [_timed(evaluate, [p], turns, base)[0] for p in params]
    return [
        (result_row(point, m, e, w, path), f"{point['point_id']}: {e}" if e else "")
        for point, (m, e, w) in zip(chunk, timed, strict=True)
    ]


class _Progress:
    """done/total, rate and ETA on one redrawn stderr line; silent when not a terminal."""

    def __init__(self, label: str, total: int, done: int, enabled: bool, stream: TextIO) -> None:
        self.label, self.total, self.done, self.stream = label, total, done, stream
        try:
            self.enabled = enabled and bool(stream.isatty())
        except (AttributeError, ValueError):
            self.enabled = False
        self.start, self.computed, self._last, self._drawn = time.monotonic(), 0, 0.0, -1
        self.draw(force=True)

    def advance(self, n: int) -> None:
        self.done += n
        self.computed += n
        self.draw(force=self.done >= self.total)

    def draw(self, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (not force and now - self._last < 0.2):
            return
        self._last, self._drawn = now, self.done
        rate = self.computed / (now - self.start) if now > self.start else 0.0
        eta = _clock((self.total - self.done) / rate) if rate > 0 else "--:--"
        share = self.done / self.total if self.total else 1.0
        bar = "#" * int(24 * share)
        self.stream.write(  # \x1b[K: clear the rest of the line
            f"\r{self.label} {self.done}/{self.total} points [{bar:<24}] {100 * share:3.0f}%"
            f" {rate:.2f} pts/s ETA {eta}\x1b[K"
        )
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            if self._drawn != self.done:
                self.draw(force=True)
            self.stream.write("\n")
            self.stream.flush()


def _clock(seconds: float) -> str:
    hours, rest = divmod(round(seconds), 3600)
    minutes = f"{rest // 60:02d}:{rest % 60:02d}"
    return f"{hours}:{minutes}" if hours else minutes


class _InlineExecutor(Executor):
    """workers=0: each task in this process, run when its future is waited for, so each chunk
    is written before the next one starts."""

    def submit(self, fn, /, *args, **kwargs):
        return _LazyFuture(fn, args, kwargs)


class _LazyFuture(Future):
    def __init__(self, fn, args, kwargs) -> None:
        super().__init__()
        self._call = (fn, args, kwargs)

    def result(self, timeout=None):
        if self._call is not None:
            fn, args, kwargs = self._call
            self._call = None
            try:
                self.set_result(fn(*args, **kwargs))
            except BaseException as error:  # delivered through the future, like a pool
                self.set_exception(error)
        return super().result(timeout)


def _distributed() -> Any:
    """The optional ``distributed`` package (with its ``security`` module), or the fix."""
    try:
        import distributed
        import distributed.security
    except ImportError:
        raise StudyInputError(
            "a Dask scheduler needs the optional 'distributed' package. Fix:"
            ' pip install "align-ctrl[study]" (or run on local processes: leave out --scheduler)'
        ) from None
    return distributed


def dask_security(
    ca_file: str | os.PathLike | None, cert: str | os.PathLike | None, key: str | os.PathLike | None
) -> Any:
    """A ``distributed.security.Security`` for a ``tls://`` scheduler from PEM files (the CA,
    this client's certificate and key), encryption required; the error names the flag."""
    files = {"--tls-ca-file": ca_file, "--tls-cert": cert, "--tls-key": key}  # flag: file
    if missing := [flag for flag, value in files.items() if not value]:
        raise StudyInputError(
            f"a tls:// scheduler needs {', '.join(missing)}: give the CA certificate"
            " (--tls-ca-file), this client's certificate (--tls-cert) and its key (--tls-key),"
            " PEM files (docs/study.md, 'Dask: a trusted network, or TLS')"
        )
    for flag, value in files.items():
        try:
            with open(value, "rb") as handle:
                handle.read(1)
        except OSError as error:
            raise StudyInputError(
                f"{flag} {str(value)!r}: cannot be read ({error.strerror or error});"
                " give the PEM file"
            ) from None
    return _distributed().security.Security(
        tls_ca_file=str(ca_file),
        tls_client_cert=str(cert),
        tls_client_key=str(key),
        require_encryption=True,
    )


@contextlib.contextmanager
def _dask_executor(scheduler: Any, security: Any = None) -> Iterator[tuple[Executor, str]]:
    """A Dask executor on ``scheduler``. Dask sends pickled code: a scheduler must be on a
    trusted network, or reached over ``tls://`` with ``security``."""
    distributed = _distributed()
    kwargs = {"security": security} if security is not None else {}
    if isinstance(scheduler, str):
        tls = scheduler.startswith("tls://")
        if tls and security is None:
            raise StudyInputError(
                f"the scheduler {scheduler} is tls:// but no TLS files were given: add"
                " --tls-ca-file, --tls-cert and --tls-key (docs/study.md)"
            )
        if security is not None and not tls:
            raise StudyInputError(
                f"TLS files were given but the scheduler {scheduler} is not tls://; write its"
                " address as tls://HOST:PORT (or leave out the --tls-* flags)"
            )
        try:
            client = distributed.Client(scheduler, timeout="20s", **kwargs)
        except (OSError, TimeoutError, ValueError) as error:
            raise StudyInputError(
                f"cannot reach the Dask scheduler at {scheduler} ({error}). Fix: start it with"
                " `dask scheduler` and its workers with `dask worker ADDRESS` (align-ctrl"
                " installed on each), or check the address (and, for tls://, the certificates)."
            ) from None
    elif isinstance(scheduler, distributed.Client):
        client = scheduler
    elif hasattr(scheduler, "scheduler_address"):  # a LocalCluster or another cluster object
        client = distributed.Client(scheduler, **kwargs)
    else:
        raise StudyInputError(
            f"scheduler must be 'tcp://HOST:PORT', 'tls://HOST:PORT', a distributed.Client or a"
            f" cluster; got {type(scheduler).__name__}"
        )
    try:
        # pure=False: two chunks with equal arguments are still two tasks.
        yield client.get_executor(pure=False), f"Dask at {client.scheduler.address}"
    finally:
        if client is not scheduler:  # a Client given is the caller's to close
            client.close()


@contextlib.contextmanager
def open_executor(
    workers: int | None, scheduler: Any, chunks: int, security: Any = None
) -> Iterator[tuple[Executor, str]]:
    """(executor, its name): Dask on ``scheduler``, this process (``workers`` = 0), or a pool
    of ``workers`` spawned processes (default: one per CPU), at most one per chunk."""
    if scheduler is not None:
        with _dask_executor(scheduler, security) as pair:
            yield pair
        return
    if workers == 0:
        yield _InlineExecutor(), "this process"
        return
    n = max(1, min(workers or os.cpu_count() or 1, chunks))
    # spawn, not fork: forking a parent that holds threads (BLAS/OSQP pools, a Dask client)
    # can deadlock a child; spawn behaves the same on every OS.
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=n, mp_context=context) as pool:
        yield pool, f"{n} local process{'es' if n > 1 else ''} (spawn)"


def _check_picklable(evaluate: Evaluate) -> None:
    try:
        pickle.dumps(evaluate)
    except (pickle.PicklingError, AttributeError, TypeError) as error:
        raise StudyInputError(
            f"evaluate {evaluate!r} cannot be sent to worker processes ({error}); make it a"
            " module-level function, or run with workers=0"
        ) from None


def _chunks(points: list[dict], size: int, done: set[str]) -> list[list[dict]]:
    """The points not ``done`` in chunks cut from the whole study, not from what is left, so a
    resumed run evaluates the same batches as a clean one."""
    chunks = [
        [p for p in points[i : i + size] if p["point_id"] not in done]
        for i in range(0, len(points), size)
    ]
    return [chunk for chunk in chunks if chunk]


def run_study(
    spec: StudySpec,
    out_dir: str | Path,
    workers: int | None = None,
    scheduler: Any = None,
    progress: bool = True,
    evaluate: Evaluate | None = None,
    *,
    base: AlignConfig | None = None,
    echo: Callable[[str], None] | None = None,
    stream: TextIO | None = None,
    security: Any = None,
) -> StudyRun:
    """Compute every point of ``spec`` not yet in ``out_dir/results.csv``; resumable.

    ``workers``: local spawned processes (default one per CPU; 0: this process), ignored with
    ``scheduler`` (a Dask address, Client or cluster; ``security`` for tls://). ``evaluate``
    replaces the path's (module-level, to reach workers); ``echo`` gets status lines and
    ``stream`` the progress bar. Spawned workers import the caller's main module: call this
    under ``if __name__ == "__main__":``. Raises StudyInputError or ConfigError before
    computing anything, StudyError when a worker died or ``evaluate`` broke its contract (the
    finished rows are kept: rerun to resume).
    """
    say = echo or (lambda _message: None)
    started = time.monotonic()
    out_dir = Path(out_dir)
    base = base_config(spec) if base is None else base
    points = expand_points(spec, base)
    digest = spec_hash(spec, base, points)
    evaluate = evaluate or default_evaluate(spec.study.path, base)
    if scheduler is None and workers != 0:
        _check_picklable(evaluate)
    task = functools.partial(_run_chunk, evaluate, spec.study.turns, base, spec.study.path)
    out_dir.mkdir(parents=True, exist_ok=True)  # only once the study can run at all
    failures: list[str] = []
    executor_name = "none (nothing to do)"
    with locked_output(out_dir):
        prepare_folder(out_dir, spec, base, digest, len(points))
        with contextlib.closing(ResultsFile(out_dir / RESULTS_NAME, say)) as results:
            chunks = _chunks(points, spec.study.points_per_chunk, results.done)
            todo = sum(map(len, chunks))
            skipped = len(points) - todo
            if chunks:
                opened = open_executor(workers, scheduler, len(chunks), security)
                with opened as (executor, executor_name):
                    retried = sum(p["point_id"] in results.failed_before for c in chunks for p in c)
                    note = f", retrying {retried} that failed before" if retried else ""
                    say(
                        f"study {spec.study.name}: {len(points)} points, {skipped} already in"
                        f" {results.path}{note}; computing {todo} in {len(chunks)}"
                        f" chunk(s) on {executor_name}"
                    )
                    bar = _Progress(
                        spec.study.name, len(points), skipped, progress, stream or sys.stderr
                    )
                    with contextlib.closing(bar):
                        failures = _compute(executor, chunks, task, results, bar)
    return StudyRun(
        out_dir=out_dir,
        results_csv=out_dir / RESULTS_NAME,
        total=len(points),
        skipped=skipped,
        computed=todo,
        failed=len(failures),
        wall_s=time.monotonic() - started,
        executor=executor_name,
        failures=tuple(failures),
    )


def _compute(
    executor: Executor, chunks: list[list[Point]], task: Callable, results: ResultsFile, bar: Any
) -> list[str]:
    """``task`` on each chunk, appending each finished chunk's rows; the failures."""
    futures = [executor.submit(task, chunk) for chunk in chunks]
    failures = []
    try:
        # The lazy inline executor's futures in order (each runs when waited for).
        inline = isinstance(executor, _InlineExecutor)
        for future in futures if inline else as_completed(futures):
            done = _result(future)
            results.append([row for row, _ in done])
            failures += [failure for _, failure in done if failure]
            bar.advance(len(done))
    except BaseException:
        for future in futures:
            future.cancel()  # nothing new starts; finished rows are on disk
        if isinstance(executor, ProcessPoolExecutor):
            executor.shutdown(wait=False, cancel_futures=True)
        raise
    return failures


def _result(future: Future) -> list:
    try:
        return future.result()
    except StudyError:
        raise
    except BrokenProcessPool as error:
        raise StudyError(
            "a worker process died (killed, out of memory or crashed); the finished rows"
            " are kept. Fix: rerun the same command to resume."
        ) from error
    except Exception as error:
        raise StudyError(
            f"a chunk could not be run ({one_line(error)}); the finished rows are kept."
            " Fix: see the error, then rerun the same command to resume."
        ) from error
