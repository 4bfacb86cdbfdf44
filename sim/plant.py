"""Spring-model plant: a compliant Gen3 grasping a valve, behind the ``hw`` interfaces.

Quasi-static physics, solved every tick (paper Sec. II, III-A):

* **Arm.** True kinematics = nominal Gen3 + the true calibration offsets; each joint a
  torsional spring K_j (K = 0.5 N·m/deg, low-compliance mode) about its command, so the
  joints settle where ``K_j (q − q_cmd) = −∂E/∂q``.
* **Contact.** Finger pads at ±r_G along x_tool joined to valve contacts at ±r_V (angle α)
  by springs k: ``E = ½ k Σ |c_G± − c_V±|²``.
* **Valve.** Turns about z_V with optional Coulomb (``coulomb_Nm``) and viscous
  (``viscous_Nms``, implicit) bearing friction.
* **Sensor.** Under the valve: ``f± = k (c_V± − c_G±)``, moments about the valve centre, with
  gain error, bias, white noise, the Mini40 SI-20-1's counts and latency.

q (7) and α are found by Gauss–Newton warm-started from the previous tick (one iteration per
tick tracks the equilibrium far below the sensor resolution; a test checks it against a fully
converged solve). The controller sees only the drivers; :meth:`SpringPlant.truth` is for
evaluation.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dgetrf as _dgetrf
from scipy.linalg.lapack import dgetrs as _dgetrs

from align_ctrl.kinematics import Gen3Kinematics, KinematicCalibration
from align_ctrl.model import ValveContact, gripper_frame
from align_ctrl.signals import JointCommand, JointState, WrenchReading
from hw.interfaces import Arm, SensorStats, WrenchSensor

_NOISE_BLOCK = 1024  # sensor samples of noise drawn at once


@dataclass(frozen=True)
class SensorSettings:
    """F/T sensor model (N, N·m) of ``[world.sensor]``. Samples are in sensor axes:
    ``sign · R_valve_sensorᵀ · wrench_valve`` per triple (``R_valve_sensor``: the mounting;
    ``sign``: :func:`align_ctrl.sensing.reading_sign`)."""

    force_noise_N: float
    torque_noise_Nm: float
    bias: tuple[float, ...]
    gain: tuple[float, ...]
    force_resolution_N: float
    torque_resolution_Nm: float
    latency_s: float
    R_valve_sensor: tuple[tuple[float, float, float], ...]
    sign: float
    range: tuple[float, ...]  # per axis [fx..tz], N and N·m: beyond it a sample saturates


@dataclass(frozen=True)
class PlantSettings:
    """What the plant needs, SI, from ``[world]``: ``misalignment`` (n1, n2) and ``offset_m``
    (gripper centre in {V}) at the start pose; ``dt`` the control period."""

    dt: float
    q_start: tuple[float, ...]
    misalignment: tuple[float, float]
    offset_m: tuple[float, float, float]
    contact: ValveContact
    joint_stiffness_Nm_per_rad: float
    true_calibration: KinematicCalibration
    tool_offset: tuple[float, float, float]
    coulomb_Nm: float
    viscous_Nms: float
    sensor: SensorSettings
    newton_iterations: int
    seed: int


@dataclass(frozen=True)
class PlantTruth:
    """Ground truth for evaluation (never for the controller). Valve frame unless named."""

    t: float
    n: NDArray[np.float64]
    tilt_rad: float
    offset_m: NDArray[np.float64]
    force_valve_N: NDArray[np.float64]
    tau_valve_Nm: NDArray[np.float64]
    alpha_rad: float
    q: NDArray[np.float64]


def truth_at(
    plant,
    R_base_tool: NDArray,
    p_base_tool: NDArray,
    wrench_valve: tuple[NDArray, NDArray],
    alpha_rad: float,
    q: NDArray,
) -> PlantTruth:
    """The truth of ``plant`` (its ``t``, ``R_base_valve``, ``p_base_valve``) with the tool at
    that pose: n = (z_x, z_y) / z_z of z_tool in {V}; offset the tool origin in {V}."""
    R_valve_base = plant.R_base_valve.T
    z_valve = R_valve_base @ R_base_tool[:, 2]
    n = z_valve[:2] / z_valve[2]
    offset = R_valve_base @ (p_base_tool - plant.p_base_valve)
    tilt = math.atan(math.hypot(*n.tolist()))
    return PlantTruth(plant.t, n, tilt, offset, *wrench_valve, alpha_rad, q.copy())


def place_valve(
    robot: Gen3Kinematics,
    q_start: ArrayLike,
    misalignment: tuple[float, float],
    offset_m: ArrayLike,
) -> tuple[NDArray, NDArray]:
    """``(R_base_valve, p_base_valve)`` that give, at ``q_start`` on the true arm, the
    gripper's ``misalignment`` (n1, n2) and ``offset_m`` in {V} with θ0 = 0."""
    pose = robot.tool_pose(np.asarray(q_start, dtype=float))
    R_base_valve = pose.rotation @ gripper_frame(*misalignment).T
    p_base_valve = pose.translation - R_base_valve @ np.asarray(offset_m, dtype=float)
    return R_base_valve, p_base_valve


