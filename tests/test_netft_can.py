"""Net F/T CAN driver (hw.netft_can) against its emulator on python-can's virtual bus.

Byte layouts are checked against hand-written bytes (ATI's little-endian example and the
short/long frame tables); the closed loop runs in lockstep (one ``service()`` per plant tick,
virtual-bus delivery is synchronous in-process), so nothing here waits on real time except
the start-up checks and one short free-running test. Each test uses its own channel name.
"""

from __future__ import annotations

import itertools
import struct
import time

import can
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from align_ctrl import registry
from align_ctrl.config import AlignConfig
from align_ctrl.signals import WrenchReading
from hw.interfaces import (
    DriverError,
    LifecycleState,
    create_wrench_sensor,
)
from hw.netft_can import NetFTCAN
from hw.netft_can_protocol import (
    DEFAULT_BASE_ID,
    SampleNumberUnwrapper,
    decode_long_reply,
    decode_short_reply,
)
from sim.faults import FaultSpec
from sim.netft_can_emulator import NetFTCANEmulator
from sim.plant import SimWrenchSensor
from sim.world import build_world

CPF = CPT = 1_000_000.0
# 16-bit steps of 1 mN and 0.125 mN·m: the plant's Mini40 resolution (5 mN, 0.125 mN·m) fits.
SHORT_SF = (1000.0, 1000.0, 1000.0, 125.0, 125.0, 125.0)
DT = 0.001
_channel_ids = itertools.count()


def _plant():
    """The default world's spring-model plant (stepped once per control period)."""
    return build_world(AlignConfig()).plant


class FakeClock:
    """Tick-counting clock: t = n·dt exactly, so timeouts do not depend on float drift."""

    def __init__(self, dt: float = DT) -> None:
        self.n = 0
        self.dt = dt

    def __call__(self) -> float:
        return self.n * self.dt

    def tick(self) -> None:
        self.n += 1


@pytest.fixture
def channel(request):
    return f"netft-can-{request.node.name}-{next(_channel_ids)}"


@pytest.fixture
def buses(channel):
    """Open virtual buses on this test's channel; all shut down afterwards."""
    opened: list[can.BusABC] = []

    def open_bus() -> can.BusABC:
        bus = can.Bus(interface="virtual", channel=channel)
        opened.append(bus)
        return bus

    yield open_bus
    for bus in opened:
        bus.shutdown()


def constant_source(wrench):
    """A source whose load never changes (every call is a new sample of it)."""
    sample = np.asarray(wrench, dtype=float)
    return lambda: WrenchReading(t=0.0, sequence=0, wrench_sensor=sample.copy())


def make_pair(buses, source, *, mode="short", emulator_kw=None, **driver_kw):
    clock = FakeClock()
    emu_kw = {"short_scale_factors": SHORT_SF, "clock": clock, **(emulator_kw or {})}
    emu = NetFTCANEmulator(buses(), source, **emu_kw)
    options = {
        "counts_per_force": CPF,
        "counts_per_torque": CPT,
        "short_scale_factors": SHORT_SF,
        "mode": mode,
        "reply_timeout_s": 0.0025,  # 2.5 ticks: a lost reply is re-requested on the 3rd tick
        "receive_timeout_s": 0.01,
        "start_timeout_s": 1.5,  # bounded; only a failing test waits this long
        "clock": clock,
        **driver_kw,
    }
    drv = NetFTCAN(bus=buses(), **options)
    return drv, emu, clock


def start_lockstep(drv, emu, faults=None):
    """start() blocks for one answer: the emulator's start-up responder gives it (exempt from
    faults), then lockstep takes over (start() leaves no request outstanding). The first read()
    returns that start-up answer (checked, then dropped here) and sends the first request;
    what the tests below see starts from that request, answered at the next service()."""
    drv.start()
    emu.stop()  # joins the responder if it has not quite finished
    # On a loaded machine start() may have re-sent its check before the thread answered:
    # drop those extra requests and answers so the lockstep run starts from a clean bus.
    for bus in (emu.bus, drv.bus):
        while bus.recv(timeout=0.0) is not None:
            pass
    first = drv.read()
    assert first is not None  # the start-up answer, the device's first sample
    if faults is not None:
        emu.set_faults(faults)


def run(drv, emu, clock, ticks, on_tick=None):
    """Lockstep loop: read (answer of the previous tick), advance time, device answers."""
    readings = []
    for k in range(ticks):
        reading = drv.read()
        if reading is not None:
            readings.append(reading)
        if on_tick is not None:
            on_tick(k)
        clock.tick()
        emu.service()
    return readings


def settle(drv, emu, clock, ticks=10):
    """Faults off, then enough clean ticks for every given-up request to be accounted."""
    emu.set_faults(None)
    return run(drv, emu, clock, ticks)


# -- bytes on the wire ---------------------------------------------------------------------------


