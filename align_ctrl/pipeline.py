"""One control tick, as a function of the measured state: sense → estimate → QP → Ruckig.

:class:`AlignmentPipeline` is what every loop runs, whatever drives it (plant, emulators, the
real arm). Time comes from the inputs, so the same tick runs in simulated and wall time.
``R_base_sensor``: the believed sensor mounting (sensor → base axes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from align_ctrl.controller import (
    ControllerInput,
    ControllerOutput,
    ControllerSettings,
    QPAdmittanceController,
)
from align_ctrl.estimator import (
    EstimatorSettings,
    MisalignmentEstimate,
    TangencyEstimator,
    WrenchSample,
)
from align_ctrl.kinematics import Gen3Kinematics
from align_ctrl.model import ValveContact
from align_ctrl.modes import TorqueGovernor, mode_policy
from align_ctrl.signals import JointCommand, JointState, WrenchReading
from align_ctrl.smoothing import RuckigSmoother


@dataclass(frozen=True)
class PipelineSettings:
    """``mode`` and the gains of ``[controller]``, the limits of ``[smoothing]`` (same names;
    meaning and units: the schema), ``dt`` the period of ``[runner] rate_hz``, s."""

    mode: str
    dt: float
    velocity_fraction: float
    max_acceleration: float
    max_jerk: float
    admittance_gain: float
    admittance_filter_s: float
    force_filter_s: float
    adaptive_torque_gain: float
    adaptive_torque_integral_gain: float
    adaptive_axis_gain: float
    turn_torque_limit_Nm: float
    turn_torque_band_Nm: float


@dataclass(frozen=True)
class TickHealth:
    """What the supervisor checks of a tick after it ran (a turn's, a probe's)."""

    qp_ok: bool  # False: the QP failed and the command is the safe zero
    qp_status: str  # why, when it failed
    estimator_alarm: bool
    alarm_reason: str
    total_tilt_rad: float  # the gripper axis's tilt from the start (a turn about it is none)
    total_shift_m: float  # the tool origin's shift from the start


@dataclass(frozen=True)
class PipelineState:
    """What the pipeline holds between ticks, for whoever records a tick it did not run."""

    q_ref: NDArray[np.float64]  # the references Ruckig is at, rad
    dq_ref: NDArray[np.float64]  # rad/s
    estimate: MisalignmentEstimate  # the newest
    refits_in_worker: int  # estimator refits its worker process solved (speed only)


@dataclass(frozen=True)
class TickResult:
    """What one tick produced: the references sent, and what led to them."""

    command: JointCommand
    output: ControllerOutput
    estimate: MisalignmentEstimate
    theta_rad: float  # unwrapped gripper angle θ of eq. (4)

    @property
    def health(self) -> TickHealth:
        out, e, diag = self.output, self.estimate, self.output.diagnostics
        return TickHealth(
            out.ok, out.status, e.alarm, e.alarm_reason, diag.total_tilt_rad, diag.total_shift_m
        )


def ruckig_smoother(kinematics: Gen3Kinematics, settings: PipelineSettings) -> RuckigSmoother:
    """The jerk-limited smoother of ``settings`` for ``kinematics``' arm (every tick stops
    through it)."""
    s = settings
    v_max = s.velocity_fraction * kinematics.velocity_limits
    return RuckigSmoother(7, s.dt, v_max, s.max_acceleration, s.max_jerk)


def gripper_angle(R_base_sensor: NDArray, R_base_tool: NDArray) -> float:
    """θ of eq. (4): the finger line x_tool measured from x_G of eq. (3), about z_G, rad
    (y_G ∝ z_G × x_V, x_G = y_G × z_G in sensor (= valve) axes, in floats)."""
    # x_tool and z_tool in sensor axes: one product, then Python floats.
    (tx, zx), (ty, zy), (tz, zz) = (R_base_sensor.T @ R_base_tool[:, ::2]).tolist()
    norm = math.hypot(zz, zy)
    y1, y2 = zz / norm, -zy / norm  # y_G = (0, y1, y2)
    x0, x1, x2 = y1 * zz - y2 * zy, y2 * zx, -y1 * zx  # x_G = y_G × z_G
    return math.atan2(ty * y1 + tz * y2, tx * x0 + ty * x1 + tz * x2)


class AlignmentPipeline:
    """Estimator + mode policy + QP admittance controller + Ruckig, one ``update()`` per tick,
    from the controller's beliefs (``kinematics``, ``contact``, ``R_base_sensor``) and the
    measured ``q_start`` (rad); :func:`align_ctrl.build.build_pipeline` makes one."""

    def __init__(
        self,
        kinematics: Gen3Kinematics,
        contact: ValveContact,
        R_base_sensor: NDArray[np.float64],
        q_start: NDArray[np.float64],
        settings: PipelineSettings,
        controller_settings: ControllerSettings,
        estimator_settings: EstimatorSettings,
    ) -> None:
        self.settings = s = settings
        self.kinematics = kinematics
        self.R_base_sensor = np.array(R_base_sensor, dtype=float)
        if self.R_base_sensor.shape != (3, 3):
            raise ValueError("R_base_sensor must be a 3 × 3 rotation matrix")
        self.estimator = TangencyEstimator(
            estimator_settings, model=contact, R_base_sensor=self.R_base_sensor
        )
        self.controller_settings = controller_settings
        self.controller = QPAdmittanceController(kinematics, self.controller_settings, q_start)
        self.smoother = ruckig_smoother(kinematics, s)
        self.smoother.reset(q_start)
        self.governor = TorqueGovernor(
            s.turn_torque_limit_Nm, s.turn_torque_band_Nm, self.R_base_sensor
        )
        self.policy = mode_policy(s, controller_settings, kinematics, q_start, self.governor)
        self._theta_prev: float | None = None
        self._theta = 0.0
        self._force_lp: NDArray[np.float64] | None = None  # lateral law's force, base axes, N
        self._t_force: float | None = None  # time of the last sample the force low-pass took
        self._last_output: ControllerOutput | None = None  # the previous tick's, for the policy

    def sense(self, state: JointState, reading: WrenchReading | None):
        """Forward kinematics, θ, the policy's and the estimator's update with a valid
        ``reading``. Returns what :meth:`decide` needs: ``(tool, force_base, estimate)``."""
        pose, J = self.kinematics.tool_pose_and_jacobian(state.q)
        R = pose.rotation
        theta = gripper_angle(self.R_base_sensor, R)
        if self._theta_prev is None:
            self._theta = theta
        else:
            self._theta += math.remainder(theta - self._theta_prev, 2.0 * math.pi)
        self._theta_prev = theta
        policy = self.policy
        policy.sense(state.t, J, state.dq, self._turn_rate(), self._last_output)
        force_base = None
        if reading is not None and reading.valid:
            wrench = reading.wrench_sensor
            self.estimator.update(WrenchSample(reading.t, wrench, self._theta, R[:, 2]))
            if policy.governed:
                self.governor.sample(wrench)
            policy.sample(reading.t, wrench[3:])
            force_base = self._filter_force(reading.t, self.R_base_sensor @ wrench[:3])
        return (R, pose.translation, J), force_base, self.estimator.latest()

    def _turn_rate(self) -> float:
        """The turn rate the governor lets through now, rad/s."""
        return self.controller_settings.turn_rate_rad_s * self.governor.scale

    def _filter_force(self, t: float, force_base: NDArray[np.float64]) -> NDArray[np.float64]:
        """First-order low-pass of the force on the samples' own spacing."""
        tau = self.settings.force_filter_s
        if self._force_lp is None or tau == 0.0:
            self._force_lp = force_base
        else:
            gap = max(t - self._t_force, 0.0)
            self._force_lp = self._force_lp + min(gap / tau, 1.0) * (force_base - self._force_lp)
        self._t_force = t
        return self._force_lp

    def decide(self, t: float, q: NDArray[np.float64], sensed) -> ControllerOutput:
        """The QP's joint velocity command from what :meth:`sense` returned."""
        tool, force_base, estimate = sensed
        policy = self.policy
        valve_axis, tilt_rate_base = policy.demand(tool[0][:, 2], estimate, self._turn_rate())
        return self.controller.update(
            ControllerInput(
                t=t,
                q=q,
                valve_axis_base=valve_axis,
                force_valve_base=force_base if policy.lateral else None,
                tool=tool,
                tilt_rate_base=tilt_rate_base,
                turn_rate_scale=self.governor.scale,
            )
        )

    def smooth(self, t: float, output: ControllerOutput) -> JointCommand:
        """Ruckig's jerk-limited references toward the QP's velocity (the only thing sent)."""
        q_ref, dq_ref, _ = self.smoother.step(output.dq)
        return JointCommand(t=t, q=q_ref, dq=dq_ref)

    def update(self, state: JointState, reading: WrenchReading | None) -> TickResult:
        """One control tick at ``state.t``: the references to write and what led to them."""
        sensed = self.sense(state, reading)
        output = self.decide(state.t, state.q, sensed)
        command = self.smooth(state.t, output)
        self._last_output = output
        return TickResult(command, output, sensed[2], self._theta)

    def stop_step(self, t: float) -> JointCommand:
        """One tick of a smooth stop (Ruckig to zero velocity); needs no measurement."""
        q_ref, dq_ref, _ = self.smoother.stop_step()
        return JointCommand(t=t, q=q_ref, dq=dq_ref)

    def snapshot(self) -> PipelineState:
        """The references and the estimate as they are now (no tick runs)."""
        e, ruckig = self.estimator, self.smoother
        return PipelineState(ruckig.q, ruckig.dq, e.latest(), e.refits_in_worker)

    @property
    def stopped(self) -> bool:
        """True once the references are at rest."""
        return self.smoother.is_stopped

    @property
    def uses_estimate(self) -> bool:
        """True when the commands act on the estimate (its alarm must then stop the run)."""
        return self.policy.uses_estimate

    def close(self) -> None:
        """Release the estimator's refit worker; idempotent, the state stays readable."""
        self.estimator.close()