def _cross(a: NDArray, b: NDArray) -> NDArray:
    """3-vector cross product in floats (np.cross's axis handling costs more here)."""
    (a0, a1, a2), (b0, b1, b2) = a.tolist(), b.tolist()
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))


def _skew(v: NDArray) -> NDArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _noise_rows(rng: np.random.Generator, width: int, transform: Callable) -> Iterator[NDArray]:
    """Rows of ``transform(standard normal draws)``, ``_NOISE_BLOCK`` ticks' worth per draw (the
    same stream as one draw per tick, at a fraction of the cost); drawn at the first row."""
    while True:
        yield from transform(rng.standard_normal((_NOISE_BLOCK, width)))


class SensorModel:
    """The F/T sensor of :class:`SensorSettings` (every world's): counts = round((sign · gain ·
    wrench_sensor + bias + noise) / resolution), delayed, saturated beyond the range."""

    def __init__(self, sensor: SensorSettings, dt: float, rng: np.random.Generator) -> None:
        bias = np.asarray(sensor.bias, dtype=float)
        noise = np.array([sensor.force_noise_N] * 3 + [sensor.torque_noise_Nm] * 3)
        self._resolution = resolution = np.array(
            [sensor.force_resolution_N] * 3 + [sensor.torque_resolution_Nm] * 3
        )
        # Noise and bias in counts.
        self._offset_counts = _noise_rows(rng, 6, lambda draw: (draw * noise + bias) / resolution)
        self._wrench_buffer = np.zeros(6)
        self.R_valve_sensor = R = np.array(sensor.R_valve_sensor, dtype=float)
        # The usual mounting (sensor axes = valve axes) skips the rotation: same samples.
        self._R_sensor_valve = None if np.array_equal(R, np.eye(3)) else R.T
        self._gain_per_count = sensor.sign * np.asarray(sensor.gain, dtype=float) / resolution
        self._range = np.array(sensor.range, dtype=float)
        self._pending: deque[tuple[float, NDArray]] = deque(maxlen=round(sensor.latency_s / dt) + 1)

    def emit(self, t: float, force: NDArray, tau: NDArray) -> None:
        """Sample at ``t`` the true wrench (N, N·m about the valve centre, {V}, paper sign)."""
        if self._R_sensor_valve is not None:
            force, tau = self._R_sensor_valve @ force, self._R_sensor_valve @ tau
        counts = self._wrench_buffer  # [f; τ] without a concatenate
        counts[:3], counts[3:] = force, tau
        np.multiply(counts, self._gain_per_count, out=counts)
        counts += next(self._offset_counts)
        np.rint(counts, out=counts)  # = np.round: counts of the sensor
        self._pending.append((t, counts * self._resolution))

    def sample(self, sequence: int) -> WrenchReading:
        """The oldest kept sample (``latency`` old); beyond the range on any axis clipped,
        flagged saturated and not valid (as a Net F/T reports it)."""
        t, wrench = self._pending[0]
        if (np.abs(wrench) > self._range).any():
            clipped = np.clip(wrench, -self._range, self._range)
            return WrenchReading(t, sequence, clipped, valid=False, saturated=True)
        return WrenchReading(t, sequence, wrench.copy())


