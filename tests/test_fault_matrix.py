"""Fault matrix: the closed loop through the device emulators, with faults injected.

Every run is the sim closed loop (lockstep) with the F/T samples sent by an emulator over the
real protocol (loopback UDP / python-can virtual bus) and decoded by the real driver. Each
fault, at a tolerated rate, leaves the loop converging; at a rate that makes the data unusable
it ends in a smooth supervised stop with the right reason. Never an exception; the MCAP log
reads back whole (a complete file, every tick up to the stop, the stop reason on /event).
"""

import math

import numpy as np
import pytest

from align_ctrl.config import AlignConfig
from align_ctrl.runlog import open_closed_loop_log, read_run_log
from sim.closed_loop import run_closed_loop
from sim.faults import FaultSpec

TURNS = 0.2  # 2 s: the estimate is ready after 0.1 turn, the tilt well under way
TRANSPORTS = {"udp": "netft-udp", "can": "netft-can"}
CONFIG = AlignConfig().overlay({"runner.turns": TURNS})

# (fault spec, expected outcome: None = control continues, else a substring of the reason)
CASES = {
    "loss 5 %": (FaultSpec(loss=0.05, seed=1), None),
    "loss 30 %": (FaultSpec(loss=0.3, seed=1), None),
    "reorder 5 %": (FaultSpec(reorder=0.05, seed=2), None),
    "reorder 30 %": (FaultSpec(reorder=0.3, seed=2), None),
    "duplicate 5 %": (FaultSpec(duplicate=0.05, seed=3), None),
    "duplicate 30 %": (FaultSpec(duplicate=0.3, seed=3), None),
    "stale 2 %": (FaultSpec(stale=0.02, seed=4), None),
    "stale 10 %": (FaultSpec(stale=0.1, seed=4), None),
    "garbage 5 %": (FaultSpec(garbage=0.05, seed=5), None),
    "garbage 30 %": (FaultSpec(garbage=0.3, seed=5), None),
    "status error 0.5 %": (FaultSpec(status_error=0.005, seed=6), None),
    "status error 60 %": (FaultSpec(status_error=0.6, seed=6), "errors on 5 samples in a row"),
    "saturation 0.1 %": (FaultSpec(saturation=0.001, seed=7), "saturated"),
    "saturation 1 %": (FaultSpec(saturation=0.01, seed=7), "saturated"),
    "silence after 1.5 s": (FaultSpec(silence_after_s=1.5, silence_for_s=10.0), "stale"),
    "silence after 0.5 s": (FaultSpec(silence_after_s=0.5, silence_for_s=10.0), "stale"),
    "bus error 5 %": (FaultSpec(bus_error=0.05, seed=8), None),
    "bus error 30 %": (FaultSpec(bus_error=0.3, seed=8), None),
}


def _run(transport, spec, tmp_path):
    path = tmp_path / "run.mcap"
    log = open_closed_loop_log(path, config={"fault": repr(spec)})
    try:
        run = run_closed_loop(CONFIG, transport=TRANSPORTS[transport], faults=spec, log=log)
    finally:
        log.close()
    return run, read_run_log(path)


# Where a fault's two rates have the same outcome, the easier one (the milder that continues,
# the denser that stops) runs on one transport (they alternate): the other rate already takes
# that fault through both drivers' decoding.
MILD_ON = {
    "duplicate 5 %": "udp",
    "garbage 5 %": "can",
    "loss 5 %": "udp",
    "reorder 5 %": "can",
    "saturation 1 %": "udp",
    "stale 2 %": "can",
}

# Every fault on both transports (the rates of MILD_ON on one), but CAN error frames on
# UDP (there is no such thing).
MATRIX = [
    (transport, case)
    for transport in sorted(TRANSPORTS)
    for case in sorted(CASES)
    if not (transport == "udp" and CASES[case][0].bus_error > 0)
    and MILD_ON.get(case, transport) == transport
]


@pytest.mark.parametrize(("transport", "case"), MATRIX)
def test_fault_ends_in_control_or_a_smooth_stop_with_the_right_reason(transport, case, tmp_path):
    spec, expected = CASES[case]
    run, recorded = _run(transport, spec, tmp_path)
    events = [m["text"] for _, m in recorded["/event"]]
    if expected is None:
        assert run.stop_reason is None, run.stop_reason
        start, end = math.degrees(run.tilt_true_rad[0]), math.degrees(run.tilt_true_rad[-1])
        assert end < start / 5, f"{case}: tilt {start:.2f}° → {end:.2f}°"
        assert events[0] == "stopping: completed"
    else:
        assert run.stop_reason is not None
        assert expected in run.stop_reason
        assert events[0] == f"stopping: {run.stop_reason}"
    assert events[-1] == "at rest; servoing stopped"
    # The log is whole up to the stop: a complete file, one /tick per loop tick, the last one
    # at rest.
    assert recorded.complete
    ticks = recorded["/tick"]
    assert len(ticks) == run.loop.ticks
    assert np.max(np.abs(ticks[-1][1]["dq_ref"])) < 1e-6
    t = recorded.times("/tick")
    assert np.all(np.diff(t) > 0)
