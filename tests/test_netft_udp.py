"""Net F/T RDT: codec bytes, sequence accounting, and the driver against the emulator.

The driver and emulator talk over real loopback sockets. Lockstep tests call
``emulator.publish()`` and then ``driver.read()``: on Linux a loopback datagram is queued at
the receiver before ``sendto`` returns, so no waiting is needed there; the few tests of the
free-running mode poll with short, bounded deadlines.
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from align_ctrl import registry
from align_ctrl.config import AlignConfig
from align_ctrl.configure import supervisor_settings
from align_ctrl.signals import WrenchReading
from hw.interfaces import (
    DriverError,
    LifecycleState,
    create_wrench_sensor,
)
from hw.netft_protocol import (
    SEQUENCE_MODULUS,
    Calibration,
    CalInfo,
    ProtocolError,
    RDTCommand,
    RDTRecord,
    StatusClass,
    classify_status,
    decode_calinfo_response,
    decode_rdt_records,
    decode_rdt_request,
    decode_status,
    encode_calinfo_response,
    encode_rdt_record,
    encode_rdt_request,
    encode_tcp_command,
    is_saturated,
    parse_netftapi2,
    status_reason,
    unit_code,
    unit_to_si,
)
from hw.netft_sequence import Arrival, SequenceTracker, sequence_difference
from hw.netft_udp import NetFTUDP
from sim.faults import FaultInjector, FaultSpec
from sim.netft_udp_emulator import NetFTUDPEmulator
from sim.plant import SimWrenchSensor
from sim.world import build_world

TRACKER = {"window": 1024, "max_jump": 1 << 20, "resync_records": 8, "resync_step": 64}
LBF_N = 4.4482216152605
LBF_IN_NM = 0.112984829  # ATI / NIST: 1 lbf·in = 0.112 984 829 N·m (9 digits)
WRENCH = np.array([1.5, -2.25, 30.0, 0.125, -0.5, 0.0625])  # N, N·m


def _plant():
    """The default world's spring-model plant (stepped once per control period)."""
    return build_world(AlignConfig()).plant


# --- codec: bytes ------------------------------------------------------------------------------


def test_rdt_request_bytes_are_big_endian_with_full_32_bit_count():
    assert encode_rdt_request(RDTCommand.REALTIME) == bytes.fromhex("1234 0002 00000000")
    assert encode_rdt_request(RDTCommand.STOP) == bytes.fromhex("1234 0000 00000000")
    assert encode_rdt_request(RDTCommand.BIAS) == bytes.fromhex("1234 0042 00000000")
    # A count above 16 bits must fill all four bytes (one public driver repeats the low half).
    assert encode_rdt_request(RDTCommand.BUFFERED, 0x00012345) == bytes.fromhex(
        "1234 0003 00012345"
    )
    assert decode_rdt_request(bytes.fromhex("1234 0041 0000000a")) == (0x41, 10, None, None)


def test_extended_request_matches_the_manual_example():
    # ATI: real-time streaming to multicast 224.0.5.128, port 28250 (0x6e 0x5a).
    data = encode_rdt_request(RDTCommand.REALTIME, 0, address="224.0.5.128", port=28250)
    assert data == bytes.fromhex("1234 8002 00000000 e0000580 6e5a")
    assert decode_rdt_request(data) == (RDTCommand.REALTIME, 0, "224.0.5.128", 28250)


@pytest.mark.parametrize(
    "data",
    [
        bytes.fromhex("4321 0002 00000000"),  # wrong header
        bytes.fromhex("1234 0002 000000"),  # short
        bytes.fromhex("1234 8002 00000000"),  # extended flag without address
        bytes.fromhex("1234 0002 00000000 e0000580 6e5a"),  # address without flag
    ],
)
def test_bad_rdt_requests_are_rejected(data):
    with pytest.raises(ProtocolError):
        decode_rdt_request(data)


def test_rdt_record_bytes_and_round_trip():
    record = RDTRecord(1, 0xFFFFFFFF, 0x80020000, (1, -1, 2**31 - 1, -(2**31), 0, 1000))
    data = encode_rdt_record(record)
    assert len(data) == 36
    assert data[:12] == bytes.fromhex("00000001 ffffffff 80020000")
    assert data[12:20] == bytes.fromhex("00000001 ffffffff")  # two's complement, big-endian
    assert decode_rdt_records(data) == [record]


def test_record_counts_must_fit_signed_32_bits():
    with pytest.raises(ValueError, match="signed 32-bit"):
        encode_rdt_record(RDTRecord(1, 1, 0, (2**31, 0, 0, 0, 0, 0)))


def test_datagram_holds_n_records_and_other_lengths_are_rejected():
    records = [RDTRecord(i, 100 + i, 0, (i, 0, 0, 0, 0, -i)) for i in range(1, 6)]
    data = b"".join(encode_rdt_record(r) for r in records)
    assert decode_rdt_records(data) == records
    for size in (0, 1, 35, 37, 71, 73):
        with pytest.raises(ProtocolError, match="multiple of 36"):
            decode_rdt_records(data[:size] if size <= len(data) else data + bytes(size - 180))


