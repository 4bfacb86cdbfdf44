"""The closed-loop turn end to end through the device emulators and the real drivers.

The plant's F/T samples are sent as RDT datagrams over loopback UDP (counts per unit read over
TCP READCALINFO) or as CAN frames on a python-can virtual bus, decoded by hw.netft_udp /
hw.netft_can, and fed to the same loop.

What "the same as in process" is, measured:

* Per sample, the driver hands the loop the plant's sample rounded to the wire's counts. RDT
  carries 1e-6 N and N·m per count (1e6 counts per unit), far finer than the plant's counts
  ([world.sensor] force/torque_resolution): the plant's value to within the last bit (counts
  × 1e-6 is not always bit for bit the plant's counts × its resolution: ≤ 2.2e-16 relative,
  on a third of the values). CAN short values carry 2 mN and 1/8000 N·m steps: where the
  plant's count is a whole number of them (1/50 N and 1/2000 N·m, or 1/8000 N·m) the decoded
  value is the plant's bit for bit; where it is not (1/200 N: 2.5 steps) it is re-quantised,
  up to 1 mN off.
* A run whose samples are the plant's bit for bit is the in-process run bit for bit (CAN with
  the default resolutions). Otherwise the last-bit or sub-count differences flip a count of
  the plant's own quantisation now and then, and from there the two runs are two noise-level
  trajectories of the same loop. So those runs are checked tick for tick for the same ticks,
  readiness and QP outcome, and for a trajectory within a noise-level envelope of the
  in-process one.
"""

import math

import numpy as np
import pytest

from align_ctrl.config import AlignConfig
from sim.closed_loop import run_closed_loop
from sim.world import build_world

TRANSPORTS = {"udp": "netft-udp", "can": "netft-can"}
# Wire resolution per axis (fx fy fz tx ty tz), N and N·m: RDT counts at 1e6 counts per unit;
# CAN short values = counts / scale factor (2000 for forces, 125 for torques, sim/emulated.py).
WIRE_STEP = {"udp": np.full(6, 1e-6), "can": np.array([2e-3] * 3 + [1.0 / 8000.0] * 3)}
_SENSOR = AlignConfig().world.sensor
PLANT_COUNT = np.array([_SENSOR.force_resolution_N] * 3 + [_SENSOR.torque_resolution_Nm] * 3)


def whole_steps(transport: str) -> np.ndarray:
    """Per axis: is the plant's count a whole number of the wire's steps?"""
    ratio = PLANT_COUNT / WIRE_STEP[transport]
    return np.abs(ratio - np.round(ratio)) < 1e-9


def bit_for_bit(transport: str) -> bool:
    """CAN decodes a whole number of its steps exactly; RDT's 1e-6 is inexact in binary."""
    return transport == "can" and bool(whole_steps(transport).all())


def world(direction_deg: float) -> AlignConfig:
    return AlignConfig().overlay({"world.misalignment_direction_deg": direction_deg})


@pytest.mark.parametrize("transport", sorted(TRANSPORTS))
def test_the_driver_hands_the_loop_the_plants_sample_in_wire_counts(transport):
    """300 ticks of the plant at rest, read as the loop reads them (read, then step).
    Measured: UDP within 2.2e-16 relative; CAN bit for bit at 1/50 N and 1/2000 N·m counts
    (at 1/200 N: forces re-quantised to 2 mN on half the samples, torques bit for bit)."""
    plant_world = build_world(world(0.0))
    driver, close = plant_world.sensor(TRANSPORTS[transport])
    sent, decoded = [], []
    try:
        driver.configure()
        driver.activate()
        for _ in range(300):
            sent.append(plant_world.plant.wrench_sample().wrench_sensor.copy())
            reading = driver.read()
            assert reading is not None
            assert reading.valid
            decoded.append(np.asarray(reading.wrench_sensor, dtype=float))
            plant_world.step()
    finally:
        close()
    sent, decoded = np.array(sent), np.array(decoded)
    step = WIRE_STEP[transport]
    assert len({tuple(s) for s in sent}) > 0.9 * len(sent)  # the noise: new samples
    # Exactly the plant's sample rounded to the wire's counts (to the last bit; a value half
    # way between two wire counts may go either way) ...
    counts = sent / step
    tie = np.abs(np.abs(counts - np.floor(counts)) - 0.5) < 1e-6
    rounded = np.rint(counts) * step
    np.testing.assert_allclose(decoded[~tie], rounded[~tie], rtol=1e-15, atol=1e-15)
    # ... hence never more than half a wire step from it ...
    assert np.all(np.abs(decoded - sent) <= step / 2 + 1e-12)
    # ... and the plant's own value where its count is a whole number of wire steps.
    whole = whole_steps(transport)
    if transport == "udp":
        np.testing.assert_allclose(decoded, sent, rtol=1e-15, atol=0)
    else:
        np.testing.assert_array_equal(decoded[:, whole], sent[:, whole])


@pytest.fixture(scope="module")
def in_process():
    return {d: run_closed_loop(world(d)) for d in (0.0, 225.0)}


@pytest.mark.parametrize("direction_deg", [0.0, 225.0])
@pytest.mark.parametrize("transport", sorted(TRANSPORTS))
def test_turn_through_the_emulator_matches_in_process(in_process, transport, direction_deg):
    """Bit for bit where the samples are (CAN, default resolutions: measured identical in every
    array). Else, measured (worst of the UDP runs; CAN at 1/200 N alike): |Δ| - 5 % of the
    in-process value at most 7.4e-5 rad of tilt, 1.9e-3 N·m of torque (max |Δ| 2.0e-3 N·m),
    3.3 mN of lateral force (a sixth of a force count); final tilts within 0.0004°; readiness
    and QP outcome identical at every tick. The limits are 2-3× that."""
    run = run_closed_loop(world(direction_deg), transport=TRANSPORTS[transport])
    reference = in_process[direction_deg]
    assert run.stop_reason is None
    assert run.events == reference.events == []
    assert len(run.t) == len(reference.t)
    np.testing.assert_array_equal(run.t, reference.t)
    np.testing.assert_array_equal(run.estimate_ready, reference.estimate_ready)
    np.testing.assert_array_equal(run.qp_ok, reference.qp_ok)
    if bit_for_bit(transport):
        for name in ("tilt_true_rad", "lateral_force_N", "tau_valve", "q", "n_estimate"):
            np.testing.assert_array_equal(getattr(run, name), getattr(reference, name), name)
    np.testing.assert_allclose(run.tilt_true_rad, reference.tilt_true_rad, rtol=0.05, atol=2e-4)
    np.testing.assert_allclose(run.tau_valve, reference.tau_valve, rtol=0.05, atol=5e-3)
    np.testing.assert_allclose(run.lateral_force_N, reference.lateral_force_N, rtol=0.05, atol=8e-3)
    final = math.degrees(run.tilt_true_rad[-1])
    expected = math.degrees(reference.tilt_true_rad[-1])
    assert abs(final - expected) < 1e-3
    # The one-turn limits of tests/test_closed_loop.py, through the real drivers too.
    assert final < 0.0008
    assert run.lateral_force_N[-1] < 0.002