@dataclass(frozen=True)
class JointTorqueSettings:
    """Joint torque sensors (N·m per joint) of ``[world.joint_torque]``."""

    noise_Nm: float
    offset_Nm: tuple[float, ...]
    drift_Nm_per_s: tuple[float, ...]
    gain: tuple[float, ...]
    latency_s: float


class JointTorqueModel:
    """Joint torque readings: gain · τ + offset + drift · t + white noise, delayed."""

    def __init__(self, settings: JointTorqueSettings, dt: float, rng: np.random.Generator):
        self._gain = np.asarray(settings.gain, dtype=float)
        self._offset = np.asarray(settings.offset_Nm, dtype=float)
        self._drift = np.asarray(settings.drift_Nm_per_s, dtype=float)
        noise = settings.noise_Nm
        self._noise = _noise_rows(rng, len(self._gain), lambda draw: draw * noise)
        self._pending: deque[NDArray] = deque(maxlen=round(settings.latency_s / dt) + 1)

    def emit(self, t: float, tau: NDArray) -> None:
        self._pending.append(self._gain * tau + self._offset + self._drift * t + next(self._noise))

    def sample(self) -> NDArray:
        return self._pending[0].copy()


def seven_finite(values: ArrayLike, error: str) -> NDArray:
    """``values`` as 7 finite floats (a joint vector), else ValueError(``error``)."""
    array = np.asarray(values, dtype=float)
    if array.shape != (7,) or not math.isfinite(float(array @ array)):
        raise ValueError(error)
    return array