def test_ati_little_endian_example():
    frame = bytes([0x0F, 0xCF, 0xDA, 0xFD]) + bytes(4)
    zero = bytes(8)
    raw = decode_long_reply([frame, zero, zero, zero])
    assert raw.counts[0] == -35991793
    assert struct.pack("<i", -35991793) == bytes([0x0F, 0xCF, 0xDA, 0xFD])


def test_short_reply_decoding_order_and_sign():
    f1 = bytes([0xE8, 0x03, 0xFA, 0x00, 0x30, 0xF8, 0x83, 0xFF])  # Fx, Tx, Fy, Ty
    f2 = bytes([0xF4, 0x01, 0x02, 0x00, 0x01, 0x80, 0xFF, 0xFF])  # Fz, Tz, status, sample
    raw = decode_short_reply(f1, f2)
    assert raw.counts == (1000, -2000, 500, 250, -125, 2)  # Fx, Fy, Fz, Tx, Ty, Tz
    assert raw.status == 0x8001
    assert raw.sample == 0xFFFF


def _request(bus, base, opcode):
    bus.send(can.Message(arbitration_id=base, is_extended_id=False, data=[opcode]))


def _drain(bus):
    frames = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        frames.append(msg)
    return frames


def test_emulator_short_frames_bytes_and_ids_from_non_default_base(buses):
    base = 0x123
    wrench = (1.0, -2.0, 0.5, 0.25, -0.125, 0.002)  # N, N·m
    emu = NetFTCANEmulator(
        buses(),
        constant_source(wrench),
        base_id=base,
        short_scale_factors=SHORT_SF,
        startup_responder=False,  # every frame driven by hand
    )
    host = buses()
    emu.status = 0x80010000  # warning-only status: the short reply carries its upper half
    _request(host, base, 0x02)
    assert emu.service() == 1
    f1, f2 = _drain(host)
    assert (f1.arbitration_id, f2.arbitration_id) == (base + 5, base + 6) == (0x128, 0x129)
    for f in (f1, f2):
        assert not f.is_extended_id
        assert f.dlc == 8
    # Fx 1000, Tx 2000, Fy -2000, Ty -1000 | Fz 500, Tz 16, status 0x8001, sample 1 (LSB first).
    assert bytes(f1.data) == bytes([0xE8, 0x03, 0xD0, 0x07, 0x30, 0xF8, 0x18, 0xFC])
    assert bytes(f2.data) == bytes([0xF4, 0x01, 0x10, 0x00, 0x01, 0x80, 0x01, 0x00])


def test_emulator_long_frames_bytes_and_ids(buses):
    base = 0x123
    wrench = (-35.991793, 1.0, -1.0, 0.000001, 2.5, -0.5)
    emu = NetFTCANEmulator(buses(), constant_source(wrench), base_id=base, startup_responder=False)
    host = buses()
    _request(host, base, 0x01)
    emu.service()
    frames = _drain(host)
    assert [f.arbitration_id for f in frames] == [0x124, 0x125, 0x126, 0x127]
    assert all(f.dlc == 8 and not f.is_extended_id for f in frames)
    assert bytes(frames[0].data) == bytes([0x0F, 0xCF, 0xDA, 0xFD, 0x01, 0x00, 0x00, 0x00])
    assert bytes(frames[1].data) == struct.pack("<2i", 1_000_000, 2_500_000)
    assert bytes(frames[2].data) == struct.pack("<2i", -1_000_000, -500_000)
    assert bytes(frames[3].data) == bytes([0, 0, 0, 0, 1, 0, 0, 0])  # status 0, sample 1


def test_driver_frames_and_reply_ids_from_non_default_base(buses):
    base = 0x123
    emu = NetFTCANEmulator(buses(), constant_source([0.0] * 6), base_id=base)
    sniffer = buses()
    drv = NetFTCAN(bus=buses(), base_id=base, counts_per_force=CPF, counts_per_torque=CPT)
    assert drv.reply_ids == (0x128, 0x129)
    emu.start()
    try:
        drv.start()
        drv.bias()
        drv.clear_latch()
    finally:
        emu.stop()
    emu.service()  # whatever the thread had not read yet
    frames = [f for f in _drain(sniffer) if f.arbitration_id == base]
    assert [bytes(f.data) for f in frames] == [b"\x02", b"\x04", b"\x08"]
    assert all(f.dlc == 1 and not f.is_extended_id for f in frames)
    assert emu.counts["bias"] == 1
    assert emu.counts["clear_latch"] == 1
    assert DEFAULT_BASE_ID == 0x000


