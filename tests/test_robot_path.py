"""The lab's robot path end to end: ``align-ctrl commission``, then ``align-ctrl run``, in real
time, on the real drivers (``kortex``, hw/kortex.py; ``netft-udp``, hw/netft_udp.py), against the
MuJoCo world served from another process (tests/standin/gen3_world_server.py) behind a stand-in
``kortex_api`` written from Kinova's documented API (tests/standin/kortex_api) and the
project's Net F/T emulator.

What it proves and what not: docs/hardware.md, "The robot path in CI". Every command runs in a
subprocess with a timeout and its own process group (killed whole on timeout); the world
servers are always terminated.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
import tomli_w

from align_ctrl.config import parse_config
from sim.world import build_world

REPO = Path(__file__).resolve().parents[1]
STANDIN = REPO / "tests" / "standin"
SERVER = STANDIN / "gen3_world_server.py"

# The acceptance at the end of the turn (the world's truth).
MAX_MISALIGNMENT_DEG = 0.005
MAX_LATERAL_FORCE_N = 0.05
# A refusal must come before the valve turns.
MAX_TURN_BEFORE_REFUSAL_RAD = 0.05

REFRESH_TIMEOUT_MS = 10
MAX_CONSECUTIVE_TIMEOUTS = 10

SERVER_START_S = 90.0
COMMISSION_TIMEOUT_S = 300.0
RUN_TIMEOUT_S = 240.0
# A one-turn run is ~10 s of turning at the default 0.1 turn/s (at most twice that, the turn's
# own time limit) plus start-up and the stop: bounded well inside this.
RT_RUN_BOUND_S = 120.0

WORLD = {"engine": "mujoco"}
pytestmark = pytest.mark.realtime

RATE_HZ = float(os.environ.get("ALIGN_CTRL_ROBOT_PATH_RATE_HZ", "500"))
RATES_HZ = (RATE_HZ, RATE_HZ / 2, RATE_HZ / 4)  # tried in turn where the host misses deadlines
REMOUNTED = {"engine": "mujoco", "sensor": {"mount_rpy_deg": [0.0, 0.0, 90.0]}}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    paths = [str(STANDIN), str(REPO)]
    if env.get("PYTHONPATH"):
        paths.append(env["PYTHONPATH"])
    env["PYTHONPATH"] = os.pathsep.join(paths)
    return env


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kill_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):  # already gone
        os.killpg(proc.pid, sig)


@functools.cache
def sched_fifo_permitted() -> tuple[bool, str]:
    """Whether this machine lets a process take SCHED_FIFO (tried in a child process, so the
    test process keeps its scheduling)."""
    if not hasattr(os, "sched_setscheduler"):
        return False, "os.sched_setscheduler does not exist on this platform"
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))"
    result = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=30
    )
    if result.returncode != 0:
        return False, f"SCHED_FIFO is not permitted here: {result.stderr.strip().splitlines()[-1]}"
    return True, "SCHED_FIFO permitted"


@dataclass
class Result:
    """A finished command: exit code, outputs, wall time."""

    args: list[str]
    returncode: int
    stdout: str
    stderr: str
    wall_s: float

    def report(self) -> str:
        return (
            f"$ align-ctrl {' '.join(self.args)}\n-> exit {self.returncode} in {self.wall_s:.1f} s"
            f"\n--- stdout\n{self.stdout.strip()}\n--- stderr\n{self.stderr.strip()}"
        )

    def summary(self) -> dict[str, Any]:
        """``run --json``'s summary (its first JSON line)."""
        for line in self.stdout.splitlines():
            if line.startswith("{"):
                return json.loads(line)
        raise AssertionError(f"no JSON summary in the output\n{self.report()}")


