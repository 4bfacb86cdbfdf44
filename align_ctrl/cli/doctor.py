"""``align-ctrl doctor``: check a host before its first real run on the arm, one line per check
(PASS / WARN / FAIL / SKIP, what was measured, the fix) or one JSON object. Drivers are found by
name (:mod:`align_ctrl.registry`), never imported."""

from __future__ import annotations

import argparse
import contextlib
import gc
import importlib
import json
import math
import os
import resource
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from align_ctrl import registry
from align_ctrl.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    UsageError,
    add_config_arguments,
    load_effective,
)
from align_ctrl.deadlines import DeadlineClock
from align_ctrl.errors import DriverError

EPILOG = (
    "exit status: 0 no check failed (WARN and SKIP do not fail); 1 a check failed; 2 bad"
    " arguments or configuration (the message names the argument and the fix)."
)
CPU = Path("/sys/devices/system/cpu")
NET_CORE = Path("/proc/sys/net/core")
FIFO_PRIORITY = 80  # when [runner] sched_fifo_priority is none (it is 80 by default)
NETFT_READ_S = 1.0  # s of streaming in the Net F/T check
LIMITS_D = "/etc/security/limits.d/99-realtime.conf"
ISOLATE = (
    "boot with isolcpus=N nohz_full=N (N: a core of its own), set [runner] cpu = N and start the"
    " run under taskset -c N"
)
OUTSIDE = "an isolated CPU is outside a process's default CPU set"
NETFT_FIX = (
    "check the cable and the sensor's IP (sensor_options.host), that RDT is enabled and no other"
    " client holds the RDT stream, that a firewall lets UDP 49152 in"
)


@dataclass(frozen=True)
class Thresholds:
    """Where the checks draw their lines, and why.

    Timer: the Gen3 expects a command every 1 ms (``period_s``) and Kinova's example gives each
    Refresh a 3 ms timeout: p99 within half a period is PASS, a tick as late as that timeout
    (``max_warn_us``) WARN, more than ``fail_fraction`` of the deadlines missed (the arm got no
    new command) FAIL. ``spin_s``: a short final spin, so that the timer's own wake-up latency
    shows. ``memlock_min``: room to lock numpy, Pinocchio and OSQP. UDP: the Net F/T driver's
    socket gets ``rmem_default`` (it asks for no SO_RCVBUF); Linux's stock 212992 queues tens of
    ms of the stream (the kernel charges each datagram its whole buffer), several times the
    Refresh timeout; less is a shrunk host, and ``rmem_max`` below it caps what a program may
    ask for."""

    period_s: float = 1e-3
    spin_s: float = 1e-4
    p99_pass_us: float = 500.0
    max_warn_us: float = 3000.0
    fail_fraction: float = 0.01
    memlock_min: int = 256 << 20
    rmem_default_min: int = 212992
    rmem_max_min: int = 212992


LIMITS = Thresholds()


@dataclass
class Check:
    """One check's result; ``fix`` for WARN and FAIL, ``values`` the measurements (--json)."""

    name: str
    status: str
    measured: str
    fix: str | None = None
    values: dict = field(default_factory=dict)


def _verdict(name, text, fix, values, *, fail=False, warn=False) -> Check:
    status = "FAIL" if fail else "WARN" if warn else "PASS"
    return Check(name, status, text, None if status == "PASS" else fix, values)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "doctor",
        help="check this host before the first real run (timer, scheduler, CPUs, drivers)",
        description=(
            "Check the host for a 1 kHz run on the arm: timer jitter, SCHED_FIFO, memory"
            " locking, CPU governor, isolated CPUs, BLAS threads, UDP receive buffer,"
            " kortex_api; with a configuration naming a real Net F/T sensor, 1 s of its stream."
        ),
        epilog=EPILOG,
    )
    add_config_arguments(p, "the drivers and [runner] to check")
    p.add_argument("--seconds", type=float, default=3.0, help="s of timer measurement, (0, 60]")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.seconds) and 0 < args.seconds <= 60):
        raise UsageError(f"--seconds {args.seconds!r}: give finite seconds in (0, 60]")
    config = load_effective(args).config
    priority = config.runner.sched_fifo_priority or FIFO_PRIORITY
    checks = [check_jitter(args.seconds, priority), check_sched_fifo(priority), check_memlock()]
    checks += [check_governor(), check_isolated(config), check_blas(), check_rmem()]
    checks += [check_kortex(config), check_netft(config)]
    statuses = [c.status for c in checks]
    counts = {k.lower(): statuses.count(k) for k in ("PASS", "WARN", "FAIL", "SKIP")}
    if args.json:
        print(json.dumps({"checks": [asdict(c) for c in checks], "summary": counts}))
    for c in checks if not args.json else ():
        print(f"{c.status}  {c.name}: {c.measured}" + (f"; fix: {c.fix}" if c.fix else ""))
    return EXIT_FAILED if counts["fail"] else EXIT_OK


