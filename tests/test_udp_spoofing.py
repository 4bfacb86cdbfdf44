"""No forged wrench (issue 14, item 1): the Net F/T RDT driver against forged records.

On loopback against the device emulator (sim/netft_udp_emulator.py), in lockstep: the emulator
sends one genuine record per ``publish()``, a forger sends records the driver must not take.

* From another source port (or another host): the driver's socket is connected to the sensor's
  (address, RDT port), so the kernel drops them before the driver sees them. They are counted
  by the kernel, in the network namespace's UDP ``NoPorts`` counter (``/proc/net/snmp``:
  datagrams for which no socket matched), and never by the driver (``stats.foreign`` stays 0:
  nothing reached its socket).
* From the sensor's own address and port (what connect() cannot stop) with a sequence number
  that jumps ahead: rejected as implausible for the time elapsed at ``max_rate_hz`` and
  counted in ``stats.implausible``; the genuine records after it are still delivered.

The forged record is the one of the issue: Fx = 200 N, Tz = 7.9 N·m (inside the supervisor's
default limits of 250 N and 8 N·m, so only the driver can refuse it).
"""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest

from align_ctrl.signals import WrenchReading
from hw.netft_protocol import RDTRecord, encode_rdt_record
from hw.netft_udp import NetFTUDP
from sim.netft_udp_emulator import NetFTUDPEmulator

GENUINE = np.array([1.5, -2.25, 30.0, 0.125, -0.5, 0.0625])  # N, N·m
FORGED = np.array([200.0, 0.0, 0.0, 0.0, 0.0, 7.9])  # N, N·m: steers the controller if taken
COUNTS_PER_UNIT = 1_000_000  # the emulator's (and thus the driver's READCALINFO) counts per N, N·m
SWEEP_PORTS = 2000


def _forged(sequence: int) -> bytes:
    counts = tuple(int(c) for c in np.rint(FORGED * COUNTS_PER_UNIT))
    return encode_rdt_record(RDTRecord(sequence, 0, 0, counts))


def _noports() -> int | None:
    """The kernel's count of UDP datagrams no socket took (this network namespace)."""
    snmp = Path("/proc/net/snmp")
    if not snmp.exists():
        return None
    rows = [line.split() for line in snmp.read_text().splitlines() if line.startswith("Udp:")]
    return int(rows[1][rows[0].index("NoPorts")])


class Constant:
    def __call__(self) -> WrenchReading:
        return WrenchReading(t=0.0, sequence=0, wrench_sensor=GENUINE.copy())


@pytest.fixture
def pair():
    emu = NetFTUDPEmulator(Constant())
    drv = NetFTUDP(
        host="127.0.0.1", rdt_port=emu.rdt_port, tcp_port=emu.tcp_port, start_retry_interval_s=0.25
    )
    drv.start()
    first = drv.read()
    assert first is not None
    assert first.sequence == 1
    yield emu, drv
    drv.close()
    emu.close()


def _genuine(reading) -> bool:
    return np.allclose(reading.wrench_sensor, GENUINE, atol=1e-5)


def _read_all(emu, drv, ticks: int) -> list:
    out = []
    for _ in range(ticks):
        emu.publish()
        reading = drv.read()
        if reading is not None:
            out.append(reading)
    return out


def test_a_record_from_another_source_port_is_never_delivered(pair):
    """(a) Fx = 200 N, Tz = 7.9 N·m from the sensor's address but another port, with the very
    sequence numbers the sensor is about to use: dropped by the kernel, counted there."""
    emu, drv = pair
    target = drv._sock.getsockname()
    before = _noports()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as forger:
        forger.bind(("127.0.0.1", 0))
        assert forger.getsockname()[1] != emu.rdt_port
        for sequence in range(2, 12):
            forger.sendto(_forged(sequence), target)  # arrives before the genuine record
            emu.publish()
            reading = drv.read()
            assert reading is not None
            assert reading.sequence == sequence
            assert _genuine(reading), reading  # the genuine record, never the forged one
    assert drv.stats.received == 11  # the forged ten never reached the socket
    assert (drv.stats.foreign, drv.stats.implausible, drv.stats.duplicates) == (0, 0, 0)
    if before is not None:
        assert _noports() - before >= 10  # the kernel counted them: no socket matched


def test_a_forged_jump_ahead_from_the_sensors_own_port_is_rejected_and_the_stream_goes_on(pair):
    """(b) One record from the sensor's own address and port, sequence +100000: implausible
    for the time elapsed; rejected, counted, and every genuine record after it delivered."""
    emu, drv = pair
    assert _read_all(emu, drv, 5)[-1].sequence == 6
    emu._rdt_sock.sendto(_forged(6 + 100_000), drv._sock.getsockname())  # the device's socket
    after = _read_all(emu, drv, 20)
    assert [r.sequence for r in after] == list(range(7, 27))  # none dropped
    assert all(_genuine(r) for r in after)
    assert drv.stats.implausible == 1
    assert (drv.stats.lost, drv.stats.reordered, drv.stats.resyncs) == (0, 0, 0)


def test_a_burst_of_consistent_forged_records_below_the_resync_count_changes_nothing(pair):
    """Seven forged records that continue each other (one fewer than resync_records, 8):
    all rejected; the genuine stream is untouched."""
    emu, drv = pair
    target = drv._sock.getsockname()
    for k in range(7):
        emu._rdt_sock.sendto(_forged(500_000 + k), target)
    after = _read_all(emu, drv, 10)
    assert [r.sequence for r in after] == list(range(2, 12))
    assert all(_genuine(r) for r in after)
    assert (drv.stats.implausible, drv.stats.resyncs) == (7, 0)