def align_ctrl(args: list[str], cwd: Path, timeout_s: float) -> Result:
    """``align-ctrl ARGS`` in a subprocess of its own process group; killed whole on timeout."""
    start = time.monotonic()
    proc = subprocess.Popen(
        [sys.executable, "-m", "align_ctrl.cli", *args],
        cwd=cwd,
        env=_env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _kill_group(proc, signal.SIGKILL)
        out, err = proc.communicate()
        result = Result(args, -9, out, err, time.monotonic() - start)
        pytest.fail(f"timed out after {timeout_s} s (process group killed)\n{result.report()}")
    finally:
        if proc.poll() is None:
            _kill_group(proc, signal.SIGKILL)
            proc.wait()
    return Result(args, proc.returncode, out, err, time.monotonic() - start)


class WorldServer:
    """The world server in its own process group: started from ``config``, listening on
    ``ports``; stopped (SIGTERM, then SIGKILL) on leaving the block, after which ``truth`` is
    its final TRUTH.json."""

    def __init__(self, config: Path, workdir: Path, ports: dict[str, int], tag: str) -> None:
        self.config, self.ports, self.tag = config, ports, tag
        self.port_file = workdir / f"ports_{tag}.json"
        self.truth_file = workdir / f"truth_{tag}.json"
        self.log_file = workdir / f"server_{tag}.log"
        self.proc: subprocess.Popen | None = None
        self.truth: dict[str, Any] | None = None

    def __enter__(self) -> WorldServer:
        for path in (self.port_file, self.truth_file):
            path.unlink(missing_ok=True)
        fifo, _ = sched_fifo_permitted()
        # The arm's controller has hardware of its own; here it shares two cores with the
        # loop that waits for its answers, so it is served at real-time priority when allowed.
        rt = ["--sched-fifo-priority", "70"] if fifo else []
        with self.log_file.open("w") as log:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    str(SERVER),
                    "--config",
                    str(self.config),
                    "--port-file",
                    str(self.port_file),
                    "--truth-file",
                    str(self.truth_file),
                    "--tcp-port",
                    str(self.ports["tcp_port"]),
                    "--udp-port",
                    str(self.ports["udp_port"]),
                    "--netft-rdt-port",
                    str(self.ports["rdt_port"]),
                    "--netft-tcp-port",
                    str(self.ports["netft_tcp_port"]),
                    *rt,
                ],
                cwd=self.config.parent,
                env=_env(),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        try:
            deadline = time.monotonic() + SERVER_START_S
            while not self.port_file.exists():
                if self.proc.poll() is not None:
                    raise AssertionError(f"the world server exited at start:\n{self.log()}")
                if time.monotonic() > deadline:
                    raise AssertionError(f"the world server did not listen in time:\n{self.log()}")
                time.sleep(0.1)
            listening = json.loads(self.port_file.read_text())
            assert {k: listening[k] for k in self.ports} == self.ports, listening
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        proc = self.proc
        if proc is None:
            return
        if proc.poll() is None:
            _kill_group(proc, signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                _kill_group(proc, signal.SIGKILL)
                proc.wait()
        self.proc = None
        if self.truth_file.exists():
            self.truth = json.loads(self.truth_file.read_text())

    def log(self) -> str:
        return self.log_file.read_text() if self.log_file.exists() else "(no log)"


@dataclass
class Lab:
    """The set-up: a folder, the ports the servers listen on, and the configurations."""

    dir: Path
    ports: dict[str, int]
    sensor_rpy_deg: list[float]

    def config(self, world: dict, commissioning: bool, runner: dict | None = None) -> dict:
        arm_options = {
            "ip": "127.0.0.1",
            "tcp_port": self.ports["tcp_port"],
            "udp_port": self.ports["udp_port"],
            # The driver's watchdog, loosened for CI: the arm's answer comes from a Python
            # process (a MuJoCo step per Refresh) on the same two shared cores as the loop and
            # the other test worker, not from the arm's own controller: a few ms now and then.
            # Still below [runner] watchdog_s (20 ms), so a hung Refresh stays the loop's to
            # cut off. The defaults (3 ms, 5 in a row) are Kinova's example's.
            "refresh_timeout_ms": REFRESH_TIMEOUT_MS,
            "max_consecutive_timeouts": MAX_CONSECUTIVE_TIMEOUTS,
        }
        sensor_options = {
            "host": "127.0.0.1",
            "rdt_port": self.ports["rdt_port"],
            "tcp_port": self.ports["netft_tcp_port"],
        }
        data: dict[str, Any] = {
            "world": world,
            "hardware": {
                "arm": "kortex",
                "arm_options": arm_options,
                "sensor": "netft-udp",
                "sensor_options": sensor_options,
                "sensor_rpy_deg": self.sensor_rpy_deg,
            },
        }
        if commissioning:
            data["commissioning"] = {"file": "rec.json"}
        # The control rate: the Gen3's 1 kHz where this machine keeps it, else 500 Hz (both
        # the loop and the world's step per Refresh: one control period). On CI's two shared
        # cores a tick with the arm's side in a Python process costs about a millisecond,
        # which misses most 1 kHz deadlines: the deadline rules would (rightly) stop the turn.
        # The path under test (drivers, protocols, commissioning, pre-flight, the turn) is the
        # same at either rate; what the loop made of its deadlines is in each run's `timing`.
        runner = {"rate_hz": RATE_HZ, **(runner or {})}
        data["runner"] = {
            "max_consecutive_misses": 10,  # the most the schema allows, and
            "max_miss_fraction": 0.5,  # (the cold first ticks of a process miss most)
            # 25 periods at 500 Hz; the same number of periods at a lower rate (at most 0.2 s)
            "watchdog_s": min(0.2, 25.0 / runner["rate_hz"]),
            **runner,
        }
        parse_config(data, source="the robot-path test")  # a typo fails here, not in a child
        return data

    def write(self, name: str, data: dict) -> Path:
        path = self.dir / name
        path.write_text(tomli_w.dumps(data), encoding="utf-8")
        return path


def true_sensor_rpy_deg(world: dict) -> list[float]:
    """The valve sensor's true mounting in the base frame, from the world itself
    (``R_base_sensor_true``: the valve frame times ``[world.sensor] mount_rpy_deg``)."""
    plant = build_world(parse_config({"world": world}, source="the robot-path test")).plant
    return np.degrees(pin.rpy.matrixToRpy(plant.R_base_sensor_true)).tolist()


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Lab:
    ports = {
        "tcp_port": _free_port(socket.SOCK_STREAM),
        "udp_port": _free_port(socket.SOCK_DGRAM),
        "rdt_port": _free_port(socket.SOCK_DGRAM),
        "netft_tcp_port": _free_port(socket.SOCK_STREAM),
    }
    return Lab(tmp_path_factory.mktemp("robot_path"), ports, true_sensor_rpy_deg(WORLD))


@dataclass
class Commissioned:
    commission: Result
    run: Result | None
    truth: dict[str, Any] | None
    server_log: str
    rate_hz: float  # the rate the host kept: the later runs start there


@pytest.fixture(scope="module")
def commissioned(lab: Lab) -> Commissioned:
    """(a) then (b) on one world server, as in the lab: commission, set the record, run."""
    permitted, why = sched_fifo_permitted()
    if not permitted:
        # Without it, the loop and the stand-in arm share two cores with the other test worker
        # as ordinary processes: the deadline rules would stop the turn, as they should.
        pytest.skip(f"the real-time robot path needs SCHED_FIFO on shared CI cores: {why}")
    for i, rate in enumerate(RATES_HZ):
        runner = {"rate_hz": rate}
        cfg = lab.write("robot.toml", lab.config(WORLD, commissioning=False, runner=runner))
        with WorldServer(cfg, lab.dir, lab.ports, f"ab{i}") as server:
            commission = align_ctrl(
                ["commission", "--config", cfg.name, "--out", "rec.json"],
                lab.dir,
                COMMISSION_TIMEOUT_S,
            )
            if commission_deadline_stop(commission) and rate != RATES_HZ[-1]:
                # The host did not keep the rate: a safe stop that wrote nothing; next rate.
                assert not (lab.dir / "rec.json").exists(), commission.report()
                print(f"at {rate:g} Hz the deadline rules stopped the commissioning safely")
                continue
            run = None
            if commission.returncode == 0 and (lab.dir / "rec.json").exists():
                lab.write("robot.toml", lab.config(WORLD, commissioning=True, runner=runner))
                run = align_ctrl(["run", "--config", cfg.name, "--json"], lab.dir, RUN_TIMEOUT_S)
        break
    truth, log = server.truth, server.log()
    if run is not None and deadline_stop(run) and rate != RATES_HZ[-1]:
        run, truth, log, rate = run_at_a_kept_rate(
            lab, WORLD, WORLD, "ab", RUN_TIMEOUT_S, start_rate=rate, first=run
        )
    return Commissioned(commission, run, truth, log, rate)


def commission_deadline_stop(commission: Result) -> bool:
    """Whether ``commission`` is the supervisor's stop on the deadline rules (exit 3, nothing
    written)."""
    return (
        commission.returncode == 3
        and "does not keep" in commission.stderr
        and "nothing was written" in commission.stderr
    )


def deadline_stop(run: Result) -> bool:
    """Whether ``run`` is the supervisor's stop on the deadline rules (exit 3)."""
    if run.returncode != 3:
        return False
    summary = run.summary()
    return bool(summary.get("stopped")) and "deadline misses" in str(summary.get("stop_reason"))


def assert_a_safe_deadline_stop(run: Result) -> None:
    """A stop on the deadline rules is the loop doing its job on a host that does not keep
    the rate: the turn is not reported done, servoing ended (at rest, or cut off by the
    watchdog), and the reason is in the summary and on stderr."""
    summary = run.summary()
    assert not summary["turn_completed"], run.report()
    assert "does not keep" in run.stderr, run.report()
    if summary.get("stopped_in") == "pre-flight":  # before the turn: the valve never turned
        assert summary["stop_reason"].startswith("the supervisor stopped the pre-flight")
        return
    print("the deadline stop's events:", summary["events"])
    ends = ("at rest; servoing stopped", "the watchdog took the arm out of servoing")
    assert any(end in summary["events"][-1] for end in ends), run.report()


def run_at_a_kept_rate(
    lab: Lab,
    run_world: dict,
    served_world: dict,
    tag: str,
    timeout_s: float,
    runner: dict | None = None,
    start_rate: float = RATE_HZ,
    first: Result | None = None,
) -> tuple[Result, dict[str, Any] | None, str, float]:
    """``run`` at ``start_rate`` (one of RATES_HZ), then, each time the deadline rules stop it
    (checked to be a safe stop), at half the rate on a fresh world server, down to a quarter
    of RATE_HZ: the path under test is the same at any rate (the world steps one control
    period per Refresh); what a host keeps is not. ``first`` is a run already made at
    ``start_rate``. Returns the last run, its world's truth, the server's log and its rate."""
    rates = [rate for rate in RATES_HZ if rate <= start_rate]
    if first is not None:
        assert_a_safe_deadline_stop(first)
        print(f"at {start_rate:g} Hz the deadline rules stopped the run safely; next rate")
        rates = rates[1:]
    for i, rate in enumerate(rates):
        settings = {**(runner or {}), "rate_hz": rate}
        cfg = lab.write(f"robot_{tag}.toml", lab.config(run_world, True, runner=settings))
        served = lab.write(f"world_{tag}.toml", lab.config(served_world, True, runner=settings))
        with WorldServer(served, lab.dir, lab.ports, f"{tag}{i}") as server:
            run = align_ctrl(["run", "--config", cfg.name, "--json"], lab.dir, timeout_s)
        if not deadline_stop(run) or rate == rates[-1]:
            print(f"the run at {rate:g} Hz")
            return run, server.truth, server.log(), rate
        assert_a_safe_deadline_stop(run)
        print(f"at {rate:g} Hz the deadline rules stopped the run safely; next rate")
    raise AssertionError("unreachable: the last rate returns")


def _truth_line(truth: dict[str, Any]) -> str:
    return (
        f"truth: misalignment {truth['misalignment_deg']:.5f}°, lateral force"
        f" {truth['lateral_force_N']:.4f} N, valve turned {truth['valve_turned_rad']:.3f} rad,"
        f" world time {truth['world_time_s']:.3f} s, {truth['steps']} steps, frame gaps"
        f" {truth['frame_id_gaps']}, command_id mismatches {truth['command_id_mismatches']},"
        f" refused calls {truth['refused_calls']}, server time per Refresh (µs)"
        f" {truth['cyclic_handling_us']}"
    )


def _needs_record(lab: Lab, commissioned: Commissioned) -> None:
    if not (lab.dir / "rec.json").exists():
        pytest.fail("no commissioning record: (a) failed\n" + commissioned.commission.report())


# What the reference says of the API, checked on the stand-in itself (in a child process: the
# stand-in must never be importable in the test process, where other tests expect no kortex_api).
_STANDIN_CHECK = """
import json, sys, time
from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
from kortex_api.autogen.messages import Base_pb2, BaseCyclic_pb2, Session_pb2
from kortex_api.Exceptions.KClientException import KClientException
from kortex_api.Exceptions.KServerException import KServerException
from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
from kortex_api.SessionManager import SessionManager
from kortex_api.TCPTransport import TCPTransport
from kortex_api.UDPTransport import UDPTransport

ports = json.loads(sys.argv[1])
out = {}
try:
    TCPTransport().connect("192.168.1.10", ports["tcp_port"])
except KClientException as error:
    out["not_loopback"] = str(error)
routers = {}
for name, transport in (("tcp", TCPTransport()), ("udp", UDPTransport())):
    transport.connect("127.0.0.1", ports[name + "_port"])
    router = RouterClient(transport, lambda error: None)
    info = Session_pb2.CreateSessionInfo()
    info.username, info.password = "admin", "admin"
    info.session_inactivity_timeout, info.connection_inactivity_timeout = 10000, 2000
    SessionManager(router).CreateSession(info)
    routers[name] = (router, transport)
base, cyclic = BaseClient(routers["tcp"][0]), BaseCyclicClient(routers["udp"][0])
feedback = cyclic.RefreshFeedback()
out["actuators"] = len(feedback.actuators)
out["positions_deg"] = [a.position for a in feedback.actuators]
command = BaseCyclic_pb2.Command()
for a in feedback.actuators:
    c = command.actuators.add()
    c.flags, c.position = 1, a.position
try:
    command.actuators[0].command_id = -1
except ValueError:
    out["uint32_checked"] = True
try:
    command.actuators[0].positon = 1.0
except AttributeError:
    out["unknown_field_refused"] = True
options = RouterClientSendOptions()
options.timeout_ms = 1000
try:
    cyclic.Refresh(command, 0, options)
except KServerException as error:
    out["single_level_refresh"] = error.get_error_sub_code()
mode = Base_pb2.ServoingModeInformation()
mode.servoing_mode = Base_pb2.LOW_LEVEL_SERVOING
base.SetServoingMode(mode)
out["low_level_refresh_frame"] = cyclic.Refresh(command, 0, options).frame_id
mode.servoing_mode = Base_pb2.SINGLE_LEVEL_SERVOING
base.SetServoingMode(mode)
for router, transport in routers.values():
    SessionManager(router).CloseSession()
    transport.disconnect()
import socket
mute = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # an arm that never answers in time
mute.bind(("127.0.0.1", 0))
silent = UDPTransport()
silent.connect("127.0.0.1", mute.getsockname()[1])
options.timeout_ms = 3
start = time.monotonic()
try:
    BaseCyclicClient(RouterClient(silent, None)).Refresh(command, 0, options)
except TimeoutError as error:
    out["timeout"] = [str(error), time.monotonic() - start]
print(json.dumps(out))
"""


def test_standin_behaves_as_the_reference_says(lab: Lab) -> None:
    """The stand-in's own check, before the drivers rely on it: loopback only, sessions,
    feedback positions in [0, 360), checked message fields, Refresh refused in single-level
    servoing (WRONG_SERVOING_MODE) and served in low level, a Refresh without an answer within
    ``timeout_ms`` raising."""
    cfg = lab.write("standin_check.toml", lab.config(WORLD, commissioning=False))
    with WorldServer(cfg, lab.dir, lab.ports, "check") as server:
        result = subprocess.run(
            [sys.executable, "-c", _STANDIN_CHECK, json.dumps(lab.ports)],
            env=_env(),
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    print(out)
    assert "loopback" in out["not_loopback"]
    assert out["actuators"] == 7
    assert all(0.0 <= p < 360.0 for p in out["positions_deg"])
    assert out["uint32_checked"]
    assert out["unknown_field_refused"]
    assert out["single_level_refresh"] == "WRONG_SERVOING_MODE"
    assert out["low_level_refresh_frame"] == 0
    message, waited_s = out["timeout"]
    assert message == "timeout detected: BaseCyclicClient::Refresh"
    assert 0.003 <= waited_s < 1.0
    truth = server.truth
    assert truth is not None
    assert truth["steps"] == 1  # one Refresh in low level: one world step
    assert truth["mode_changes"] == ["LOW_LEVEL_SERVOING", "SINGLE_LEVEL_SERVOING"]


def test_a_commission_agrees(commissioned: Commissioned) -> None:
    result = commissioned.commission
    print(result.report())
    assert result.returncode == 0, result.report()
    assert "agrees" in result.stdout, result.report()


def test_b_run_meets_the_acceptance(lab: Lab, commissioned: Commissioned) -> None:
    _needs_record(lab, commissioned)
    run, truth = commissioned.run, commissioned.truth
    assert run is not None
    print(run.report())
    assert truth is not None, f"the world server wrote no truth\n{commissioned.server_log}"
    print(_truth_line(truth))
    assert run.returncode == 0, run.report()
    summary = run.summary()
    assert summary["turn_completed"], run.report()
    assert truth["frame_id_gaps"] == 0, truth
    assert truth["command_id_mismatches"] == 0, truth
    _assert_the_turn_ends_aligned(summary, truth)


def _assert_the_turn_ends_aligned(summary: dict, truth: dict) -> None:
    """The world's truth at the end of the turn (the run's ``end_of_turn.tick``, in the
    server's last low-level segment: the turn's), within the acceptance; at rest it is printed."""
    tick = summary["end_of_turn"]["tick"]
    segment = truth["segments"][-1]
    misalignment, lateral, _ = segment[min(tick, len(segment) - 1)]
    line = (
        f"end of the turn (tick {tick}): misalignment {misalignment:.5f}°, lateral force"
        f" {lateral:.4f} N; at rest: {_truth_line(truth)}"
    )
    print(line)
    assert misalignment <= MAX_MISALIGNMENT_DEG, line
    assert lateral <= MAX_LATERAL_FORCE_N, line


def test_c_remounted_sensor_is_refused_before_the_turn(
    lab: Lab, commissioned: Commissioned
) -> None:
    """The sensor turned 90° about z after commissioning: the same configuration and record
    must not turn the valve (run re-probes the grasp before turning)."""
    _needs_record(lab, commissioned)
    run, truth, log, _ = run_at_a_kept_rate(
        lab, WORLD, REMOUNTED, "c", RUN_TIMEOUT_S, start_rate=commissioned.rate_hz
    )
    print(run.report())
    assert truth is not None, f"the world server wrote no truth\n{log}"
    print(_truth_line(truth))
    assert run.returncode != 0, run.report()
    assert abs(truth["valve_turned_rad"]) < MAX_TURN_BEFORE_REFUSAL_RAD, _truth_line(truth)
    message = (run.stdout + run.stderr).lower()
    assert "sensor" in message, run.report()
    assert "mount" in message or "frame" in message, run.report()
    assert "commission again" in message, run.report()


def test_d_run_pinned_at_sched_fifo(lab: Lab, commissioned: Commissioned) -> None:
    """The same run on one CPU at SCHED_FIFO 80, where the machine permits it."""
    permitted, why = sched_fifo_permitted()
    if not permitted:
        pytest.skip(why)
    _needs_record(lab, commissioned)
    runner = {"cpu": 0, "sched_fifo_priority": 80}
    run, truth, log, _ = run_at_a_kept_rate(
        lab, WORLD, WORLD, "d", RT_RUN_BOUND_S, runner=runner, start_rate=commissioned.rate_hz
    )
    print(run.report())
    assert truth is not None, f"the world server wrote no truth\n{log}"
    print(_truth_line(truth))
    assert run.returncode == 0, run.report()
    assert run.wall_s < RT_RUN_BOUND_S
    granted = run.summary()["realtime"]
    assert granted.get("sched_fifo"), granted
    assert granted.get("cpu") == 0, granted
    _assert_the_turn_ends_aligned(run.summary(), truth)