@contextlib.contextmanager
def _sched_fifo(priority: int):
    """SCHED_FIFO at ``priority`` inside if permitted (yields None, or why not), undone after."""
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError, ValueError) as error:
        yield str(error) or type(error).__name__
        return
    try:
        yield None
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, *before)


def check_jitter(seconds: float, priority: int) -> Check:
    """Absolute 1 ms deadlines for ``seconds``, under SCHED_FIFO if permitted."""
    deadlines = max(1, round(seconds / LIMITS.period_s))
    with _sched_fifo(priority) as refused:
        lateness, missed = _measure(deadlines)
    how = f"SCHED_FIFO {priority}" if refused is None else f"SCHED_OTHER ({refused})"
    return judge_jitter(lateness, missed, deadlines, how)


def _measure(deadlines: int) -> tuple[np.ndarray, int]:
    """Each tick's lateness (s) and the deadlines missed, on the loop's own clock (no GC)."""
    clock, lateness, missed = DeadlineClock(LIMITS.period_s, LIMITS.spin_s), [], 0
    collecting = gc.isenabled()
    gc.disable()
    try:
        clock.wait()  # the clock's first two ticks start it and wait for nothing: not measured
        clock.wait()
        while clock.k < deadlines + 2:
            late, skipped, _ = clock.wait()
            lateness.append(late)
            missed += skipped
    finally:
        if collecting:
            gc.enable()
    return np.array(lateness), missed


def judge_jitter(lateness_s: np.ndarray, missed: int, deadlines: int, how: str) -> Check:
    """Lateness median / p99 / max and missed deadlines against :class:`Thresholds`."""
    median, p99, worst = (float(v) for v in np.percentile(1e6 * lateness_s, [50, 99, 100]))
    late = int(np.count_nonzero(lateness_s > LIMITS.period_s))
    values = {"median_us": median, "p99_us": p99, "max_us": worst, "ticks": len(lateness_s)}
    values |= {"missed": missed, "deadlines": deadlines, "late_ticks": late}
    values["sched_fifo"] = how.startswith("SCHED_FIFO")
    text = f"lateness median/p99/max {median:.1f}/{p99:.1f}/{worst:.1f} µs, {how}, "
    text += f"{missed} of {deadlines} deadlines missed ({late} ticks over one period late)"
    fix = f"see the checks below; {ISOLATE}, a PREEMPT_RT kernel"
    fail = missed > LIMITS.fail_fraction * deadlines
    warn = p99 > LIMITS.p99_pass_us or worst >= LIMITS.max_warn_us
    return _verdict("timer jitter", text, fix, values, fail=fail, warn=warn)