@pytest.mark.parametrize("source", ["other-ports", "sensor-port"])
def test_a_sweep_of_forged_records_is_all_rejected_and_the_stream_delivered(pair, source):
    """(c) 2000 forged records: from 2000 source ports (each a new socket: dropped by the
    kernel, counted in NoPorts), or from the sensor's own port with scattered jump-ahead
    sequence numbers (rejected by the driver, counted in stats.implausible). One genuine record
    every 100 forged ones; all of them are delivered, and only they."""
    emu, drv = pair
    target = drv._sock.getsockname()
    rng = np.random.default_rng(14)
    before = _noports()
    delivered = []
    ports = set()
    for k in range(SWEEP_PORTS):
        if source == "other-ports":
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as forger:
                forger.bind(("127.0.0.1", 0))
                ports.add(forger.getsockname()[1])
                forger.sendto(_forged(2 + k // 100), target)  # the next genuine number
        else:
            jump = int(rng.integers(10_000, 1 << 30))
            emu._rdt_sock.sendto(_forged(1 + k // 100 + jump), target)
        if k % 100 == 99:
            emu.publish()
            reading = drv.read()
            assert reading is not None
            delivered.append(reading)
    assert [r.sequence for r in delivered] == list(range(2, 2 + SWEEP_PORTS // 100))
    assert all(_genuine(r) for r in delivered)
    stats = drv.stats
    assert (stats.lost, stats.foreign, stats.resyncs) == (0, 0, 0)
    if source == "other-ports":
        assert len(ports) > SWEEP_PORTS // 2  # the kernel hands out many distinct ports
        assert emu.rdt_port not in ports
        assert stats.received == 1 + SWEEP_PORTS // 100  # no forged record reached the socket
        assert stats.implausible == 0
        if before is not None:
            assert _noports() - before >= SWEEP_PORTS
    else:
        assert stats.implausible == SWEEP_PORTS
        assert stats.received == 1 + SWEEP_PORTS // 100 + SWEEP_PORTS


def test_the_socket_is_connected_to_the_sensor_and_bound_to_the_routed_interface(pair):
    emu, drv = pair
    assert drv._sock.getpeername() == ("127.0.0.1", emu.rdt_port)
    assert drv._sock.getsockname()[0] == "127.0.0.1"  # not 0.0.0.0: one interface only


def test_bind_address_binds_the_socket_to_that_interface():
    emu = NetFTUDPEmulator(Constant())
    drv = NetFTUDP(
        host="127.0.0.1",
        rdt_port=emu.rdt_port,
        tcp_port=emu.tcp_port,
        bind_address="127.0.0.1",
    )
    try:
        drv.start()
        assert drv._sock.getsockname()[0] == "127.0.0.1"
        assert _genuine(drv.read())
    finally:
        drv.close()
        emu.close()


class _Stub:
    """A socket that returns one datagram from another port, then nothing (as if the kernel
    had let it through): the driver's own check counts it as foreign."""

    def __init__(self, port: int) -> None:
        self.queue = [(_forged(2), ("127.0.0.1", port))]

    def recvfrom_into(self, buffer):
        if not self.queue:
            raise BlockingIOError
        data, address = self.queue.pop()
        buffer[: len(data)] = data
        return len(data), address


def test_a_datagram_from_another_port_that_got_through_is_counted_foreign(pair):
    emu, drv = pair
    real, drv._sock = drv._sock, _Stub(emu.rdt_port + 1)
    try:
        assert drv.read() is None
        assert drv.stats.foreign == 1
    finally:
        drv._sock = real


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _timed_pair(clock):
    emu = NetFTUDPEmulator(Constant())
    drv = NetFTUDP(host="127.0.0.1", rdt_port=emu.rdt_port, tcp_port=emu.tcp_port, clock=clock)
    drv.start()
    assert drv.read().sequence == 1
    return emu, drv


@pytest.mark.parametrize(
    ("elapsed_s", "accepted"),
    [(1.0, True), (0.001, False)],
    ids=["gap-plausible-after-1s", "gap-implausible-after-1ms"],
)
def test_a_sequence_jump_is_judged_against_the_time_elapsed(elapsed_s, accepted):
    """The device skips 5000 numbers (as after an outage): plausible after 1 s at 8 kHz, not
    after 1 ms (then the driver follows only after resync_records consistent records)."""
    clock = _Clock()
    emu, drv = _timed_pair(clock)
    try:
        emu._rdt = 5000  # the next record is number 5001
        clock.t += elapsed_s
        emu.publish()
        reading = drv.read()
        if accepted:
            assert reading.sequence == 5001
            assert (drv.stats.lost, drv.stats.implausible) == (4999, 0)
        else:
            assert reading is None
            assert drv.stats.implausible == 1
            readings = _read_all(emu, drv, 7)
            assert [r.sequence for r in readings] == [5008]  # the 8th consistent record
            assert drv.stats.resyncs == 1
            assert drv.stats.implausible == 7
    finally:
        drv.close()
        emu.close()


def test_the_rejections_are_in_the_stats_the_run_summary_prints(pair):
    """``align-ctrl run`` prints ``vars(sensor.stats)``: the new counters are in it."""
    _, drv = pair
    assert {"implausible", "resyncs", "foreign"} <= set(vars(drv.stats))
