"""Wall time of the QP controller's tick in a closed kinematic loop."""

from __future__ import annotations

import gc
import math
import time

import numpy as np

from align_ctrl.controller import ControllerInput, ControllerSettings, QPAdmittanceController
from align_ctrl.gen3 import HOME_Q
from align_ctrl.kinematics import Gen3Kinematics
from sim.bench.report import timing_stats

__all__ = ["time_controller"]


def time_controller(settings: ControllerSettings, n_ticks: int = 2000, warmup: int = 100) -> dict:
    """Wall time of :meth:`QPAdmittanceController.update` in a closed kinematic loop.

    ``settings``: from the configuration, e.g. ``align_ctrl.configure.controller_settings(config)``.
    Scene: nominal Gen3 at ``HOME_Q``, valve axis 3° from z_G, a 5 N lateral force, turning;
    ``q += dq · 1 ms`` after every tick, so the QP changes as it would at 1 kHz. Returns
    ``{"backend", "n_ticks", "failures"}`` and :func:`~sim.bench.report.timing_stats` (µs,
    ``time.perf_counter_ns`` around ``update`` only; the garbage collector is paused).
    """
    kin = Gen3Kinematics()
    q = np.array(HOME_Q)
    ctrl = QPAdmittanceController(kin, settings, q)
    z = kin.gripper_axis(q)
    R = kin.tool_pose(q).rotation
    z_valve = math.cos(math.radians(3.0)) * z + math.sin(math.radians(3.0)) * R[:, 0]
    force = 5.0 * R[:, 1]
    times = np.empty(n_ticks)
    failures = 0
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for k in range(warmup + n_ticks):
            inp = ControllerInput(t=k * 1e-3, q=q, valve_axis_base=z_valve, force_valve_base=force)
            t0 = time.perf_counter_ns()
            out = ctrl.update(inp)
            elapsed = time.perf_counter_ns() - t0
            if k >= warmup:
                times[k - warmup] = elapsed * 1e-3
                failures += not out.ok
            q = q + out.dq * 1e-3
    finally:
        if gc_was_enabled:
            gc.enable()
    return {
        "backend": settings.backend,
        "n_ticks": n_ticks,
        **timing_stats(times),
        "failures": failures,
    }