def test_readcalinfo_request_and_response_bytes():
    assert encode_tcp_command() == b"\x01" + bytes(19)
    reply = bytes.fromhex("1234 01 01 000f4240 000003e8 0001 0002 0003 0004 0005 0006")
    info = decode_calinfo_response(reply)
    assert info == CalInfo(1, 1, 1_000_000, 1_000, (1, 2, 3, 4, 5, 6))
    assert encode_calinfo_response(info) == reply
    calibration = Calibration.from_calinfo(info)
    assert (calibration.force_unit, calibration.torque_unit) == ("lbf", "lbf-in")


@pytest.mark.parametrize(
    "reply",
    [
        bytes.fromhex("1234 02 03 000f4240 000f4240 0001 0001 0001 0001 0001"),  # 22 bytes
        bytes.fromhex("1234 02 03 000f4240 000f4240 0001 0001 0001 0001 0001 0001 00"),  # 25
        bytes.fromhex("4321 02 03 000f4240 000f4240 0001 0001 0001 0001 0001 0001"),  # header
        bytes.fromhex("1234 00 03 000f4240 000f4240 0001 0001 0001 0001 0001 0001"),  # 0-based
        bytes.fromhex("1234 02 07 000f4240 000f4240 0001 0001 0001 0001 0001 0001"),  # code 7
        bytes.fromhex("1234 02 03 00000000 000f4240 0001 0001 0001 0001 0001 0001"),  # cpf 0
    ],
)
def test_bad_readcalinfo_responses_are_rejected(reply):
    with pytest.raises(ProtocolError):
        decode_calinfo_response(reply)


# --- units and netftapi2.xml -------------------------------------------------------------------


def test_unit_factors_to_si():
    assert unit_to_si("force", "lbf") == LBF_N
    assert unit_to_si("torque", "lbf-in") == pytest.approx(LBF_IN_NM, abs=5e-10)
    assert unit_to_si("torque", "lbf-ft") == pytest.approx(12 * LBF_IN_NM, rel=1e-8)
    assert unit_to_si("force", "klbf") == pytest.approx(1000 * LBF_N)
    assert unit_to_si("force", "kgf") == 9.80665
    assert unit_to_si("force", "g") == pytest.approx(9.80665e-3)
    assert unit_to_si("torque", "N-mm") == pytest.approx(1e-3)
    assert unit_to_si("torque", "kg-cm") == pytest.approx(9.80665e-2)
    assert unit_to_si("torque", "kN-m") == 1000.0


def test_unit_codes_are_one_based_and_spellings_agree():
    assert [unit_code("force", u) for u in ("lbf", "N", "klbf", "kN", "kgf", "g")] == [
        1,
        2,
        3,
        4,
        5,
        6,
    ]
    names = ("lbf-in", "lbf-ft", "N-m", "N-mm", "kg-cm", "kN-m")
    assert [unit_code("torque", u) for u in names] == [1, 2, 3, 4, 5, 6]
    assert {unit_code("torque", u) for u in ("N-m", "Nm", "n m", "N·m", "N-M")} == {3}
    assert {unit_code("torque", u) for u in ("N-mm", "Nmm")} == {4}
    with pytest.raises(ProtocolError, match="unknown force unit"):
        unit_code("force", "stone")
    with pytest.raises(ProtocolError, match="unit code 0"):
        unit_code("torque", 0)


def test_calibration_converts_counts_to_si():
    cal = Calibration(1_000_000, 1_000, "lbf", "lbf-in")
    si = np.array([1_000_000, -2_000_000, 0, 1_000, 0, -500]) * cal.si_per_count
    expected = [LBF_N, -2 * LBF_N, 0.0, LBF_IN_NM, 0.0, -0.5 * LBF_IN_NM]
    np.testing.assert_allclose(si, expected, rtol=1e-8)
    with pytest.raises(ValueError, match="counts_per_torque"):
        Calibration(1e6, 0.0)


NETFTAPI2 = """<?xml version="1.0" encoding="utf-8"?>
<netft><prodname>Net F/T</prodname><cfgcpf>1.0e6</cfgcpf><cfgcpt>1000</cfgcpt>
<scfgfu>lbf</scfgfu><scfgtu>lbf-in</scfgtu><runstat>0x00000000</runstat></netft>"""


def test_netftapi2_xml_is_parsed():
    cal = parse_netftapi2(NETFTAPI2)
    assert (cal.counts_per_force, cal.counts_per_torque) == (1e6, 1000.0)
    assert (cal.force_unit, cal.torque_unit, cal.source) == ("lbf", "lbf-in", "http")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("<cfgcpt>1000</cfgcpt>", ""), "cfgcpt> exactly once"),
        (("<cfgcpt>1000</cfgcpt>", "<cfgcpt>1</cfgcpt><cfgcpt>2</cfgcpt>"), "exactly once"),
        (("<cfgcpf>1.0e6</cfgcpf>", "<cfgcpf>lots</cfgcpf>"), "positive number"),
        (("<cfgcpf>1.0e6</cfgcpf>", "<cfgcpf>-5</cfgcpf>"), "positive number"),
        (("<scfgtu>lbf-in</scfgtu>", "<scfgtu>furlong</scfgtu>"), "unknown torque unit"),
        (("</netft>", ""), "well-formed"),
    ],
)
def test_netftapi2_xml_errors(edit, message):
    with pytest.raises(ProtocolError, match=message):
        parse_netftapi2(NETFTAPI2.replace(*edit))


# --- status word -------------------------------------------------------------------------------


