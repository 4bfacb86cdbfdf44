"""Plain data passed between the hardware layer and the controller (no behaviour).

Defined here, not in ``hw``, so that the controller can use them without importing the
hardware layer (dependencies flow ``align_ctrl`` ← ``hw`` ← ``sim``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["JointCommand", "JointState", "WrenchReading"]


@dataclass(frozen=True)
class JointState:
    """Measured arm state at time ``t`` (s): positions ``q`` (rad), velocities ``dq`` (rad/s),
    joint torques ``tau`` (N·m), each (7,), in the robot's joint order (joint 1 first)."""

    t: float
    q: NDArray[np.float64]
    dq: NDArray[np.float64]
    tau: NDArray[np.float64]


@dataclass(frozen=True)
class JointCommand:
    """Joint references sent to the arm: positions ``q`` (rad) and velocities ``dq`` (rad/s)."""

    t: float
    q: NDArray[np.float64]
    dq: NDArray[np.float64]


@dataclass(frozen=True)
class WrenchReading:
    """One F/T sample: ``wrench_sensor`` = (fx, fy, fz, tx, ty, tz) in the sensor frame (N,
    N·m) at time ``t`` (s, the host clock of the loop when the sample was received), with the
    device's sequence number and raw status word. ``valid`` is False when the status word
    flags an error (such a sample must not be used); ``saturated`` is True when the device
    reports transducer saturation (then ``valid`` is False too: never clipped quietly)."""

    t: float
    sequence: int
    wrench_sensor: NDArray[np.float64]
    status: int = 0
    valid: bool = True
    saturated: bool = False
