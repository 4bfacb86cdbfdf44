"""Plain data passed between the hardware layer and the controller, here so that the controller
never imports ``hw``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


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
    """One F/T sample: ``wrench_sensor`` (fx, fy, fz, tx, ty, tz; N, N·m, sensor frame) received
    at host time ``t`` (s), with the device's sequence number and status word; ``valid`` False:
    not to be used (also when ``saturated``)."""

    t: float
    sequence: int
    wrench_sensor: NDArray[np.float64]
    status: int = 0
    valid: bool = True
    saturated: bool = False