def test_status_classification():
    assert classify_status(0) is StatusClass.HEALTHY
    assert classify_status(0x80010000) is StatusClass.WARNING
    assert classify_status(0x00010000) is StatusClass.SERIOUS  # latch bit without summary
    assert classify_status(0x80010001) is StatusClass.SERIOUS
    assert classify_status(0x80020000) is StatusClass.SERIOUS
    assert is_saturated(0x80020000)
    assert not is_saturated(0x80010000)


def test_status_decoding_and_reason():
    assert decode_status(0x90000000) == ("error", "analog_board")
    assert decode_status(0x80020004) == ("error", "saturation", "temperature")
    assert decode_status(0x00008000) == ("bit15",)
    assert status_reason(0) == "healthy (0x00000000)"
    reason = status_reason(0x80020000)
    assert reason.startswith("serious (0x80020000)")
    assert "saturation" in reason
    assert status_reason(0x80010000).startswith("warning")
    assert "undocumented bit 15" in status_reason(0x80008000)


# --- sequence accounting -----------------------------------------------------------------------


def test_sequence_difference_across_the_wrap():
    assert sequence_difference(0, SEQUENCE_MODULUS - 1) == 1
    assert sequence_difference(SEQUENCE_MODULUS - 1, 0) == -1
    assert sequence_difference(5, 5) == 0
    assert sequence_difference(3, SEQUENCE_MODULUS - 3) == 6


@given(st.integers(0, SEQUENCE_MODULUS - 1), st.integers(-(2**31), 2**31 - 1))
def test_sequence_difference_inverts_modular_addition(start, step):
    assert sequence_difference((start + step) % SEQUENCE_MODULUS, start) == step


@st.composite
def arrivals(draw):
    """A stream of n records seen through a bad network: some lost, some duplicated, some
    displaced by a few places (always within the tracker's window)."""
    n = draw(st.integers(1, 200))
    order = []
    for index in range(1, n + 1):
        if draw(st.booleans()) and draw(st.booleans()):
            continue  # lost
        order.extend([index] * draw(st.integers(1, 2)))
    # Displace by swapping near neighbours.
    for _ in range(draw(st.integers(0, len(order)))):
        if len(order) < 2:
            break
        i = draw(st.integers(0, len(order) - 2))
        j = min(len(order) - 1, i + draw(st.integers(1, 5)))
        order[i], order[j] = order[j], order[i]
    return order


@given(st.integers(SEQUENCE_MODULUS - 300, SEQUENCE_MODULUS - 1) | st.just(0), arrivals())
def test_tracker_accounts_loss_duplicates_and_order_across_the_wrap(origin, order):
    tracker = SequenceTracker(last=origin, **TRACKER)
    counts = {a: 0 for a in Arrival}
    lost = 0
    for index in order:
        verdict = tracker.observe((origin + index) % SEQUENCE_MODULUS)
        counts[verdict.arrival] += 1
        lost += verdict.gap - verdict.recovered
    newest = max(order, default=0)
    distinct = set(order)
    accepted = sum(1 for k, v in enumerate(order) if v > max(order[:k], default=0))
    assert counts[Arrival.IMPLAUSIBLE] == 0
    assert counts[Arrival.NEW] == accepted
    assert counts[Arrival.DUPLICATE] == len(order) - len(distinct)
    assert counts[Arrival.REORDERED] == len(distinct) - accepted
    assert lost == newest - len(distinct)  # never-received numbers up to the newest
    assert tracker.newest == (origin + newest) % SEQUENCE_MODULUS


def test_tracker_rejects_implausible_jumps_and_resynchronises():
    tracker = SequenceTracker(last=0, max_jump=1000, window=64, resync_records=3, resync_step=16)
    assert tracker.observe(1).arrival is Arrival.NEW
    assert tracker.observe(2**31 + 7).arrival is Arrival.IMPLAUSIBLE  # random content
    assert tracker.observe(3) == (Arrival.NEW, 1, False, False)  # stream carries on
    # A genuine jump (long outage) is followed by records that continue from it: the tracker
    # follows only on the third consistent one.
    assert tracker.observe(50_000).arrival is Arrival.IMPLAUSIBLE
    assert tracker.observe(50_001).arrival is Arrival.IMPLAUSIBLE
    verdict = tracker.observe(50_002)
    assert verdict.arrival is Arrival.NEW
    assert verdict.resynced
    assert verdict.gap == 49_998
    assert tracker.observe(50_003).gap == 0


def test_tracker_takes_only_plausible_jumps_and_a_forged_one_changes_nothing():
    tracker = SequenceTracker(last=0, **TRACKER)
    assert tracker.observe(1, max_ahead=10).arrival is Arrival.NEW
    # Ahead by more than the sensor can have produced: rejected, and the stream goes on.
    assert tracker.observe(100_001, max_ahead=10).arrival is Arrival.IMPLAUSIBLE
    assert tracker.observe(2, max_ahead=10) == (Arrival.NEW, 0, False, False)
    assert tracker.observe(12, max_ahead=10) == (Arrival.NEW, 9, False, False)
    assert tracker.observe(23, max_ahead=10).arrival is Arrival.IMPLAUSIBLE
    # Genuine records between forged ones break the run: no resynchronisation, ever.
    for k in range(50):
        assert tracker.observe(500_000 + k, max_ahead=10).arrival is Arrival.IMPLAUSIBLE
        assert tracker.observe(13 + k, max_ahead=10).arrival is Arrival.NEW
    assert tracker.newest == 62