def test_long_mode_with_configured_opcode_and_reply_offsets(buses):
    base, opcode, offsets = 0x300, 0x11, (9, 10, 11, 12)
    wrench = np.array([1.5, -2.25, 3.0, 0.125, -0.25, 0.5])
    emu = NetFTCANEmulator(
        buses(),
        constant_source(wrench),
        base_id=base,
        long_opcode=opcode,
        long_reply_offsets=offsets,
        clock=FakeClock(),
    )
    drv = NetFTCAN(
        bus=buses(),
        base_id=base,
        mode="long",
        long_opcode=opcode,
        long_reply_offsets=offsets,
        counts_per_force=CPF,
        counts_per_torque=CPT,
        clock=FakeClock(),
    )
    assert drv.reply_ids == (0x309, 0x30A, 0x30B, 0x30C)
    start_lockstep(drv, emu)
    readings = run(drv, emu, FakeClock(), 5)
    assert len(readings) == 4
    for r in readings:
        np.testing.assert_allclose(r.wrench_sensor, wrench, atol=1e-9)
        assert r.valid


# -- sequence accounting ---------------------------------------------------------------------------


def test_unwrapper_wrap_duplicate_and_older():
    u = SampleNumberUnwrapper(16)
    assert u.classify(65534) == ("new", 65534)
    assert u.classify(65535) == ("new", 65535)
    assert u.classify(0) == ("new", 65536)  # the wrap is a step of +1
    assert u.classify(0) == ("duplicate", 65536)
    assert u.classify(65535) == ("older", 65535)  # late, from before the wrap
    assert u.classify(2) == ("new", 65538)
    u.reanchor()
    assert u.classify(7) == ("new", 7)


@given(
    start=st.integers(0, 1 << 20),
    steps=st.lists(st.integers(1, 400), min_size=1, max_size=80),
    swaps=st.lists(st.booleans(), max_size=80),
    dups=st.lists(st.booleans(), max_size=80),
)
def test_unwrapper_survives_wrap_reorder_and_duplicates(start, steps, swaps, dups):
    true = list(itertools.accumulate(steps, initial=start))
    delivered = list(true)
    for i, swap in enumerate(swaps[: len(delivered) - 1]):
        if swap:  # neighbouring samples swapped in transit
            delivered[i], delivered[i + 1] = delivered[i + 1], delivered[i]
    delivered = [
        v for i, v in enumerate(delivered) for _ in range(2 if i < len(dups) and dups[i] else 1)
    ]
    u = SampleNumberUnwrapper(16)
    first = delivered[0]
    newest = None
    for v in delivered:
        kind, sequence = u.classify(v & 0xFFFF)
        assert sequence == v - first + (first & 0xFFFF)  # unwrapped, up to the anchor
        expected = (
            "new" if newest is None or v > newest else ("duplicate" if v == newest else "older")
        )
        assert kind == expected
        newest = v if newest is None else max(newest, v)


def test_sample_number_wrap_through_driver(buses):
    drv, emu, clock = make_pair(
        buses, constant_source([0.1] * 6), emulator_kw={"initial_sample_number": 65530}
    )
    start_lockstep(drv, emu)
    readings = run(drv, emu, clock, 20)
    sequences = [r.sequence for r in readings]
    assert sequences[0] < 65536 < sequences[-1]  # the run crossed the 16-bit wrap
    assert np.all(np.diff(sequences) == 1)
    assert drv.stats.duplicates == drv.stats.reordered == drv.stats.lost == 0


# -- closed loop ----------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["short", "long"])
def test_lockstep_readings_equal_plant_samples_one_tick_later(buses, mode):
    plant = _plant()
    sim_sensor = SimWrenchSensor(plant)
    sim_sensor.start()
    drv, emu, clock = make_pair(buses, sim_sensor.read, mode=mode)
    start_lockstep(drv, emu)
    q0 = plant.q_cmd.copy()
    expected, readings = [], []
    for k in range(300):
        readings.append(drv.read())
        q = q0.copy()
        q[6] += 5e-4 * k  # turn the wrist: the wrench changes every tick
        plant.command(q)
        plant.tick()
        clock.tick()
        emu.service()
        expected.append(plant.wrench_sample().wrench_sensor)
    assert readings[0] is None  # start() leaves nothing outstanding; the pipe fills on tick 0
    half_step = 0.5 * drv.si_per_count + 1e-12
    for k in range(1, 300):
        r = readings[k]
        assert r is not None
        assert r.t == pytest.approx(k * DT)
        assert r.valid
        assert not r.saturated
        assert np.all(np.abs(r.wrench_sensor - expected[k - 1]) <= half_step)
    assert np.ptp([r.wrench_sensor[1] for r in readings[1:]]) > 0.1  # not a constant signal
    assert np.all(np.diff([r.sequence for r in readings[1:]]) == 1)
    stats = drv.stats
    assert stats.received == 300  # 299 streamed + the start-up check
    assert (stats.lost, stats.malformed, stats.duplicates, stats.reordered) == (0, 0, 0, 0)
    assert (stats.invalid, stats.timeouts, drv.bus_errors) == (0, 0, 0)