def _limit(value: int, unit: int = 1) -> str:
    return "unlimited" if value == resource.RLIM_INFINITY else str(value // unit)


def check_sched_fifo(priority: int) -> Check:
    """Whether this process may take SCHED_FIFO (tried, then undone), and RLIMIT_RTPRIO."""
    soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    with _sched_fifo(priority) as refused:
        pass
    limit = f"RLIMIT_RTPRIO {_limit(soft)}/{_limit(hard)} (soft/hard)"
    values = {"permitted": refused is None, "rtprio_soft": soft, "rtprio_hard": hard}
    if refused is None:
        by = "" if soft == resource.RLIM_INFINITY or soft >= priority else " by privilege"
        text = f"priority {priority} permitted{by}, {limit}"
    else:
        text = f"priority {priority} refused ({refused}), {limit}; the loop runs without it"
    fix = f"{LIMITS_D}: @realtime - rtprio 98, the user in group realtime, log in again"
    return _verdict("SCHED_FIFO", text, fix, values, warn=refused is not None)


def check_memlock() -> Check:
    """RLIMIT_MEMLOCK: room to lock the control process's memory (nothing is locked here)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    text = f"RLIMIT_MEMLOCK {_limit(soft, 1 << 20)}/{_limit(hard, 1 << 20)} MiB (soft/hard)"
    low = soft != resource.RLIM_INFINITY and soft < LIMITS.memlock_min
    text += f", below {LIMITS.memlock_min >> 20} MiB" if low else ""
    fix = f"{LIMITS_D}: @realtime - memlock unlimited, then log in again"
    return _verdict("memory locking", text, fix, {"soft": soft, "hard": hard}, warn=low)


def _read(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8").strip()
    except OSError:
        return None


def check_governor(root: Path = CPU) -> Check:
    """Every CPU's cpufreq governor: ``performance`` keeps the clock (and the timer) steady."""
    pattern = "cpu[0-9]*/cpufreq/scaling_governor"
    files = sorted(root.glob(pattern), key=lambda p: int(p.parts[-3][3:]))
    governors = {p.parts[-3]: _read(p) or "unreadable" for p in files}
    text = ", ".join(f"{cpu} {g}" for cpu, g in governors.items())
    fix = "sudo cpupower frequency-set -g performance"
    if not governors:
        text, fix = "no cpufreq: a VM or container; cannot tell", f"on the lab PC: {fix}"
    warn = not governors or any(g != "performance" for g in governors.values())
    return _verdict("CPU governor", text, fix, {"governors": governors}, warn=warn)


def _cpu_list(text: str) -> set[int]:
    """The CPUs of a kernel list such as ``2-3,6`` (flags such as ``managed_irq`` ignored)."""
    cpus: set[int] = set()
    for part in text.split(","):
        low, _, high = part.partition("-")
        if low.isdigit() and (high.isdigit() or not high):
            cpus.update(range(int(low), int(high or low) + 1))
    return cpus


def _cpus(cpus: set[int]) -> str:
    return ",".join(map(str, sorted(cpus))) or "none"


def check_isolated(config) -> Check:
    """Isolated CPUs (sysfs, isolcpus, nohz_full): is ``[runner] cpu`` one, and one we may use?"""
    isolated, nohz = _cpu_list(_read(CPU / "isolated") or ""), set()
    for token in (_read(Path("/proc/cmdline")) or "").split(" -- ")[0].split():
        key, _, value = token.partition("=")
        if key in ("isolcpus", "nohz_full"):
            (isolated if key == "isolcpus" else nohz).update(_cpu_list(value))
    cpu, allowed = config.runner.cpu, os.sched_getaffinity(0)
    values = {"isolated": sorted(isolated), "nohz_full": sorted(nohz), "runner_cpu": cpu}
    text = f"isolated {_cpus(isolated)}, nohz_full {_cpus(nohz)}, [runner] cpu {cpu}"
    fail = cpu is not None and cpu not in allowed
    fix = ISOLATE
    if fail:
        text += f": not a CPU this process may use ({_cpus(allowed)})"
        fix = f"start it under taskset -c {cpu} ({OUTSIDE}), or [runner] cpu = one of those"
    elif isolated and cpu not in isolated:
        text, pin = f"{text}: the loop's CPU is not isolated", min(isolated)
        fix = f"[runner] cpu = {pin}"
        if pin not in allowed:
            fix += f", the run under taskset -c {pin} ({OUTSIDE})"
    return _verdict("isolated CPUs", text, fix, values, fail=fail, warn=cpu not in isolated)


def check_blas() -> Check:
    """BLAS/OpenMP thread pools once numpy and scipy.linalg are loaded: a worker inherits the
    loop's CPU and priority, never runs while the loop holds it, and the loop then waits for
    it in a call such as numpy.linalg.eigh. The control process needs one thread."""
    import scipy.linalg  # noqa: F401  (the controller's LAPACK, a pool of its own)
    from threadpoolctl import threadpool_info

    keys = ("internal_api", "user_api", "num_threads", "filepath")
    pools = [{key: pool.get(key) for key in keys} for pool in threadpool_info()]
    text = "; ".join(
        f"{Path(p['filepath'] or '?').name} ({p['internal_api']}) {p['num_threads']} thread(s)"
        for p in pools
    )
    fix = (
        "the control process limits them to 1 at start (align-ctrl run does it); for other"
        " tools set OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1"
    )
    warn = any((p["num_threads"] or 1) > 1 for p in pools)
    return _verdict("BLAS threads", text or "no pool loaded", fix, {"pools": pools}, warn=warn)


def check_rmem(root: Path = NET_CORE) -> Check:
    """The kernel's UDP receive buffer sizes against :class:`Thresholds`."""
    default, most = (_read(root / name) or "" for name in ("rmem_default", "rmem_max"))
    fix = "sudo sysctl -w net.core.rmem_default=1048576 net.core.rmem_max=1048576 (and sysctl.d)"
    if not (default.isdigit() and most.isdigit()):
        return _verdict("UDP receive buffer", f"{root} unreadable; cannot tell", fix, {}, warn=True)
    values = {"rmem_default": int(default), "rmem_max": int(most)}
    low = int(default) < LIMITS.rmem_default_min or int(most) < LIMITS.rmem_max_min
    text = f"rmem_default {default} B, rmem_max {most} B"
    text += f", below {LIMITS.rmem_default_min}/{LIMITS.rmem_max_min} B" if low else ""
    return _verdict("UDP receive buffer", text, fix, values, warn=low)


def check_kortex(config) -> Check:
    """Kinova's kortex_api and its protobuf: a FAIL only when ``hardware.arm = 'kortex'``."""
    found, missing = [], []
    for name in ("kortex_api", "google.protobuf"):
        try:
            version = getattr(importlib.import_module(name), "__version__", "version unknown")
            found.append(f"{name} {version}")
        except Exception as error:  # a broken install fails to import in many ways
            missing.append(f"{name} ({type(error).__name__}: {error})")
    needed = config.hardware.arm == "kortex"
    text = ", ".join(found) if not missing else f"not importable: {', '.join(missing)}"
    text += " (needed only for hardware.arm = 'kortex')" if missing and not needed else ""
    fix = _kortex_hint() if missing else None
    return _verdict("kortex_api", text, fix, {}, fail=bool(missing) and needed, warn=bool(missing))


def _kortex_hint() -> str:
    """The kortex driver's install steps (its module's INSTALL_HINT), found by name."""
    try:
        return str(sys.modules[registry.load("arm", "kortex").__module__].INSTALL_HINT)
    except Exception:  # no kortex driver registered here: the docs have the steps
        return "see docs/kortex.md"


def check_netft(config) -> Check:
    """The configured Net F/T driver as ``run`` makes it: its samples over :data:`NETFT_READ_S`."""
    hw, name = config.hardware, "Net F/T stream"
    if hw.sensor not in ("netft-udp", "netft-can") or hw.emulate_sensor:
        why = f"sensor {hw.sensor!r}" + (" through its emulator" if hw.emulate_sensor else "")
        text = f"{why}: only for a real netft-udp or netft-can sensor (--config FILE)"
        return Check(name, "SKIP", text)
    fix = NETFT_FIX
    sensor = None
    try:
        sensor = registry.load("sensor", hw.sensor)(**hw.sensor_options)
        sensor.start()
        reads, flagged, status, t0 = 0, 0, 0, time.monotonic()
        while time.monotonic() - t0 < NETFT_READ_S:
            reading = sensor.read()
            if reading is not None:
                reads += 1
                if not reading.valid:
                    flagged, status = flagged + 1, reading.status
            time.sleep(5e-4)
        elapsed = time.monotonic() - t0
        samples = getattr(getattr(sensor, "stats", None), "received", reads)
        described = sensor.describe(status)
    except (DriverError, ValueError) as error:
        return Check(name, "FAIL", f"{hw.sensor}: {error}", fix)
    finally:
        if sensor is not None:
            with contextlib.suppress(Exception):
                sensor.close()
    values = {"samples": samples, "rate_hz": samples / elapsed, "reads": reads, "flagged": flagged}
    text = f"{hw.sensor}: {samples} samples in {elapsed:.2f} s ({samples / elapsed:.0f} Hz)"
    text += f", {flagged} flagged (last: {described})" if flagged else ", none flagged"
    if flagged:
        fix = "read the sensor's status (its web page); bias it, reset it, check the load range"
    return _verdict(name, text, fix, values, fail=samples == 0, warn=bool(flagged))
