"""Names and numbers the schema (:mod:`align_ctrl.config`) shares with the runtime modules
(standard library only, so the schema imports no runtime module)."""

from __future__ import annotations

import math
from collections.abc import Iterable

from align_ctrl.gen3 import JOINTS

N_JOINTS = len(JOINTS)
N_ORIGINS = N_JOINTS + 1  # joints 1-7 and the end effector
ORIGIN_LABELS = (*(str(i) for i in range(1, N_JOINTS + 1)), "ee")

SENSOR_REPORTS = ("applied_to_tool_side", "exerted_by_tool_side")
"""How an F/T sensor's samples are signed: ATI's convention (the load applied to its tool side)
or its negative (the reaction, as some drivers and simulators report it)."""

# The paper's Table II (δq rad, δl m), read in align_ctrl.kinematics' convention
# (config/calibration_table2.toml holds the same numbers as a file; a test keeps them equal).
PAPER_TABLE2_DQ = (0.0081, 0.0006, -0.0013, 0.0060, -0.0058, -0.0008, 0.0123)
PAPER_TABLE2_DL = (
    (0.0009, 0.0015, 0.0008),
    (-0.0007, -0.0029, 0.0),
    (0.0013, 0.0, 0.0),
    (0.0011, -0.0000, -0.0016),
    (-0.0001, 0.0001, 0.0),
    (-0.0005, -0.0037, 0.0),
    (-0.0004, 0.0003, 0.0),
    (0.0023, 0.0005, 0.0),
)

# Plausible size of a Gen3's calibration: physical constants, not tunables (docs/kinematics.md,
# "Plausible bounds", says why).
MAX_ABS_DQ_RAD = math.radians(5.0)
MAX_ABS_DL_M = 0.020


def calibration_bound_problem(dq: Iterable[float], dl: Iterable[Iterable[float]]) -> str | None:
    """Why ``dq`` (7, rad) / ``dl`` (8 × 3, m) are not a plausible Gen3 calibration, naming the
    first key beyond the bounds (``dq[4]``, ``dl[ee].y``); None when they are plausible."""
    again = "recalibrate with `align-ctrl calibrate kinematics`"
    for i, value in enumerate(float(v) for v in dq):
        if not abs(value) <= MAX_ABS_DQ_RAD:  # NaN fails too
            return (
                f"dq[{i + 1}] (joint {i + 1}) = {value:.6g} rad ({math.degrees(value):.3g}°) is"
                f" beyond the plausible |δq| <= {math.degrees(MAX_ABS_DQ_RAD):g}°"
                f" ({MAX_ABS_DQ_RAD:.4f} rad) of a Gen3 (Table II: 0.7° at most). Fix: dq is in"
                f" rad, added to the joint readings; {again}"
            )
    for k, row in enumerate(dl):
        label = ORIGIN_LABELS[k] if k < len(ORIGIN_LABELS) else str(k + 1)
        for axis, value in zip("xyz", (float(v) for v in row), strict=False):
            if not abs(value) <= MAX_ABS_DL_M:
                return (
                    f"dl[{label}].{axis} = {value:.6g} m ({value * 1e3:.4g} mm) is beyond the"
                    f" plausible |δl| <= {MAX_ABS_DL_M * 1e3:g} mm of a Gen3 (Table II: 3.7 mm at"
                    f" most). Fix: dl is in m, not mm; {again}"
                )
    return None