def test_free_running_threaded_emulator(buses):
    calls = itertools.count()

    def ramp():  # Fx = 1 mN per sample: a mis-assembled set would break Fx ∝ sequence
        n = next(calls)
        return WrenchReading(t=0.0, sequence=n, wrench_sensor=np.array([1e-3 * n, 0, 0, 0, 0, 0]))

    emu = NetFTCANEmulator(buses(), ramp, short_scale_factors=SHORT_SF)
    drv = NetFTCAN(
        bus=buses(),
        counts_per_force=CPF,
        counts_per_torque=CPT,
        short_scale_factors=SHORT_SF,
        reply_timeout_s=0.2,  # generous: a descheduled emulator thread must not look like loss
    )
    emu.start()
    try:
        drv.start()
        readings = []
        deadline = time.monotonic() + 2.0  # reached only on failure
        while len(readings) < 50 and time.monotonic() < deadline:
            r = drv.read()
            if r is not None:
                readings.append(r)
            time.sleep(2e-4)
    finally:
        drv.close()
        emu.stop()
    assert len(readings) >= 50
    offsets = {round(r.wrench_sensor[0] * 1000) - r.sequence for r in readings}
    assert len(offsets) == 1
    assert np.all(np.diff([r.sequence for r in readings]) > 0)
    assert drv.stats.malformed == 0


# -- faults: each is counted and flagged, none raises from read() ---------------------------------


def _plant_pair(buses, **kw):
    plant = _plant()
    sim_sensor = SimWrenchSensor(plant)
    sim_sensor.start()
    drv, emu, clock = make_pair(buses, sim_sensor.read, **kw)

    def tick_plant(_k):
        plant.tick()

    return drv, emu, clock, tick_plant


def test_loss_of_whole_reply_counts_lost(buses):
    drv, emu, clock, tick = _plant_pair(buses, emulator_kw={"loss_mode": "set"})
    start_lockstep(drv, emu, FaultSpec(loss=0.3, seed=1))
    readings = run(drv, emu, clock, 200, tick)
    settle(drv, emu, clock)
    assert emu.injected["loss_set"] > 5
    assert drv.stats.lost == emu.injected["loss_set"]
    assert drv.stats.malformed == 0
    assert all(r.valid for r in readings)


def test_loss_of_one_frame_counts_malformed(buses):
    drv, emu, clock, tick = _plant_pair(buses, emulator_kw={"loss_mode": "frame"})
    start_lockstep(drv, emu, FaultSpec(loss=0.3, seed=2))
    readings = run(drv, emu, clock, 200, tick)
    settle(drv, emu, clock)
    assert emu.injected["loss_frame"] > 5
    assert drv.stats.malformed == emu.injected["loss_frame"]
    assert drv.stats.lost == 0
    assert len(readings) > 50


def test_reordered_sets_are_dropped_and_counted(buses):
    drv, emu, clock, tick = _plant_pair(buses)
    start_lockstep(drv, emu, FaultSpec(reorder=0.2, seed=3))
    readings = run(drv, emu, clock, 200, tick)
    settle(drv, emu, clock)
    n = emu.injected["reorder"]
    assert n > 5
    assert drv.stats.reordered == n  # the held-back set arrives after a newer one
    assert drv.stats.lost == n  # ...too late for its own request
    assert drv.stats.malformed == 0  # its frames came in reverse order: still assembled
    assert np.all(np.diff([r.sequence for r in readings]) > 0)


def test_duplicates_are_dropped_and_counted(buses):
    drv, emu, clock, tick = _plant_pair(buses)
    start_lockstep(drv, emu, FaultSpec(duplicate=0.3, seed=4))
    readings = run(drv, emu, clock, 200, tick)
    assert emu.injected["duplicate"] > 5
    assert drv.stats.duplicates == emu.injected["duplicate"]
    assert len(readings) == 199  # every tick still delivers its sample once
    assert np.all(np.diff([r.sequence for r in readings]) == 1)


def test_faults_given_at_construction_spare_the_start_up_check(buses):
    # As sim.emulated wires it: faults from the start, no thread handling by the caller.
    plant = _plant()
    sim_sensor = SimWrenchSensor(plant)
    sim_sensor.start()
    drv, emu, clock = make_pair(
        buses,
        sim_sensor.read,
        emulator_kw={"faults": FaultSpec(loss=1.0), "loss_mode": "set", "clock": None},
    )
    drv.start()  # answered by the start-up responder although every answer is to be lost
    assert drv.streaming
    assert emu.injected["loss_set"] == 0
    readings = run(drv, emu, clock, 10, lambda k: plant.tick())
    assert len(readings) == 1  # only the start-up answer, returned by the first read
    assert readings[0].sequence == 1
    assert emu.injected["loss_set"] == drv.stats.requests - 1 > 0  # all but the check