@pytest.mark.parametrize(
    "kwargs",
    [
        {"window": 0, "max_jump": 10, "resync_records": 2, "resync_step": 1},
        {"window": 10, "max_jump": 5, "resync_records": 2, "resync_step": 1},
        {"window": 10, "max_jump": 10, "resync_records": 1, "resync_step": 1},
        {"window": 10, "max_jump": 10, "resync_records": 2, "resync_step": 0},
    ],
    ids=["window-0", "jump-below-window", "resync-1", "step-0"],
)
def test_tracker_rejects_inconsistent_limits(kwargs):
    with pytest.raises(ValueError, match="need window"):
        SequenceTracker(**kwargs)


# --- driver ↔ emulator -------------------------------------------------------------------------


class Constant:
    """A source of one fixed SI wrench; ``value`` can be changed between samples."""

    def __init__(self, value=WRENCH):
        self.value = np.asarray(value, dtype=float)
        self.calls = 0

    def __call__(self) -> WrenchReading:
        self.calls += 1
        return WrenchReading(t=0.0, sequence=self.calls, wrench_sensor=self.value.copy())


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def make():
    """Build emulator + driver pairs that are closed at the end of the test."""
    opened = []

    def build(source=None, *, faults=None, emulator=None, **driver_options):
        emu = NetFTUDPEmulator(source or Constant(), faults=faults, **(emulator or {}))
        opened.append(emu)
        options = {"host": "127.0.0.1", "rdt_port": emu.rdt_port, "start_retry_interval_s": 0.25}
        if emu.tcp_port is not None:
            options["tcp_port"] = emu.tcp_port
        if emu.http_port is not None:
            options["http_port"] = emu.http_port
        driver = NetFTUDP(**(options | driver_options))
        opened.append(driver)
        return emu, driver

    yield build
    for thing in reversed(opened):
        thing.close()


def one_count(cal: Calibration) -> np.ndarray:
    return cal.si_per_count


def test_driver_is_registered():
    assert "netft-udp" in registry.names("sensor")
    assert isinstance(create_wrench_sensor("netft-udp", host="192.0.2.1"), NetFTUDP)


@pytest.mark.parametrize("source", ["tcp", "http"])
def test_counts_per_unit_are_read_from_the_sensor(make, source):
    # Non-default counts and non-SI units: a hard-coded 1e6 or a missing unit factor fails.
    config = {"counts_per_force": 1_000_000, "counts_per_torque": 1_000}
    config |= {"force_unit": "lbf", "torque_unit": "lbf-in", "http_port": 0}
    emu, drv = make(emulator=config, calibration_source=source)
    drv.start()
    cal = drv.calibration
    assert (cal.counts_per_force, cal.counts_per_torque) == (1_000_000, 1_000)
    assert (cal.force_unit, cal.torque_unit, cal.source) == ("lbf", "lbf-in", source)
    emu.publish()
    reading = drv.read()
    assert reading.valid
    assert not reading.saturated
    assert reading.status == 0
    np.testing.assert_array_less(np.abs(reading.wrench_sensor - WRENCH), one_count(cal))
    # One count of torque is 1e-3 lbf·in here, not 1e-6 N·m.
    assert cal.si_per_count[3] == pytest.approx(LBF_IN_NM / 1000, rel=1e-8)


def test_manual_calibration_needs_no_tcp(make):
    emu, drv = make(
        emulator={"tcp_port": None, "counts_per_torque": 2_000},
        calibration_source="manual",
        counts_per_force=1e6,
        counts_per_torque=2e3,
        force_unit="N",
        torque_unit="Nm",
    )
    drv.start()
    emu.publish()
    np.testing.assert_allclose(drv.read().wrench_sensor, WRENCH, atol=1e-3)


@pytest.mark.parametrize(
    ("options", "named"),
    [
        ({"host": ""}, "host"),
        ({"rdt_port": 0}, "rdt_port"),
        ({"tcp_port": 70000}, "tcp_port"),
        ({"http_port": "80"}, "http_port"),
        ({"calibration_source": "xml"}, "calibration_source"),
        ({"calibration_source": "manual", "counts_per_force": 1e6}, "counts_per_torque"),
        ({"counts_per_force": 1e6}, "only apply with calibration_source='manual'"),
        ({"receive_timeout_s": 0.0}, "receive_timeout_s"),
        ({"receive_timeout_s": math.nan}, "receive_timeout_s"),
        ({"start_retries": -1}, "start_retries"),
        ({"start_retry_interval_s": -1}, "start_retry_interval_s"),
        ({"clock": 3.0}, "clock"),
        ({"deliver_invalid": "yes"}, "deliver_invalid"),
        ({"buffered": 1}, "buffered"),
        ({"sequence_window": 0}, "sequence_window"),
        ({"start_command": RDTCommand.BIAS}, "does not start a stream"),
        ({"start_command": 0x8002}, "start_command"),
    ],
)
def test_options_are_validated(options, named):
    with pytest.raises(ValueError, match=named):
        NetFTUDP(**({"host": "192.0.2.1"} | options))


def test_manual_calibration_rejects_unknown_unit():
    with pytest.raises(ValueError, match="unknown torque unit"):
        NetFTUDP(
            host="192.0.2.1",
            calibration_source="manual",
            counts_per_force=1e6,
            counts_per_torque=1e6,
            force_unit="N",
            torque_unit="furlong-stone",
        )


