"""The closed-loop turn end to end through the device emulators and the real drivers.

The plant's F/T samples are sent as RDT datagrams over loopback UDP (counts per unit read over
TCP READCALINFO) or as CAN frames on a python-can virtual bus, decoded by hw.netft_udp /
hw.netft_can, and fed to the same loop.

What "the same as in process" is, measured (tight_emu_* scratch scripts of issue 13):

* Per sample, the driver hands the loop the plant's sample in the wire's counts. RDT carries
  1e-6 N and N·m per count (1e6 counts per unit), finer than the plant's SI-20-1 counts
  (1/200 N, 1/8000 N·m): the plant's value to within one rounding of the last bit
  (counts × 1e-6 is not always bit for bit the plant's counts × 1/200; ≤ 2.2e-16 relative).
  CAN short values carry torques in 1/8000 N·m (the plant's own counts: bit for bit) and
  forces in 2 mN steps, which re-quantise the plant's 5 mN counts: up to 1 mN off, on about
  half the samples.
* Over a run those sub-count differences flip a count of the plant's own quantisation now and
  then (the first within 20-45 ticks by UDP, at once by CAN), and from there the two runs are
  two noise-level trajectories of the same loop: never bit for bit, and the final tilts
  (≈ 0.001°) differ by up to a third (CAN at 0°: 0.00096° against 0.00144°). So the closed-loop
  test checks the same ticks, readiness and QP outcome tick for tick and a trajectory within a
  noise-level envelope of the in-process one, not the final tilt to 10 %.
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


def world(direction_deg: float) -> AlignConfig:
    return AlignConfig().overlay({"world.misalignment_direction_deg": direction_deg})


@pytest.mark.parametrize("transport", sorted(TRANSPORTS))
def test_the_driver_hands_the_loop_the_plants_sample_in_wire_counts(transport):
    """300 ticks of the plant at rest, read as the loop reads them (read, then step)."""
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
    assert len({tuple(s) for s in sent}) == len(sent)  # the noise makes every sample new
    # Exactly the plant's sample rounded to the wire's counts (to the last bit or two) ...
    np.testing.assert_allclose(decoded, np.rint(sent / step) * step, rtol=1e-15, atol=1e-15)
    # ... hence never more than half a wire step from it.
    assert np.all(np.abs(decoded - sent) <= step / 2 + 1e-12)
    if transport == "udp":
        np.testing.assert_allclose(decoded, sent, rtol=1e-15, atol=0)
    else:
        np.testing.assert_array_equal(decoded[:, 3:], sent[:, 3:])  # the plant's own counts


@pytest.fixture(scope="module")
def in_process():
    return {d: run_closed_loop(world(d)) for d in (0.0, 225.0)}


@pytest.mark.parametrize("direction_deg", [0.0, 225.0])
@pytest.mark.parametrize("transport", sorted(TRANSPORTS))
def test_turn_through_the_emulator_matches_in_process(in_process, transport, direction_deg):
    """Measured (worst of the 4 runs, CAN at 0°): |Δ| - 5 % of the in-process value at most
    8.5e-5 rad of tilt, 1.8e-3 N·m of torque (max |Δ| 2.3e-3 N·m: 18 counts), 0.9 mN of
    lateral force; final tilts within 0.0005°; readiness and QP outcome identical at every
    tick. The limits are 2-3× that."""
    run = run_closed_loop(world(direction_deg), transport=TRANSPORTS[transport])
    reference = in_process[direction_deg]
    assert run.stop_reason is None
    assert run.events == reference.events == []
    assert len(run.t) == len(reference.t)
    np.testing.assert_array_equal(run.t, reference.t)
    np.testing.assert_array_equal(run.estimate_ready, reference.estimate_ready)
    np.testing.assert_array_equal(run.qp_ok, reference.qp_ok)
    np.testing.assert_allclose(run.tilt_true_rad, reference.tilt_true_rad, rtol=0.05, atol=2e-4)
    np.testing.assert_allclose(run.tau_valve, reference.tau_valve, rtol=0.05, atol=4e-3)
    np.testing.assert_allclose(run.lateral_force_N, reference.lateral_force_N, rtol=0.05, atol=2e-3)
    final = math.degrees(run.tilt_true_rad[-1])
    expected = math.degrees(reference.tilt_true_rad[-1])
    assert abs(final - expected) < 1e-3
    # The targets of issue 5 (tests/test_closed_loop.py), through the real drivers too.
    assert final < 0.01
    assert run.lateral_force_N[-1] < 0.1
