"""Simulated run files: a valve turn recorded from the two-spring contact model
(:func:`simulate_run`), or from a closed-loop run on the simulated world (:class:`RunFileRecorder`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from align_ctrl.configure import robot_kinematics
from align_ctrl.model import ValveContact, gripper_frame
from align_ctrl.observers import LoopObserver
from align_ctrl.runfile import MIN_ROWS
from align_ctrl.runfile_format import GROUPS, RunRecord

# A guard against typos in turns / rate (more samples: about 1 GB of text), not a physical limit.
MAX_SAMPLES = 5_000_000
RIPPLE_HZ = 0.23  # the frequency of simulate_run's speed ripple


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviation of white Gaussian F/T noise per axis of {V}: N and N·m (>= 0)."""

    force_std_N: tuple[float, float, float]
    torque_std_Nm: tuple[float, float, float]

    def scaled(self, factor: float) -> SensorNoise:
        """The same noise with every standard deviation multiplied by ``factor`` (>= 0)."""
        if not (math.isfinite(factor) and factor >= 0.0):
            raise ValueError(f"noise scale must be a finite number >= 0; got {factor!r}")
        return SensorNoise(
            tuple(factor * v for v in self.force_std_N),
            tuple(factor * v for v in self.torque_std_Nm),
        )


# Twice the rated SI-20-1 resolution (1/200 N Fx,Fy; 1/100 N Fz; 1/8000 N·m torques): the
# top of the 1.2-2.2x the resolution that a Mini40 held still showed in a published noise test.
MINI40_SI_20_1_NOISE = SensorNoise(
    force_std_N=(2 / 200, 2 / 200, 2 / 100), torque_std_Nm=(2 / 8000, 2 / 8000, 2 / 8000)
)


def _three(name: str, value) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be three finite numbers (x, y, z in {{V}}); got {value!r}")
    return arr


def _valve_angle(t: NDArray[np.float64], speed: float, ripple: float) -> NDArray[np.float64]:
    """∫ speed (1 + ripple sin(2π RIPPLE_HZ t)) dt from 0, rad."""
    omega = 2.0 * math.pi * RIPPLE_HZ
    return speed * (t + ripple * (1.0 - np.cos(omega * t)) / omega)


def _duration(angle: float, speed: float, ripple: float) -> float:
    """Time at which the valve has turned ``angle`` rad (bisection; the angle is monotonic)."""
    lo, hi = 0.0, angle / (speed * (1.0 - ripple))
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _valve_angle(np.array(mid), speed, ripple) < angle:
            lo = mid
        else:
            hi = mid
    return hi