def test_start_fails_clearly_when_calibration_is_not_answered():
    mute = socket.create_server(("127.0.0.1", 0))  # accepts (kernel backlog), never replies
    try:
        port = mute.getsockname()[1]
        drv = NetFTUDP(host="127.0.0.1", tcp_port=port, calibration_timeout_s=0.1)
        with pytest.raises(DriverError, match="did not answer READCALINFO"):
            drv.start()
    finally:
        mute.close()
    with pytest.raises(DriverError, match="did not answer READCALINFO"):
        NetFTUDP(host="127.0.0.1", tcp_port=port, calibration_timeout_s=0.1).start()  # refused


def test_start_fails_clearly_when_http_calibration_is_missing(make):
    emu, drv = make(emulator={"http_port": 0}, calibration_source="http", calibration_timeout_s=0.1)
    drv.http_port = emu.tcp_port  # not a web server: the request fails
    with pytest.raises(DriverError, match=r"netftapi2\.xml"):
        drv.start()


def test_start_fails_clearly_when_the_sensor_never_streams(make):
    emu, drv = make(
        emulator={"lose_first_commands": 100}, start_retries=2, start_retry_interval_s=0.02
    )
    with pytest.raises(DriverError, match=r"no RDT data .* after 3 start requests"):
        drv.start()
    emu.publish()  # handles what is still queued at the device
    assert emu.injected["command_lost"] == 4  # three starts and the final stop


def test_start_is_resent_when_the_first_request_is_lost(make):
    emu, drv = make(
        emulator={"lose_first_commands": 2}, start_retries=5, start_retry_interval_s=0.05
    )
    drv.start()
    assert emu.injected["command_lost"] == 2
    assert [c.command for c in emu.commands] == [RDTCommand.REALTIME]
    assert drv.read() is not None


def test_start_command_can_be_overridden(make):
    emu, drv = make(start_command=RDTCommand.MULTI_UNIT)
    drv.start()
    assert [c.command for c in emu.commands] == [RDTCommand.MULTI_UNIT]
    assert drv.read().valid


def test_read_drains_to_the_newest_datagram(make):
    emu, drv = make()
    drv.start()
    first = drv.read()  # the record the device sends at once on start
    assert first.sequence == 1
    for _ in range(20):
        emu.publish()
    newest = drv.read()
    assert newest.sequence == 21
    assert drv.stats.received == 21
    assert drv.read() is None  # nothing new, and nothing returned twice
    assert (drv.stats.lost, drv.stats.duplicates, drv.stats.reordered) == (0, 0, 0)


def test_buffered_mode_parses_every_record(make):
    emu, drv = make(emulator={"buffer_size": 5}, buffered=True)
    drv.start()
    assert emu.commands[-1].command == RDTCommand.BUFFERED
    assert drv.read().sequence == 1  # the start answer: a datagram of one record
    for _ in range(4):
        emu.publish()
    assert drv.read() is None  # four records are waiting in the device's batch
    emu.publish()
    assert drv.read().sequence == 6
    assert drv.stats.received == 6
    assert emu.datagrams_sent == 2


def run_with_faults(make, spec, ticks=300, **driver_options):
    emu, drv = make(**driver_options)
    drv.start()
    emu.faults = FaultInjector(spec)  # once streaming, so that start-up is not what is tested
    readings = [drv.read()]
    for _ in range(ticks):
        emu.publish()
        readings.append(drv.read())
    emu.faults = FaultInjector(None)  # one clean record settles trailing loss / held reorder
    emu.publish()
    readings.append(drv.read())
    readings = [r for r in readings if r is not None]
    sequences = [r.sequence for r in readings]
    assert sequences == sorted(set(sequences)), "each returned sample is newer than the last"
    return emu, drv, readings


@pytest.mark.parametrize(
    ("fault", "expect"),
    [
        ("loss", lambda s, n: (s.lost, s.duplicates, s.reordered) == (n, 0, 0)),
        ("duplicate", lambda s, n: (s.lost, s.duplicates, s.reordered) == (0, n, 0)),
        ("reorder", lambda s, n: (s.lost, s.duplicates, s.reordered) == (0, 0, n)),
        # The old datagram is re-sent instead of the current one: a duplicate and a loss.
        ("stale", lambda s, n: (s.lost, s.duplicates, s.reordered) == (n, n, 0)),
        # Wrong lengths are malformed, 36 random bytes an implausible sequence jump.
        (
            "garbage",
            lambda s, n: (
                (s.malformed + s.implausible, s.lost, s.reordered, s.duplicates) == (n, 0, 0, 0)
            ),
        ),
    ],
)
def test_transport_faults_land_in_the_right_counter(make, fault, expect):
    emu, drv, readings = run_with_faults(make, FaultSpec(**{fault: 0.1}, stale_age=20, seed=3))
    n = emu.injected[fault]
    assert n > 5, "the fault must actually happen for the test to mean anything"
    assert expect(drv.stats, n), (drv.stats, n)
    assert drv.stats.invalid == 0
    assert all(r.valid and np.all(np.isfinite(r.wrench_sensor)) for r in readings)