def test_stale_samples_are_dropped_as_reordered(buses):
    drv, emu, clock, tick = _plant_pair(buses)
    start_lockstep(drv, emu, FaultSpec(stale=0.2, stale_age=20, seed=5))
    readings = run(drv, emu, clock, 200, tick)
    assert emu.injected["stale"] > 5
    assert drv.stats.reordered == emu.injected["stale"]
    assert len(readings) == 199 - emu.injected["stale"]
    assert np.all(np.diff([r.sequence for r in readings]) > 0)


@pytest.mark.parametrize(("upper", "word"), [(True, 0x90000000), (False, 0x00004000)])
def test_status_error_flags_invalid(buses, upper, word):
    drv, emu, clock, tick = _plant_pair(
        buses, status_is_upper_half=upper, emulator_kw={"status_is_upper_half": upper}
    )
    start_lockstep(drv, emu, FaultSpec(status_error=0.2, status_error_word=word, seed=6))
    readings = run(drv, emu, clock, 200, tick)
    bad = [r for r in readings if not r.valid]
    assert emu.injected["status_error"] > 5
    assert len(bad) == drv.stats.invalid == emu.injected["status_error"]
    assert all(r.status == word and not r.saturated for r in bad)
    assert all(np.isnan(r.wrench_sensor).all() for r in bad)  # unusable by accident
    assert all(np.isfinite(r.wrench_sensor).all() for r in readings if r.valid)
    assert all(r.status == 0 for r in readings if r.valid)
    assert drv.stats.last_status == word


def test_saturation_flags_saturated_and_invalid(buses):
    drv, emu, clock, tick = _plant_pair(buses, deliver_invalid=True)
    start_lockstep(drv, emu, FaultSpec(saturation=0.2, seed=7))
    readings = run(drv, emu, clock, 200, tick)
    sat = [r for r in readings if r.saturated]
    assert emu.injected["saturation"] > 5
    assert len(sat) == drv.stats.invalid == emu.injected["saturation"]
    assert all(not r.valid and r.status == 0x80020000 for r in sat)
    assert drv.stats.saturated == len(sat)
    limit = np.array([32767.0, 32768.0])  # counts at the i16 limit, either sign
    for r in sat:
        counts = np.abs(r.wrench_sensor / drv.si_per_count)
        assert np.all(np.isclose(counts[:, None], limit).any(axis=1))


def test_value_out_of_16_bit_range_is_clamped_and_flagged(buses):
    drv, emu, clock = make_pair(
        buses, constant_source([40.0, 0, 0, 0, 0, 0]), deliver_invalid=True
    )  # 40 N > the 32.767 N of 16 bits at 1 mN
    start_lockstep(drv, emu)
    readings = run(drv, emu, clock, 3)
    assert readings
    assert all(r.saturated and not r.valid for r in readings)
    assert readings[-1].wrench_sensor[0] == pytest.approx(32.767)


def test_garbage_frames_count_malformed(buses):
    drv, emu, clock, tick = _plant_pair(buses)
    start_lockstep(drv, emu, FaultSpec(garbage=0.2, seed=8))
    readings = run(drv, emu, clock, 200, tick)
    settle(drv, emu, clock)
    assert emu.injected["garbage"] > 5
    assert drv.stats.malformed == emu.injected["garbage_frames"]
    assert drv.stats.lost == 0
    assert all(r.valid for r in readings)


def test_error_frames_count_bus_errors(buses):
    drv, emu, clock, tick = _plant_pair(buses)
    start_lockstep(drv, emu, FaultSpec(bus_error=0.2, seed=9))
    run(drv, emu, clock, 200, tick)
    settle(drv, emu, clock)
    assert emu.injected["bus_error"] > 5
    assert drv.bus_errors == emu.injected["bus_error"]
    assert drv.stats.lost == emu.injected["bus_error"]  # the error frame replaced the answer


def test_all_faults_at_once_never_raise_and_stay_monotonic(buses):
    drv, emu, clock, tick = _plant_pair(buses)
    spec = FaultSpec(
        loss=0.1,
        reorder=0.1,
        duplicate=0.1,
        stale=0.1,
        stale_age=5,
        status_error=0.1,
        saturation=0.1,
        garbage=0.1,
        bus_error=0.1,
        seed=10,
    )
    start_lockstep(drv, emu, spec)
    readings = run(drv, emu, clock, 400, tick)
    s = drv.stats
    assert len(readings) > 100
    assert np.all(np.diff([r.sequence for r in readings]) > 0)
    assert min(s.lost, s.malformed, s.duplicates, s.reordered, s.invalid, drv.bus_errors) > 0
    assert all(not r.valid for r in readings if r.saturated or r.status not in (0, 0x80010000))