def simulate_run(
    n1: float,
    n2: float,
    turns: float = 3.0,
    speed_rad_s: float = 2.0 * math.pi / 10.0,
    rate_hz: float = 500.0,
    noise: SensorNoise | None = MINI40_SI_20_1_NOISE,
    seed: int = 0,
    *,
    model: ValveContact,
    theta0: float = 0.0,
    force_bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
    torque_bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
    z_noise_rad: float = 0.0,
    speed_ripple: float = 0.0,
    sign: float = 1.0,
) -> RunRecord:
    """A valve turn of the contact ``model`` (the truth) at misalignment (n1, n2) of eq. (2):
    the gripper reads θ = θ*(α) (θ0 at t = 0), the F/T under the valve the model wrench plus
    bias (N, N·m in {V}) and ``noise`` (None: noiseless), the robot the constant z_G of eq. (2)
    with ``z_noise_rad`` of angular noise. ``turns`` of the valve, signed; the mean speed
    |dα/dt| is ``speed_rad_s``, modulated as ω (1 + ``speed_ripple`` sin 2π ``RIPPLE_HZ`` t).
    ``sign``: how the sensor signs its samples (:func:`align_ctrl.sensing.reading_sign`;
    1: the contact model's wrench on the gripper)."""
    if not isinstance(model, ValveContact):
        raise TypeError(f"model must be a ValveContact; got {type(model).__name__}")
    for name, value, ok, wanted in (
        ("n1", n1, True, "finite"),
        ("n2", n2, True, "finite"),
        ("theta0", theta0, True, "finite"),
        ("turns", turns, turns != 0.0, "nonzero (its sign is the direction of rotation)"),
        ("speed_rad_s", speed_rad_s, speed_rad_s > 0.0, "a finite number > 0"),
        ("rate_hz", rate_hz, rate_hz > 0.0, "a finite number > 0"),
        ("z_noise_rad", z_noise_rad, z_noise_rad >= 0.0, "a finite number >= 0"),
        ("speed_ripple", speed_ripple, 0.0 <= speed_ripple < 1.0, "in [0, 1)"),
    ):
        if not (ok and math.isfinite(value)):
            raise ValueError(f"{name} must be {wanted}; got {value!r}")
    if sign not in (1.0, -1.0):
        raise ValueError(f"sign must be +1 or -1; got {sign!r}")
    biases = _three("force_bias", force_bias), _three("torque_bias", torque_bias)

    direction = 1.0 if turns > 0 else -1.0
    duration = _duration(abs(turns) * 2.0 * math.pi, speed_rad_s, speed_ripple)
    samples = round(duration * rate_hz) + 1
    if samples > MAX_SAMPLES:
        raise ValueError(
            f"{samples} samples (turns {turns}, speed {speed_rad_s} rad/s, rate {rate_hz} Hz)"
            f" exceed {MAX_SAMPLES}; lower the rate or the number of turns"
        )
    if samples < MIN_ROWS:
        raise ValueError(f"only {samples} samples: raise rate_hz or turns")
    t = np.arange(samples) / rate_hz

    # Valve angle at t = 0 such that the gripper reads θ0.
    alpha0 = float(model.alpha_for_theta(theta0, n1, n2))
    alpha = alpha0 + direction * _valve_angle(t, speed_rad_s, speed_ripple)
    theta = model.theta_star(alpha, n1, n2)
    force, tau = model.wrench(alpha, n1, n2)

    rng = np.random.default_rng(seed)
    if noise is not None:
        force = force + rng.normal(size=force.shape) * np.asarray(noise.force_std_N)
        tau = tau + rng.normal(size=tau.shape) * np.asarray(noise.torque_std_Nm)
    z = np.broadcast_to(gripper_frame(n1, n2)[:, 2], (samples, 3)).copy()
    if z_noise_rad > 0.0:
        z += z_noise_rad * rng.normal(size=z.shape)
        z /= np.linalg.norm(z, axis=1, keepdims=True)

    comments = (
        "simulated by sim.runfile.simulate_run (two-spring contact model, paper Sec. II)",
        f"truth: n1={float(n1)!r}, n2={float(n2)!r}, turns={float(turns)!r},"
        f" speed_rad_s={float(speed_rad_s)!r}, rate_hz={float(rate_hz)!r}, seed={int(seed)}",
        f"model: k={model.k!r}, r_gripper={model.r_gripper!r}, r_valve={model.r_valve!r},"
        f" offset={list(model.offset)!r}",
    )
    return RunRecord(t, theta, sign * force + biases[0], sign * tau + biases[1], z, comments)