def test_serious_status_is_returned_invalid_and_not_usable(make):
    emu, drv, readings = run_with_faults(make, FaultSpec(status_error=0.1, seed=1))
    n = emu.injected["status_error"]
    bad = [r for r in readings if not r.valid]
    assert n > 5
    assert drv.stats.invalid == n == len(bad)
    assert all(r.status == 0x90000000 and not r.saturated for r in bad)
    assert all(np.all(np.isnan(r.wrench_sensor)) for r in bad)
    assert all(np.all(np.isfinite(r.wrench_sensor)) for r in readings if r.valid)
    assert drv.stats.last_status == 0x90000000  # latched after healthy samples followed
    assert readings[-1].valid
    assert readings[-1].status == 0


def test_saturation_is_flagged_and_never_clipped(make):
    limits = (20.0, 20.0, 60.0, 1.0, 1.0, 1.0)  # N, N·m (Mini40 SI-20-1)
    emu, drv, readings = run_with_faults(
        make,
        FaultSpec(saturation=0.1, seed=2),
        emulator={"range_si": limits},
        deliver_invalid=True,
    )
    n = emu.injected["saturation"]
    saturated = [r for r in readings if r.saturated]
    assert n > 5
    assert drv.stats.saturated == drv.stats.invalid == n == len(saturated)
    for r in saturated:
        assert not r.valid
        assert r.status == 0x80020000
        expected = np.where(WRENCH < 0, -1.0, 1.0) * limits  # the counts sit at the limit
        np.testing.assert_allclose(r.wrench_sensor, expected, atol=1e-6)


def test_load_beyond_the_range_saturates_without_clipping_quietly(make):
    _, drv = make(Constant([0, 0, 100.0, 0, 0, 0]), emulator={"range_si": (20, 20, 60, 1, 1, 1)})
    drv.start()
    reading = drv.read()
    assert reading.saturated
    assert not reading.valid
    assert np.all(np.isnan(reading.wrench_sensor))  # deliver_invalid=False: unusable


def test_latched_monitor_is_a_warning_and_reset_latch_clears_it(make):
    emu, drv = make()
    drv.start()
    emu.latch_monitor()
    emu.publish()
    warned = drv.read()
    assert warned.status == 0x80010000
    assert warned.valid
    drv.reset_latch()
    assert [c.command for c in emu.commands[-2:]] == [RDTCommand.RESET_LATCH, RDTCommand.REALTIME]
    emu.publish()
    assert drv.read().status == 0
    assert drv.stats.last_status == 0x80010000
    assert drv.stats.invalid == 0


def test_bias_tares_the_current_load_and_restarts_the_stream(make):
    source = Constant()
    emu, drv = make(source)
    drv.start()
    np.testing.assert_allclose(drv.read().wrench_sensor, WRENCH, atol=1e-6)
    for _ in range(5):
        emu.publish()
    drv.bias()
    assert [c.command for c in emu.commands[-2:]] == [RDTCommand.BIAS, RDTCommand.REALTIME]
    np.testing.assert_array_equal(emu.bias_counts, np.rint(WRENCH * 1e6))
    assert emu.streaming
    emu.publish()
    reading = drv.read()
    assert reading.sequence == 2  # the restarted stream counts from 1 again
    np.testing.assert_array_equal(reading.wrench_sensor, np.zeros(6))
    source.value = WRENCH + np.array([0.5, 0, 0, 0, 0, 0.01])
    emu.publish()
    np.testing.assert_allclose(drv.read().wrench_sensor, [0.5, 0, 0, 0, 0, 0.01], atol=1e-6)
    assert drv.stats.restarts == 2
    assert (drv.stats.lost, drv.stats.duplicates, drv.stats.reordered) == (0, 0, 0)


def test_bias_before_start_is_an_error():
    with pytest.raises(DriverError, match="start"):
        NetFTUDP(host="192.0.2.1").bias()


def test_configure_reads_the_calibration_and_only_activate_streams(make):
    emu, drv = make()
    drv.configure()
    assert drv.state is LifecycleState.INACTIVE
    assert drv.calibration is not None  # read over TCP
    emu.publish()
    assert not emu.streaming  # nothing was asked for yet
    assert drv.read() is None
    with pytest.raises(DriverError, match=r"NetFTUDP is inactive: call activate\(\)"):
        drv.bias()  # a bias restarts the stream: only while active
    drv.activate()
    assert drv.state is LifecycleState.ACTIVE
    emu.publish()
    assert drv.read() is not None
    drv.deactivate()
    emu.publish()
    assert not emu.streaming
    assert drv.read() is None
    drv.activate()  # no new calibration read: still configured
    emu.publish()
    assert drv.read() is not None


def test_a_bias_whose_stream_does_not_come_back_latches_a_fault(make):
    emu, drv = make(start_retries=1, start_retry_interval_s=0.02)
    drv.start()
    emu.close()  # the box goes away
    with pytest.raises(DriverError, match="no RDT data"):
        drv.bias()
    assert drv.state is LifecycleState.ACTIVE
    assert drv.faulted
    assert drv.fault_reason.startswith("the stream did not restart after BIAS")


