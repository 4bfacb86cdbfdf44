"""The ``[controller] mode``s as policies (:class:`ModePolicy`), so the baselines run in the
same tick as the method. Base axes, SI units.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from align_ctrl.adaptive import AdaptiveAxis, AdaptiveSettings
from align_ctrl.controller import ControllerOutput, ControllerSettings
from align_ctrl.estimator import MisalignmentEstimate
from align_ctrl.kinematics import Gen3Kinematics
from align_ctrl.tilt import tilt_rate, tilt_rotation_vector

Vector = NDArray[np.float64]
Demand = tuple[Vector | None, Vector | None]  # (valve axis, demanded tilt rate)


class TorqueGovernor:
    """The turn's fraction ``scale``: 1 while every torque axis of the sensor reads below
    ``limit − band``, falling linearly to 0 at ``limit`` (N·m), so the turn waits while the
    sensor nears its range. Keeps the last sample's torque (sensor axes)."""

    def __init__(self, limit_Nm: float, band_Nm: float, R_base_sensor: Vector) -> None:
        self.limit_Nm, self.band_Nm, self.R_base_sensor = limit_Nm, band_Nm, R_base_sensor
        self.scale = 1.0
        self.torque_sensor = (0.0, 0.0, 0.0)

    def sample(self, wrench_sensor: Vector) -> None:
        _, _, _, tx, ty, tz = wrench_sensor.tolist()
        peak = max(abs(tx), abs(ty), abs(tz))
        self.scale = min(max((self.limit_Nm - peak) / self.band_Nm, 0.0), 1.0)
        self.torque_sensor = (tx, ty, tz)

    def torque_base(self) -> Vector:
        """The last sample's torque in base axes, N·m (rotated only when a mode uses it)."""
        return self.R_base_sensor @ np.array(self.torque_sensor)


class ModePolicy:
    """A mode's part of the tick (every hook a no-op here). ``uses_estimate``: its commands act
    on the estimate; ``governed``: the torque governor slows its turn; ``lateral``: the lateral
    force law acts."""

    uses_estimate = False
    governed = True
    lateral = True

    def sense(self, t: float, J: Vector, dq, turn_rate: float, last: ControllerOutput | None):
        """The tick's tool Jacobian, measured joint velocities and turn rate (rad/s), and the
        previous tick's controller output."""

    def sample(self, t: float, torque_sensor: Vector) -> None:
        """A valid sample's torque, sensor axes, N·m."""

    def demand(self, z_g: Vector, estimate: MisalignmentEstimate, turn_rate: float) -> Demand:
        """The valve axis or the demanded tilt rate (rad/s) for the controller, or neither."""
        return None, None


class OpenLoopMode(ModePolicy):
    """``open-loop``: the paper's experiment, turn only, at the full rate."""

    governed = False
    lateral = False


class EstimatorMode(ModePolicy):
    """``estimator``: the estimated valve axis once ready; before, while the governor slows the
    turn, ``admittance_gain`` × the torque now (unfiltered: it must act while the turn waits)."""

    uses_estimate = True

    def __init__(self, governor: TorqueGovernor, admittance_gain: float) -> None:
        self.governor, self.admittance_gain = governor, admittance_gain

    def demand(self, z_g, estimate, turn_rate) -> Demand:
        if estimate.ready and estimate.valve_axis_base is not None:
            return estimate.valve_axis_base, None
        if self.governor.scale < 1.0:
            return None, self.admittance_gain * self.governor.torque_base()
        return None, None


class AdmittanceMode(ModePolicy):
    """``admittance`` (ros2 ``admittance_controller`` style): the tilt rate ``gain`` × the torque
    low-passed with ``filter_s`` on the samples' own spacing (the first sample counts ``dt``)."""

    def __init__(self, R_base_sensor: NDArray, gain: float, filter_s: float, dt: float) -> None:
        self.R_base_sensor = R_base_sensor
        self.gain, self.filter_s, self.dt = gain, filter_s, dt
        self.torque_lp = np.zeros(3)  # base axes, N·m
        self._t_lp: float | None = None  # time of the last sample taken, s

    def sample(self, t, torque_sensor) -> None:
        gap = self.dt if self._t_lp is None else t - self._t_lp
        self._t_lp = t
        step = min(max(gap, 0.0) / self.filter_s, 1.0)
        self.torque_lp += step * (self.R_base_sensor @ torque_sensor - self.torque_lp)

    def demand(self, z_g, estimate, turn_rate) -> Demand:
        return None, self.gain * self.torque_lp


class AdaptiveMode(ModePolicy):
    """``adaptive`` (:mod:`align_ctrl.adaptive`): turn about the adapted estimate ẑ. The tilt
    rate is the part ⊥ z_G of ``ω_d ẑ`` (the turn task gives the rest), the tilt law toward ẑ
    and the compliance ω_c."""

    def __init__(
        self, axis: AdaptiveAxis, governor: TorqueGovernor, controller: ControllerSettings
    ) -> None:
        self.axis, self.governor, self.R_base_sensor = axis, governor, governor.R_base_sensor
        self.tilt_gain = controller.tilt_gain_per_s
        self.max_tilt_rate = controller.max_tilt_rate_rad_s
        self._omega_align = np.zeros(3)  # the alignment rate commanded last tick, rad/s

    def sense(self, t, J, dq, turn_rate, last) -> None:
        # The executed motion less what the controller chose besides the turn and compliance:
        # the alignment onto ẑ and the lateral law's rotation (NaN after a fallback: skipped).
        omega_base = J[3:] @ np.asarray(dq, dtype=float) - self._omega_align
        if last is not None:
            omega_base = omega_base - last.diagnostics.omega_lateral_base
        self.axis.update_axis(t, omega_base, turn_rate)

    def sample(self, t, torque_sensor) -> None:
        self.axis.add_torque(t, self.R_base_sensor @ torque_sensor)

    def demand(self, z_g, estimate, turn_rate) -> Demand:
        z_hat = self.axis.z_hat_base
        cone = turn_rate * (z_hat - float(z_hat @ z_g) * z_g)
        rotation = tuple(tilt_rotation_vector(z_g, z_hat).tolist())
        self._omega_align = tilt_rate(rotation, self.tilt_gain, self.max_tilt_rate)
        compliance = self.axis.compliance(self.governor.torque_base())
        return None, cone + self._omega_align + compliance


def mode_policy(
    settings,
    controller: ControllerSettings,
    kinematics: Gen3Kinematics,
    q_start: Vector,
    governor: TorqueGovernor,
) -> ModePolicy:
    """The policy of ``settings.mode`` (:class:`align_ctrl.pipeline.PipelineSettings`)."""
    s = settings
    if s.mode == "estimator":
        return EstimatorMode(governor, s.admittance_gain)
    if s.mode == "admittance":
        return AdmittanceMode(
            governor.R_base_sensor, s.admittance_gain, s.admittance_filter_s, s.dt
        )
    if s.mode == "adaptive":
        # ẑ starts at the gripper axis, the sensing frame's prior (docs/sensing.md).
        z_start = kinematics.tool_pose(np.asarray(q_start, dtype=float)).rotation[:, 2]
        gains = (s.adaptive_torque_gain, s.adaptive_torque_integral_gain, s.adaptive_axis_gain)
        axis = AdaptiveAxis(z_start, AdaptiveSettings(*gains, controller.max_tilt_rate_rad_s))
        return AdaptiveMode(axis, governor, controller)
    if s.mode == "open-loop":
        return OpenLoopMode()
    raise ValueError(f"unknown controller mode {s.mode!r}")
