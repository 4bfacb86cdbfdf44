"""The closed-loop turn end to end through the device emulators and the real drivers.

The plant's F/T samples are sent as RDT datagrams over loopback UDP (counts per unit read over
TCP READCALINFO) or as CAN frames on a python-can virtual bus, decoded by hw.netft_udp /
hw.netft_can, and fed to the same loop. The final misalignment must match the in-process
sensor's within 10 % (it does to the last digit: the decoded samples are the plant's), and
meet the closed-loop targets of issue 5.
"""

import math

import pytest

from align_ctrl.config import AlignConfig
from sim.closed_loop import run_closed_loop

TRANSPORTS = {"udp": "netft-udp", "can": "netft-can"}


def world(direction_deg: float) -> AlignConfig:
    return AlignConfig().overlay({"world.misalignment_direction_deg": direction_deg})


@pytest.fixture(scope="module")
def in_process():
    return {d: run_closed_loop(world(d)) for d in (0.0, 225.0)}


@pytest.mark.parametrize("direction_deg", [0.0, 225.0])
@pytest.mark.parametrize("transport", sorted(TRANSPORTS))
def test_turn_through_the_emulator_matches_in_process(in_process, transport, direction_deg):
    run = run_closed_loop(world(direction_deg), transport=TRANSPORTS[transport])
    reference = in_process[direction_deg]
    assert run.stop_reason is None
    final = math.degrees(run.tilt_true_rad[-1])
    expected = math.degrees(reference.tilt_true_rad[-1])
    assert final == pytest.approx(expected, rel=0.10)
    assert final < 0.05
    assert run.lateral_force_N[-1] < 0.1
    assert len(run.t) == len(reference.t)