def test_silence_counts_timeouts_and_recovers(buses):
    drv, emu, clock, tick = _plant_pair(buses)
    start_lockstep(drv, emu, FaultSpec(silence_after_s=0.05, silence_for_s=0.05))
    silent = []
    run(drv, emu, clock, 150, lambda k: (tick(k), silent.append(drv.silent)))
    assert emu.injected["silenced"] > 10
    # Silent from 50 to 100 ms; a timeout once the newest sample (49 ms) is > 10 ms old.
    assert not any(silent[:59])
    assert all(silent[61:100])
    assert not any(silent[102:])  # answering again
    assert drv.stats.timeouts == 1  # one episode
    assert drv.stats.lost > 10  # unanswered requests while silent
    after = run(drv, emu, clock, 5, tick)
    assert len(after) == 5
    assert all(r.valid for r in after)


def test_reads_time_out_when_device_stops_answering(buses):
    drv, emu, clock = make_pair(buses, constant_source([0.0] * 6))
    start_lockstep(drv, emu)
    assert len(run(drv, emu, clock, 5)) == 4
    late = []
    for _ in range(30):  # the device is no longer serviced: only its last answer comes back
        late.append(drv.read())
        clock.tick()
    assert late[0] is not None
    assert late[1:] == [None] * 29
    assert drv.silent
    assert drv.stats.timeouts == 1  # one silence episode, however many reads it lasts
    assert drv.stats.lost > 5


# -- bias, latch, start/stop -----------------------------------------------------------------------


def test_bias_tares_the_current_load(buses):
    load = [2.0, -1.0, 5.0, 0.1, -0.2, 0.05]
    drv, emu, clock = make_pair(buses, constant_source(load))
    start_lockstep(drv, emu)
    before = run(drv, emu, clock, 3)
    np.testing.assert_allclose(before[-1].wrench_sensor, load, atol=1e-3)
    drv.bias()
    after = run(drv, emu, clock, 3)
    assert emu.counts["bias"] == 1
    # The request in flight when bias() was sent was answered before the tare.
    np.testing.assert_allclose(after[0].wrench_sensor, load, atol=1e-3)
    np.testing.assert_allclose(after[-1].wrench_sensor, np.zeros(6), atol=1e-12)


def test_latched_monitor_is_a_warning_and_clear_latch_clears_it(buses):
    drv, emu, clock = make_pair(buses, constant_source([0.0] * 6))
    start_lockstep(drv, emu)
    emu.status = 0x80010000
    latched = run(drv, emu, clock, 3)
    assert all(r.valid and r.status == 0x80010000 for r in latched[1:])
    drv.clear_latch()
    cleared = run(drv, emu, clock, 3)
    assert emu.status == 0
    assert cleared[-1].status == 0
    assert drv.stats.last_status == 0x80010000  # latched for diagnostics
    assert drv.stats.invalid == 0


def test_start_raises_driver_error_when_nothing_answers(buses):
    sniffer = buses()
    drv = NetFTCAN(
        bus=buses(),
        counts_per_force=CPF,
        counts_per_torque=CPT,
        start_timeout_s=0.06,
        start_attempts=3,
    )
    t0 = time.monotonic()
    with pytest.raises(DriverError, match="did not answer"):
        drv.start()
    assert time.monotonic() - t0 < 0.5
    requests = [f for f in _drain(sniffer) if f.arbitration_id == DEFAULT_BASE_ID]
    assert len(requests) == 3
    assert not drv.streaming
    assert drv.read() is None


def test_start_raises_when_the_device_is_silent(buses, channel):
    emu = NetFTCANEmulator(
        buses(), constant_source([0.0] * 6), faults=FaultSpec(silence_after_s=0.0)
    )
    drv = create_wrench_sensor(
        "netft-can",
        interface="virtual",
        channel=channel,
        counts_per_force=CPF,
        counts_per_torque=CPT,
        start_timeout_s=0.05,
    )
    emu.start()
    try:
        with pytest.raises(DriverError):
            drv.start()
    finally:
        emu.stop()
    assert drv.bus is None  # the bus it opened was released again
    assert emu.injected["silenced"] >= 1


def test_a_failed_activation_keeps_the_bus_open_until_cleanup(buses, channel):
    # configure() opens the bus, activate() checks the link: refused, the driver stays
    # inactive with its bus (try again, or release it); start() is what releases it itself.
    emu = NetFTCANEmulator(
        buses(), constant_source([0.0] * 6), faults=FaultSpec(silence_after_s=0.0)
    )
    drv = NetFTCAN(
        interface="virtual",
        channel=channel,
        counts_per_force=CPF,
        counts_per_torque=CPT,
        start_timeout_s=0.05,
    )
    drv.configure()
    assert drv.state is LifecycleState.INACTIVE
    assert drv.bus is not None
    emu.start()
    try:
        with pytest.raises(DriverError, match="did not answer"):
            drv.activate()
    finally:
        emu.stop()
    assert drv.state is LifecycleState.INACTIVE
    assert drv.bus is not None
    assert not drv.faulted
    drv.cleanup()
    assert drv.state is LifecycleState.UNCONFIGURED
    assert drv.bus is None
    drv.close()
    assert drv.state is LifecycleState.FINALIZED
    with pytest.raises(DriverError, match="finalized"):
        drv.start()


