"""Wrist and joint-torque recordings replayed through the controller's own loop sensor."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.analysis.errors import AnalysisError, where_sample
from align_ctrl.configure import robot_kinematics
from align_ctrl.signals import JointState, WrenchReading

# Joint recordings: no Gen3 actuator holds 200 N·m (its largest: 39 N·m peak), so a larger
# torque is N·mm or a corrupt sample; a joint this far beyond its limit is degrees, not rad.
MAX_JOINT_TORQUE_NM = 200.0
JOINT_LIMIT_MARGIN_RAD = 0.1


class _Replayed:
    """A driver (arm or wrist F/T) for ``build_sensing`` reading the row being converted."""

    faulted = False
    fault_reason = ""
    value: JointState | WrenchReading | None = None

    def read(self) -> JointState | WrenchReading | None:
        return self.value


class SensingReplay:
    """A wrist or joint-torque recording turned into what the estimator sees, by the
    controller's own loop sensor (:func:`align_ctrl.build.build_sensing`) fed replayed
    devices: the contact wrench, θ (:func:`align_ctrl.pipeline.gripper_angle`, unwrapped) and
    z_G, in the sensing frame: the tool frame at the first sample (``R_base_sensing``, known
    after the first :meth:`convert`; docs/sensing.md)."""

    def __init__(self, config: Any) -> None:
        source = config.sensing.source
        if source not in ("wrist", "joints"):
            raise ValueError(f"SensingReplay converts wrist or joints recordings, not {source!r}")
        self.config, self.source = config, source
        self.kinematics = robot_kinematics(config)
        self._arm, self._wrist = _Replayed(), _Replayed()
        self._tap = self._sensor = None  # built at the first sample
        self.R_base_sensing: NDArray[np.float64] | None = None
        self._theta = 0.0
        self._theta_prev: float | None = None

    def _check(self, chunk: Any) -> None:
        """Refuse joints beyond their limits (degrees?) and torques no Gen3 joint holds (N·mm?)."""
        lines = getattr(chunk, "lines", None)

        def where(j: int) -> str:
            line = None if lines is None else int(lines[j])
            return where_sample(chunk.start + j, float(chunk.t[j]), line)

        q = chunk.q_joints
        lower, upper = self.kinematics.lower_limits, self.kinematics.upper_limits
        beyond = (q < lower - JOINT_LIMIT_MARGIN_RAD) | (q > upper + JOINT_LIMIT_MARGIN_RAD)
        if beyond.any():
            j, i = (int(v[0]) for v in np.nonzero(beyond))
            value, limit = float(q[j, i]), float(upper[i])
            degrees = abs(math.radians(value)) <= limit
            hint = "; it looks like degrees: convert q1 … q7 to rad (× π/180)" if degrees else ""
            raise AnalysisError(
                f"{where(j)}, column 'q{i + 1}': {value:.6g} rad is beyond joint {i + 1}'s"
                f" limit (±{limit:.3g} rad){hint}; q1 … q7 are the joint positions in rad"
            )
        if self.source == "joints":
            tau = chunk.tau_joints
            large = np.abs(tau) > MAX_JOINT_TORQUE_NM
            if large.any():
                j, i = (int(v[0]) for v in np.nonzero(large))
                raise AnalysisError(
                    f"{where(j)}, column 'tau{i + 1}': {float(tau[j, i]):.6g} N·m, more than"
                    f" any Gen3 joint holds (±{MAX_JOINT_TORQUE_NM:g} N·m): N·mm, not N·m?"
                    " Convert tau1 … tau7 to N·m (÷ 1000), or repair the sample"
                )

    def convert(self, chunk: Any) -> dict[str, Any]:
        """The keyword arguments of :meth:`TurnAnalysis.add` for the next chunk (with
        ``q_joints`` and ``wrench_wrist`` or ``tau_joints``), in the sensing frame."""
        from align_ctrl.build import build_sensing
        from align_ctrl.pipeline import gripper_angle

        self._check(chunk)
        t = np.asarray(chunk.t, dtype=float)
        q = np.asarray(chunk.q_joints, dtype=float)
        m = t.size
        joints = self.source == "joints"
        tau = np.asarray(chunk.tau_joints, dtype=float) if joints else np.zeros((m, 7))
        wrist = None if joints else np.asarray(chunk.wrench_wrist, dtype=float)
        wrench, theta, z = np.empty((m, 6)), np.empty(m), np.empty((m, 3))
        still = np.zeros(7)
        kinematics, arm = self.kinematics, self._arm
        for i in range(m):
            ti = float(t[i])
            arm.value = JointState(ti, q[i], still, tau[i])
            if wrist is not None:
                self._wrist.value = WrenchReading(ti, i, wrist[i])
            if self._sensor is None:
                self._tap, self._sensor, R = build_sensing(
                    self.config, arm, None if joints else self._wrist, None
                )
                self.R_base_sensing = np.array(R, dtype=float)
            self._tap.read()
            reading = self._sensor.read()
            if reading is None:  # cannot happen for rows of increasing t: a bug if it does
                raise AnalysisError(f"sample {chunk.start + i}: the {self.source} sensor gave none")
            wrench[i] = reading.wrench_sensor
            R_tool = kinematics.tool_pose(q[i]).rotation
            angle = gripper_angle(self.R_base_sensing, R_tool)
            if self._theta_prev is None:  # θ unwrapped from the first sample's angle on
                self._theta = angle
            else:
                self._theta += math.remainder(angle - self._theta_prev, 2.0 * math.pi)
            theta[i], self._theta_prev = self._theta, angle
            z[i] = self.R_base_sensing.T @ R_tool[:, 2]
        lines = getattr(chunk, "lines", None)
        valve = {"force_valve": wrench[:, :3], "tau_valve": wrench[:, 3:], "z_gripper_valve": z}
        return {"t": t, "theta": theta, **valve, "lines": lines}