def test_timeout_is_counted_once_per_silence_episode(make):
    emu_clock, drv_clock = FakeClock(), FakeClock()
    spec = FaultSpec(silence_after_s=1.0, silence_for_s=1.0)
    emu, drv = make(
        faults=spec, emulator={"clock": emu_clock}, clock=drv_clock, receive_timeout_s=0.1
    )
    drv.start()
    assert drv.read() is not None
    emu_clock.t = 1.5  # cable pulled
    for step in range(10):
        drv_clock.t += 0.03
        emu.publish()
        assert drv.read() is None
        assert drv.stats.timeouts == (1 if drv_clock.t > 0.1 else 0), step
    assert drv.silent
    emu_clock.t = 2.5  # back
    emu.publish()
    reading = drv.read()
    assert reading is not None
    assert reading.sequence == 12
    assert not drv.silent
    assert drv.stats.lost == emu.injected["silence"] == 10
    drv_clock.t += 0.5  # a second silence episode (the device stopped sending)
    assert drv.read() is None
    assert drv.stats.timeouts == 2


def test_free_running_device_then_timeout_when_it_stops(make):
    emu, drv = make(receive_timeout_s=0.05)
    emu.run_in_background(rate_hz=500.0)
    drv.start()
    deadline = time.monotonic() + 2.0
    got = []
    while len(got) < 5 and time.monotonic() < deadline:
        reading = drv.read()
        if reading is not None:
            got.append(reading.sequence)
        time.sleep(0.002)
    assert len(got) == 5
    assert got == sorted(got)
    emu.stop_background()
    drv.read()  # take what is left
    # A loaded test machine may already have paused the publisher for > 50 ms: count from here.
    before = drv.stats.timeouts
    deadline = time.monotonic() + 2.0
    while drv.stats.timeouts == before and time.monotonic() < deadline:
        assert drv.read() is None
        time.sleep(0.005)
    assert drv.stats.timeouts == before + 1
    assert drv.silent
    quiet_until = time.monotonic() + 0.12  # more than twice the receive timeout
    while time.monotonic() < quiet_until:
        assert drv.read() is None
        time.sleep(0.01)
    assert drv.stats.timeouts == before + 1  # one episode, however many reads
    assert drv.stats.lost == 0


def test_stop_and_close(make):
    emu, drv = make()
    drv.start()
    drv.stop()
    emu.publish()  # handles the stop before sampling
    assert not emu.streaming
    assert emu.commands[-1].command == RDTCommand.STOP
    assert drv.read() is None
    drv.start()
    drv.close()
    emu.publish()
    assert not emu.streaming
    drv.close()  # twice is fine
    assert drv.read() is None


def test_ft_sequence_wrap_is_not_a_reboot_but_going_back_is(make):
    emu, drv = make(emulator={"initial_ft_sequence": SEQUENCE_MODULUS - 30, "ft_sequence_step": 7})
    drv.start()
    for _ in range(10):
        emu.publish()
        drv.read()
    assert emu.ft_sequence < 100  # crossed 2^32
    assert (drv.stats.ft_sequence_backwards, drv.stats.ft_sequence_stalls) == (0, 0)
    emu.set_ft_sequence(0)  # the box rebooted
    emu.publish()
    drv.read()
    assert drv.stats.ft_sequence_backwards == 1


def test_ft_sequence_stall_is_detected(make):
    emu, drv = make(emulator={"ft_sequence_step": 0})
    drv.start()
    for _ in range(3):
        emu.publish()
    assert drv.read() is not None
    assert drv.stats.ft_sequence_stalls == 3


def test_datagrams_from_another_host_never_reach_the_driver(make):
    """The socket is connected to the sensor: the kernel drops another host's datagrams."""
    emu, drv = make()
    drv.start()
    drv.read()
    assert drv._sock.getpeername() == ("127.0.0.1", emu.rdt_port)
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        intruder.bind(("127.0.0.2", 0))
    except OSError:
        intruder.close()
        pytest.skip("127.0.0.2 is not a loopback address here")
    with intruder:
        target = ("127.0.0.1", drv._sock.getsockname()[1])
        intruder.sendto(encode_rdt_record(RDTRecord(2, 2, 0, (9,) * 6)), target)
        emu.publish()
        reading = drv.read()
    assert drv.stats.foreign == 0  # never reached the socket
    assert reading.sequence == 2
    np.testing.assert_allclose(reading.wrench_sensor, WRENCH, atol=1e-6)


def test_readings_follow_the_spring_plant_to_one_count(make):
    plant = _plant()
    sim_sensor = SimWrenchSensor(plant)
    sim_sensor.start()
    emu, drv = make(
        sim_sensor.read, emulator={"counts_per_force": 1_000_000, "counts_per_torque": 1_000}
    )
    drv.start()
    one = drv.calibration.si_per_count
    assert drv.read().sequence == 1
    q0 = plant.q_cmd.copy()
    for tick in range(1, 301):
        plant.command(q0 + 1e-4 * math.sin(tick / 30.0))  # keep the wrench changing
        plant.tick()
        emu.publish()
        reading = drv.read()
        assert reading is not None
        assert reading.valid
        assert reading.sequence == tick + 1
        expected = plant.wrench_sample().wrench_sensor
        assert np.all(np.abs(reading.wrench_sensor - expected) <= one), tick
    assert drv.stats.received == 301
    assert (drv.stats.lost, drv.stats.malformed, drv.stats.timeouts) == (0, 0, 0)


# --- Ethernet Axia status table (issue 14, item 8) ----------------------------------------------