class RunFileRecorder(LoopObserver):
    """Records a closed-loop run as a run file (``align-ctrl sim --run-file``): every control
    tick (not the smooth stop: a run file is one contact phase) with the columns of all three
    sensing sources, so one recording can be analysed as any of them: ``q1..q7``,
    ``tau1..tau7`` (``[world.joint_torque]``), the wrist F/T ``wfx..wtz`` (untared, moments
    about the flange) and the valve F/T ``fx..tz`` with ``theta`` and ``zg`` through the
    controller's kinematics and believed mounting, as the pipeline computes them.

    Ticks where θ did not advance in either frame are left out (θ must be strictly monotonic)
    and counted in the comments, which also carry the truth as JSON after ``truth:``:
    ``n_sensing`` = x, y of ``R_base_sensingᵀ R_base_valve (n1, n2, 0)``, the sensing frame
    being the controller's tool frame at the first row."""

    name = "run file"

    def __init__(self, world, config) -> None:
        from align_ctrl.build import belief_R_base_sensor

        plant = world.plant
        if not hasattr(plant, "start_wrist_sensor"):
            raise ValueError(
                f"--run-file records the wrist F/T and the joint torques, which the {world.name}"
                " world does not have. Fix: --world mujoco"
            )
        plant.start_wrist_sensor()  # its own noise stream: the other sensors are unchanged
        self.plant, self.config = plant, config
        self.kinematics = robot_kinematics(config)
        self.R_base_valve_sensor = belief_R_base_sensor(config, world.R_base_sensor_nominal)
        self.R_base_sensing: NDArray | None = None
        self._direction = 1.0 if config.controller.turn_rate_rad_s > 0 else -1.0
        self._rows: list[list[float]] = []
        self._last: tuple[float, float] | None = None
        self._theta = [0.0, 0.0]  # θ unwrapped in the valve and the sensing frame
        self._raw: list[float | None] = [None, None]  # the previous angles, wrapped
        self.skipped = 0

    def _angles(self, R_tool: NDArray) -> tuple[float, float]:
        from align_ctrl.pipeline import gripper_angle

        for i, R in enumerate((self.R_base_valve_sensor, self.R_base_sensing)):
            angle = gripper_angle(R, R_tool)
            if self._raw[i] is None:
                self._theta[i] = angle
            else:
                self._theta[i] += math.remainder(angle - self._raw[i], 2.0 * math.pi)
            self._raw[i] = angle
        return self._theta[0], self._theta[1]

    def on_tick(self, record) -> None:
        if record.state is None or record.result is None or record.stopping:
            return
        state, plant = record.state, self.plant
        R_tool = self.kinematics.tool_pose(state.q).rotation
        if self.R_base_sensing is None:
            self.R_base_sensing = R_tool.copy()
        theta_valve, theta_sensing = self._angles(R_tool)
        if self._last is not None and not (
            self._direction * (theta_valve - self._last[0]) > 0.0
            and self._direction * (theta_sensing - self._last[1]) > 0.0
        ):
            self.skipped += 1
            return
        self._last = (theta_valve, theta_sensing)
        z = self.R_base_valve_sensor.T @ R_tool[:, 2]
        valve = plant.wrench_sample().wrench_sensor
        wrist = plant.wrist_sample().wrench_sensor
        n = plant.truth().n
        n3 = self.R_base_sensing.T @ (plant.R_base_valve @ np.array([n[0], n[1], 0.0]))
        # The columns in the order of GROUPS after t and theta, then the truth: n in {V} and
        # in the sensing frame (record() cuts them there).
        row = [state.t, theta_valve, *valve, *z, *state.q, *state.tau, *wrist, *n, *n3[:2]]
        self._rows.append(row)

    def record(self) -> RunRecord:
        import json

        if len(self._rows) < MIN_ROWS:
            raise ValueError(
                f"the run recorded {len(self._rows)} control ticks; a run file needs at least"
                f" {MIN_ROWS}"
            )
        table = np.array(self._rows)
        n_valve, n_sensing = table[:, -4:-2], table[:, -2:]
        w, c = self.config.world, self.config
        truth = {
            "world.misalignment_deg": w.misalignment_deg,
            "world.misalignment_direction_deg": w.misalignment_direction_deg,
            "n_world": list(w.misalignment),
            "n_valve": n_valve.mean(axis=0).tolist(),
            "n_valve_std": n_valve.std(axis=0).tolist(),
            "n_sensing": n_sensing.mean(axis=0).tolist(),
            "n_sensing_std": n_sensing.std(axis=0).tolist(),
            "R_base_sensing": self.R_base_sensing.tolist(),
            "R_base_valve": self.plant.R_base_valve.tolist(),
            "R_base_valve_sensor": self.R_base_valve_sensor.tolist(),
        }
        comments = (
            f"recorded by align-ctrl sim --run-file ({w.engine} world), controller.mode ="
            f" {c.controller.mode}, sensing.source = {c.sensing.source} (the controller's);"
            " columns of every source: valve (theta, fx..tz, zg in the valve sensor frame),"
            " wrist (q1..q7, wfx..wtz), joints (q1..q7, tau1..tau7)",
            f"rows: {table.shape[0]} control ticks; {self.skipped} left out where theta did not"
            " advance",
            "truth: n of eq. (2) (z_G ∝ (n1, n2, 1) in {V}); n_sensing: (n1, n2, 0) of {V} in"
            " the sensing frame (the controller's tool frame at the first row), its x, y",
            "truth: " + json.dumps(truth),
        )
        arrays, at = {}, 2
        for name, columns in GROUPS.items():
            arrays[name], at = table[:, at : at + len(columns)], at + len(columns)
        return RunRecord(t=table[:, 0], theta=table[:, 1], comments=comments, **arrays)