class SpringPlant:
    """The simulated world: advance it with :meth:`tick`; read it through the drivers."""

    def __init__(self, settings: PlantSettings) -> None:
        self.settings = s = settings
        self.robot = Gen3Kinematics(s.true_calibration, tool_offset=s.tool_offset)
        self._k = s.contact.k
        self._r_g = s.contact.r_gripper
        self._r_v = s.contact.r_valve
        self._kj = s.joint_stiffness_Nm_per_rad
        self.t, self.dt = 0.0, s.dt
        self.q_cmd = np.array(s.q_start, dtype=float)
        self.q = self.q_cmd.copy()
        self._q_prev = self.q.copy()
        # The valve where the gripper sees the requested misalignment and offset at the start.
        self.R_base_valve, self.p_base_valve = place_valve(
            self.robot, self.q, s.misalignment, s.offset_m
        )
        self.alpha = 0.0  # θ*(0) = 0: the fingers start on the valve's x axis
        self._alpha_prev = 0.0
        self._x_v = self.R_base_valve[:, 0].copy()  # valve axes in the base frame
        self._y_v = self.R_base_valve[:, 1].copy()
        self._A = np.zeros((8, 8))
        self._rhs = np.zeros(8)
        self._W = np.zeros((6, 9))  # [G | [d; −e] | [0; t̂]], see _newton_step
        self._fk: tuple | None = None  # (q, R, p, J) of the last forward kinematics
        self._contact_wrench: tuple[NDArray, NDArray] | None = None  # of the current state
        self._kj_eye = self._kj * np.eye(7)
        self.sensor_model = SensorModel(s.sensor, s.dt, np.random.default_rng(s.seed))
        self.R_base_sensor_true = self.R_base_valve @ self.sensor_model.R_valve_sensor
        # Contact wrench in valve axes from d and r̂ × e (see _wrench): constant maps.
        self._force_map = (-2.0 * self._k) * self.R_base_valve.T
        self._torque_map = (-2.0 * self._k * self._r_v) * self.R_base_valve.T
        self._sequence = 0
        self._settle()
        self.sensor_model.emit(self.t, *self._wrench())

    # With d = p − p_V and e = r_G x_tool − r_V r̂(α) the gaps are c_G± − c_V± = d ± e: every
    # sum over the two springs collapses (the ± cross terms cancel), halving the array work.

    def _pose_and_jacobian(self, q: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """``(R_base_tool, p_base_tool, J_tool)`` at ``q``, once per state (shared by
        :meth:`truth` and the next Newton step)."""
        cached = self._fk
        if cached is not None and cached[0] is q:
            return cached[1], cached[2], cached[3]
        pose, jac = self.robot.tool_pose_and_jacobian(q)
        R, p = pose.rotation, pose.translation
        self._fk = (q, R, p, jac)
        return R, p, jac

    # Newton steps of E(q, α) = Σ ½k|c_G± − c_V±|² + ½K_j|q_cmd − q|² (one per tick suffices).
    # With G = [J_v; r_G S] every q-block is one product Gᵀ [G | [d; −e] | [0; t̂]]:
    # Hess_qq = 2k GᵀG + K_j I, ∇_q E = 2k Gᵀ [d; −e] − K_j (q_cmd − q), Hess_qα = 2k r_V Gᵀ [0; t̂].

    def _newton_step(self, q: NDArray, alpha: float) -> tuple:
        """``(dq, dα, d, e, r̂, t̂)``: the Newton step at ``(q, α)`` under ``q_cmd``, with the
        gaps and valve directions at ``(q, α)``."""
        s = self.settings
        k, r_g, r_v = self._k, self._r_g, self._r_v
        A, W = self._A, self._W
        G = W[:, :7]
        R, p, jac = self._pose_and_jacobian(q)
        x_tool = R[:, 0]
        ca, sa = math.cos(alpha), math.sin(alpha)
        radial = ca * self._x_v + sa * self._y_v  # r̂(α), base frame
        tangent = ca * self._y_v - sa * self._x_v  # dr̂/dα
        d = p - self.p_base_valve
        e = r_g * x_tool - r_v * radial
        # d(x_tool)/dq = −S with S = [x]× J_ω (ω × x = −[x]× ω); G's lower half is r_G S.
        np.matmul(_skew(r_g * x_tool), jac[3:], out=W[3:, :7])
        W[:3, :7] = jac[:3]
        W[:3, 7] = d
        W[3:, 7] = -e
        W[3:, 8] = tangent  # W[:3, 8] stays 0
        Q = G.T @ W  # (7, 9): GᵀG | Gᵀ[d; −e] | Gᵀ[0; t̂]
        np.multiply(2.0 * k, Q[:, :7], out=A[:7, :7])
        A[:7, :7] += self._kj_eye
        # ∂²E/∂q∂α = −k Σ J±ᵀ (± r_V t̂) = 2 k r_G r_V Sᵀ t̂.
        h_qa = (2.0 * k * r_v) * Q[:, 8]
        A[:7, 7] = h_qa
        A[7, :7] = h_qa
        A[7, 7] = 2.0 * k * r_v * r_v + s.viscous_Nms / s.dt
        # ∂E/∂α = −k Σ (d ± e)·(± r_V t̂) = −2 k r_V e·t̂ (the spring torque about z_V).
        g_a = -2.0 * k * r_v * float(e @ tangent)
        # Coulomb: the bearing holds up to coulomb_Nm of the spring torque about z_V.
        r_a = g_a - max(-s.coulomb_Nm, min(s.coulomb_Nm, g_a))
        r_a += s.viscous_Nms * (alpha - self._alpha_prev) / s.dt
        # −∂E/∂q = K_j (q_cmd − q) − 2k (J_vᵀd − r_G Sᵀe).
        rhs = self._rhs
        rhs[:7] = self._kj * (self.q_cmd - q) - (2.0 * k) * Q[:, 7]
        rhs[7] = -r_a
        lu, piv, info = _dgetrf(A)  # LU of the Hessian (what np.linalg.solve factors)
        if info == 0:
            step, info = _dgetrs(lu, piv, rhs)
        if info != 0:
            step = np.linalg.solve(A, rhs)  # raises LinAlgError with numpy's message
        return step[:7], float(step[7]), d, e, radial, tangent

    def _settle(self) -> None:
        """Settle the arm and valve under the command ``q_cmd`` (the tick's Newton steps)."""
        q, alpha = self.q, self.alpha
        for _ in range(self.settings.newton_iterations):
            dq, da, d, e, radial, tangent = self._newton_step(q, alpha)
            q = q + dq
            alpha = alpha + da
        # d, e and r̂ at the new state to first order in the tiny step (saves an FK pass).
        Gdq = self._W[:, :7] @ dq
        self._d = d + Gdq[:3]
        self._e = e - Gdq[3:] - (self._r_v * da) * tangent
        self._radial = radial + da * tangent
        self.q, self.alpha = q, alpha

    def _wrench(self) -> tuple[NDArray, NDArray]:
        """Paper sign, {V}, once per tick: Σ f = −2k d, τ = r_V r̂ × (f+ − f−) = −2k r_V r̂ × e."""
        if self._contact_wrench is None:
            self._contact_wrench = (
                self._force_map @ self._d,
                self._torque_map @ _cross(self._radial, self._e),
            )
        return self._contact_wrench

    def tick(self) -> None:
        """Advance one ``dt``: settle the arm and valve under the latest command, sample."""
        self._q_prev = self.q.copy()
        self._alpha_prev = self.alpha
        self.t += self.dt
        self._settle()
        self._contact_wrench = None
        self.sensor_model.emit(self.t, *self._wrench())
        self._sequence += 1

    def joint_state(self) -> JointState:
        dq = (self.q - self._q_prev) / self.dt
        return JointState(self.t, self.q.copy(), dq, self._kj * (self.q_cmd - self.q))

    def wrench_sample(self) -> WrenchReading:
        return self.sensor_model.sample(self._sequence)

    def command(self, q_ref: ArrayLike, dq_ref: ArrayLike | None = None) -> None:
        """The joint references (rad); ``dq_ref`` is unused: the arm is quasi-static."""
        self.q_cmd = seven_finite(q_ref, "the joint reference must be 7 finite positions (rad)")

    def truth(self) -> PlantTruth:
        R, p, _ = self._pose_and_jacobian(self.q)  # the next tick's Newton step reuses it
        return truth_at(self, R, p, self._wrench(), self.alpha, self.q)

    @property
    def R_base_sensor(self) -> NDArray[np.float64]:
        """The sensor's nominal orientation (the valve frame); the true one is
        ``R_base_sensor_true``."""
        return self.R_base_valve.copy()


class SimArm(Arm):
    """The plant's arm as an :class:`hw.interfaces.Arm` (``sim``; made by the world, no
    options): ``write()`` moves the plant only while active (``servoing``, a plain flag for
    the per-tick test); ``read()`` works in every state."""

    simulated = True

    def __init__(self, plant: SpringPlant) -> None:
        self.plant = plant
        self.servoing = False

    def on_activate(self) -> None:
        self.servoing = True

    def on_deactivate(self) -> None:
        self.servoing = False

    def read(self) -> JointState:
        return self.plant.joint_state()

    def write(self, command: JointCommand) -> None:
        if self.servoing:
            self.plant.command(command.q, command.dq)


class SimWrenchSensor(WrenchSensor):
    """The plant's F/T sensor as a :class:`hw.interfaces.WrenchSensor` (made by the world, no
    options): ``read()`` returns new samples only while active (``streaming``)."""

    simulated = True

    def __init__(self, plant: SpringPlant, sample: Callable[[], WrenchReading] | None = None):
        self.plant = plant
        self._sample = plant.wrench_sample if sample is None else sample  # which sensor
        self.streaming = False
        self._last_sequence = -1
        self.stats = SensorStats()

    def on_activate(self) -> None:
        self.streaming = True

    def on_deactivate(self) -> None:
        self.streaming = False

    def read(self) -> WrenchReading | None:
        if not self.streaming:
            return None
        sample = self._sample()
        if sample.sequence == self._last_sequence:
            return None
        self._last_sequence = sample.sequence
        self.stats.received += 1
        return sample