def test_owned_bus_is_shut_down_by_close_and_given_bus_is_not(buses, channel):
    assert "netft-can" in registry.names("sensor")
    emu = NetFTCANEmulator(buses(), constant_source([1.0] * 6), short_scale_factors=SHORT_SF)
    kw = {"counts_per_force": CPF, "counts_per_torque": CPT, "short_scale_factors": SHORT_SF}
    owned = create_wrench_sensor("netft-can", interface="virtual", channel=channel, **kw)
    given_bus = buses()
    shared = NetFTCAN(bus=given_bus, **kw)
    emu.start()
    try:
        for drv in (owned, shared):
            with drv:
                drv.start()
                deadline = time.monotonic() + 0.3
                reading = None
                while reading is None and time.monotonic() < deadline:
                    reading = drv.read()
                    time.sleep(1e-3)
                assert reading is not None
                np.testing.assert_allclose(reading.wrench_sensor, [1.0] * 6)
    finally:
        emu.stop()
    assert owned.bus is None
    assert shared.bus is given_bus
    given_bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=[0]))  # still open


def test_other_traffic_on_the_bus_is_ignored(buses):
    drv, emu, clock = make_pair(buses, constant_source([0.5] * 6))
    other = buses()
    start_lockstep(drv, emu)
    readings = []
    for _ in range(5):
        r = drv.read()
        readings += [r] if r is not None else []
        # Another node: a standard frame on a foreign ID and an extended frame on a reply ID.
        other.send(can.Message(arbitration_id=0x7F0, is_extended_id=False, data=bytes(8)))
        other.send(can.Message(arbitration_id=drv.reply_ids[0], is_extended_id=True, data=[1]))
        clock.tick()
        emu.service()
    assert len(readings) == 4
    assert all(np.allclose(r.wrench_sensor, 0.5) for r in readings)
    assert drv.stats.foreign == 2 * 4  # the last tick's two are still queued
    assert drv.stats.malformed == drv.bus_errors == 0


def test_read_never_raises_when_the_bus_dies(buses):
    drv, emu, clock = make_pair(buses, constant_source([0.0] * 6))
    start_lockstep(drv, emu)
    run(drv, emu, clock, 3)
    drv.bus.shutdown()
    for _ in range(5):
        assert drv.read() is None
        clock.tick()
    assert drv.bus_errors >= 5


def test_stop_and_before_start(buses):
    drv, emu, clock = make_pair(buses, constant_source([0.0] * 6))
    assert drv.read() is None
    start_lockstep(drv, emu)
    checks = emu.counts["requests"]  # 1, or more if start() had to retry
    assert len(run(drv, emu, clock, 3)) == 2
    drv.stop()
    assert run(drv, emu, clock, 3) == []
    assert emu.counts["requests"] == checks + 3  # one request per streaming tick, then none


def test_bias_before_start_raises(buses):
    drv = NetFTCAN(interface="virtual", channel="unused", counts_per_force=1, counts_per_torque=1)
    with pytest.raises(DriverError, match="start"):
        drv.bias()


# -- option validation -----------------------------------------------------------------------------

GOOD = {"counts_per_force": CPF, "counts_per_torque": CPT}


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({}, "interface is required"),
        ({"interface": "nosuchcan", "channel": "x"}, "interface"),
        ({"interface": "virtual"}, "channel is required"),
        ({"interface": "virtual", "channel": "x", "bitrate": 0}, "bitrate"),
        ({"interface": "virtual", "channel": "x", "bitrate": 2_000_000}, "bitrate"),
        ({"bus": "can0"}, "bus must be"),
        ({"interface": "virtual", "channel": "x", "base_id": -1}, "base_id"),
        ({"interface": "virtual", "channel": "x", "base_id": 0x7FA}, "base_id"),
        ({"interface": "virtual", "channel": "x", "mode": "medium"}, "mode"),
        ({"interface": "virtual", "channel": "x", "long_opcode": 0x02}, "long_opcode"),
        ({"interface": "virtual", "channel": "x", "bias_opcode": 256}, "bias_opcode"),
        ({"interface": "virtual", "channel": "x", "long_reply_offsets": (1, 1, 2, 3)}, "offsets"),
        ({"interface": "virtual", "channel": "x", "counts_per_force": None}, "counts_per_force"),
        ({"interface": "virtual", "channel": "x", "counts_per_torque": 0}, "counts_per_torque"),
        ({"interface": "virtual", "channel": "x", "short_scale_factors": (1,) * 5}, "scale"),
        (
            {"interface": "virtual", "channel": "x", "short_scale_factors": (1,) * 5 + (-1,)},
            r"short_scale_factors\[5\]",
        ),
        ({"interface": "virtual", "channel": "x", "status_is_upper_half": 1}, "upper_half"),
        ({"interface": "virtual", "channel": "x", "reply_timeout_s": 0}, "reply_timeout_s"),
        (
            {"interface": "virtual", "channel": "x", "receive_timeout_s": float("nan")},
            "receive_timeout_s",
        ),
        ({"interface": "virtual", "channel": "x", "start_attempts": 0}, "start_attempts"),
        ({"interface": "virtual", "channel": "x", "clock": 0.0}, "clock"),
    ],
)
def test_invalid_options_name_the_option(options, match):
    with pytest.raises(ValueError, match=match):
        NetFTCAN(**{**GOOD, **options})