def test_axia_bit_30_is_ft_out_of_range_and_saturated():
    """On an Ethernet Axia bit 30 is "F/T out of range" (its manual; 0xC0000000 its example):
    saturated, so the supervisor's immediate saturation stop fires; on a Net F/T it stays a
    CPU/RAM error (serious, not saturation)."""
    word = 0xC0000000
    assert is_saturated(word, "axia")
    assert is_saturated(0x88000000, "axia")  # bit 27: gage out of range
    assert not is_saturated(0x80020000, "axia")  # bit 17 means nothing on an Axia
    assert "F/T out of range" in status_reason(word, "axia")
    assert decode_status(word, "axia") == ("error", "ft_out_of_range")
    assert not is_saturated(word)  # Net F/T table: CPU/RAM error
    assert "CPU/RAM error" in status_reason(word)
    with pytest.raises(ValueError, match="device must be one of"):
        is_saturated(word, "gamma")


def test_an_axia_reading_with_bit_30_comes_out_saturated(make):
    limits = (20.0, 20.0, 60.0, 1.0, 1.0, 1.0)
    _, drv = make(
        Constant([0, 0, 100.0, 0, 0, 0]),  # beyond Fz's range: the Axia sets bit 30
        emulator={"range_si": limits, "device": "axia"},
        device="axia",
    )
    drv.start()
    reading = drv.read()
    assert reading.status == 0xC0000000
    assert reading.saturated
    assert not reading.valid
    assert drv.stats.saturated == 1
    assert "F/T out of range" in drv.describe(reading.status)
    assert NetFTUDP.describe(reading.status) == status_reason(reading.status)  # class: Net F/T


def test_the_supervisor_stops_at_once_on_an_axia_out_of_range_sample():
    from align_ctrl.signals import JointState
    from align_ctrl.supervisor import Supervisor

    drv = NetFTUDP(host="192.0.2.1", device="axia")
    supervisor = Supervisor(supervisor_settings(AlignConfig()), describe_status=drv.describe)
    reading = WrenchReading(
        t=0.2,
        sequence=1,
        wrench_sensor=np.zeros(6),
        status=0xC0000000,
        valid=False,
        saturated=is_saturated(0xC0000000, drv.device),
    )
    state = JointState(t=0.2, q=np.zeros(7), dq=np.zeros(7), tau=np.zeros(7))
    reason = supervisor.check_inputs(state, reading)  # the first such sample
    assert reason is not None
    assert "saturated" in reason
    assert "F/T out of range" in reason


# --- option bounds (issue 14, items 4, 5) -------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "named"),
    [
        ({"calibration_timeout_s": 31.0}, "at most 30 s"),
        ({"receive_timeout_s": 1e9}, "receive_timeout_s"),
        ({"start_retry_interval_s": 1e6}, "start_retry_interval_s"),
        ({"start_retries": 101}, "0..100"),
        ({"start_retries": 100, "start_retry_interval_s": 1.0}, "at most 60 s"),
        ({"bind_address": "0.0.0.0"}, "every interface"),
        ({"bind_address": "eth0"}, "not an IPv4 address"),
        ({"host": "bad host"}, "neither an IPv4 address nor a host name"),
        ({"host": "10.0.0.256"}, "not a valid IPv4 address"),
        ({"max_rate_hz": 0}, "max_rate_hz"),
        ({"max_rate_hz": True}, "max_rate_hz"),
        ({"sequence_slack": 0}, "sequence_slack"),
        ({"sequence_window": 10**9}, "sequence_window"),
        ({"sequence_window": 2048, "max_sequence_jump": 1000}, "max_sequence_jump"),
        ({"max_sequence_jump": 1 << 31}, "max_sequence_jump"),
        ({"resync_records": 1}, "resync_records"),
        ({"device": "gamma"}, "device"),
    ],
    ids=lambda v: "-".join(f"{k}={v[k]}" for k in v) if isinstance(v, dict) else None,
)
def test_start_up_waits_and_plausibility_limits_have_bounds(options, named):
    with pytest.raises(ValueError, match=named):
        NetFTUDP(**({"host": "192.0.2.1"} | options))


def test_the_calibration_error_names_the_port_configured():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]  # closed once the block ends
    drv = NetFTUDP(host="127.0.0.1", tcp_port=port, calibration_timeout_s=0.1)
    with pytest.raises(DriverError, match=rf"TCP port {port} \(tcp_port\)") as error:
        drv.start()
    assert "49151" not in str(error.value)


def test_ctrl_c_during_the_start_wait_is_a_start_interrupted(make):
    """Ctrl-C (a KeyboardInterrupt) in the wait for the first data: StartInterrupted, which is
    both a DriverError (one line on the command line) and a KeyboardInterrupt."""
    import threading

    from hw.netft_protocol import StartInterrupted

    emu, drv = make(
        emulator={"lose_first_commands": 1000}, start_retries=100, start_retry_interval_s=0.5
    )
    timer = threading.Timer(0.3, _interrupt_main)
    timer.start()
    started = time.monotonic()
    try:
        with pytest.raises(StartInterrupted, match=r"interrupted \(Ctrl-C\)") as error:
            drv.start()
    finally:
        timer.cancel()
    assert time.monotonic() - started < 5.0  # not the 50 s the retries would take
    assert isinstance(error.value, DriverError)
    assert isinstance(error.value, KeyboardInterrupt)
    assert f"rdt_port {emu.rdt_port}" in str(error.value)
    assert drv.state is LifecycleState.UNCONFIGURED  # start() cleaned up what it opened


def _interrupt_main() -> None:
    import _thread

    _thread.interrupt_main()