def test_bus_and_interface_are_exclusive(buses):
    with pytest.raises(ValueError, match="bus was given"):
        NetFTCAN(bus=buses(), interface="virtual", **GOOD)


def test_cpf_error_says_where_to_find_it():
    with pytest.raises(ValueError, match="READCALINFO"):
        NetFTCAN(interface="virtual", channel="x", counts_per_torque=CPT)


# -- issue 14: bounds, required options at load time, Ctrl-C, the emulator's own constants --------


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"reply_timeout_s": 1.5}, "at most 1 s"),
        ({"receive_timeout_s": 31.0}, "at most 30 s"),
        ({"start_timeout_s": 1e9}, "at most 30 s"),
        ({"start_attempts": 101}, r"1\.\.100"),
        ({"start_attempts": True}, "start_attempts"),
    ],
    ids=["reply-timeout-1.5s", "receive-timeout-31s", "start-timeout-1e9", "attempts-101", "bool"],
)
def test_start_up_waits_have_upper_bounds(options, match):
    with pytest.raises(ValueError, match=match):
        NetFTCAN(**{**GOOD, "interface": "virtual", "channel": "x", **options})


def test_the_options_model_requires_the_connection_and_counts_unless_a_bus_is_given():
    """What the configuration checks at load time: without a bus, interface, channel and the
    counts per unit are required ("missing", so the file names each key); with a bus (the
    emulator's, or a script's) only the counts."""
    from pydantic import ValidationError

    from hw.netft_can import NetFTCANOptions

    with pytest.raises(ValidationError) as error:
        NetFTCANOptions.model_validate({})
    missing = {e["loc"][0] for e in error.value.errors() if e["type"] == "missing"}
    assert missing == {"interface", "channel", "counts_per_force", "counts_per_torque"}
    with pytest.raises(ValidationError) as error:
        NetFTCANOptions.model_validate({}, context={"bus": True})
    missing = {e["loc"][0] for e in error.value.errors() if e["type"] == "missing"}
    assert missing == {"counts_per_force", "counts_per_torque"}
    assert NetFTCANOptions.model_validate(GOOD, context={"bus": True}).interface is None


def test_ctrl_c_during_the_link_check_is_a_start_interrupted(buses):
    import _thread
    import threading

    from hw.netft_protocol import StartInterrupted

    drv = NetFTCAN(bus=buses(), **GOOD, start_timeout_s=6.0, start_attempts=3)
    timer = threading.Timer(0.3, _thread.interrupt_main)
    timer.start()
    started = time.monotonic()
    try:
        with pytest.raises(StartInterrupted, match=r"interrupted \(Ctrl-C\)") as error:
            drv.start()
    finally:
        timer.cancel()
    assert time.monotonic() - started < 5.0  # a per-attempt wait at most, not the 6 s
    assert isinstance(error.value, DriverError)
    assert not drv.streaming


def test_the_emulator_takes_its_opcodes_and_reply_ids_from_the_manual_not_the_driver():
    """Two readings of the manual: the emulator defines its own constants (importing the
    driver's would make a wrong guess agree with itself); the emulated tests then show that
    both readings agree on the wire."""
    import ast
    import inspect

    import hw.netft_can_protocol as driver
    import sim.netft_can_emulator as emulator

    tree = ast.parse(inspect.getsource(emulator))
    imported = {
        node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module
    }
    imported |= {
        alias.name
        for node in ast.walk(tree)
        if isinstance(node, ast.Import)
        for alias in node.names
    }
    assert not {m for m in imported if m == "hw" or m.startswith("hw.")}, imported
    for name in (
        "OPCODE_REQUEST_SHORT",
        "OPCODE_BIAS",
        "OPCODE_REQUEST_LONG",
        "OPCODE_CLEAR_LATCH",
        "SHORT_REPLY_OFFSETS",
        "LONG_REPLY_OFFSETS",
    ):
        assert getattr(emulator, name) == getattr(driver, name), name
    assert (emulator.OPCODE_REQUEST_SHORT, emulator.OPCODE_BIAS) == (0x02, 0x04)  # [V]
    assert emulator.SHORT_REPLY_OFFSETS == (5, 6)  # [V]
