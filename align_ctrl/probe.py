"""The commissioning probe: its poses (small deliberate moves from the start), their joint
targets, and :class:`ProbeRun`, which runs them as the loop's tick and averages what the
sensor, the joints and their torques report at each (meaning: :mod:`align_ctrl.commissioning`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl.kinematics import Gen3Kinematics
from align_ctrl.pipeline import TickHealth
from align_ctrl.signals import JointCommand, JointState, WrenchReading
from align_ctrl.smoothing import RuckigSmoother


class CommissioningError(ValueError):
    """The probe's data cannot commission the sensing (the message names what and the fix)."""


@dataclass(frozen=True)
class ProbeSettings:
    """The probe: ``[commissioning]`` of the schema, angles in radians."""

    shift_m: float
    tilt_rad: float
    move_s: float
    settle_s: float
    hold_s: float
    preflight_settle_s: float
    preflight_hold_s: float
    free_tilt_rad: float
    free_turn_rad: float
    free_move_s: float
    frame_tolerance_rad: float
    stiffness_tolerance: float
    tool_mass_tolerance: float
    tool_com_tolerance_m: float
    joint_offset_tolerance_Nm: float


@dataclass(frozen=True)
class ProbePose:
    """One pose of a probe: ``kind`` "shift" or "tilt" (``axis`` 0..2 of the sensing frame),
    "joint" (``axis`` the joint's index 0..6), or "rest" (the start pose); ``sign`` ±1."""

    kind: str
    axis: int
    sign: int

    @property
    def name(self) -> str:
        if self.kind == "rest":
            return "rest"
        sign = "+" if self.sign > 0 else "-"
        if self.kind == "joint":
            return f"joint {self.axis + 1} {sign}"
        return f"{self.kind} {sign}{'xyz'[self.axis]}"


def probe_poses(tilt_axes: tuple[int, ...] = (0, 1)) -> list[ProbePose]:
    """± shifts along x, y, z, ± tilts about ``tilt_axes``, then rest; each pair is differenced,
    which cancels the wrench at rest, the bias and, to first order, a drift."""
    poses = [ProbePose("shift", a, s) for a in range(3) for s in (1, -1)]
    poses += [ProbePose("tilt", a, s) for a in tilt_axes for s in (1, -1)]
    return [*poses, ProbePose("rest", 0, 0)]


def preflight_poses(finger_line_sensing: NDArray) -> list[ProbePose]:
    """``run``'s pre-flight: ± shifts (the frame, a mirror, k) and ± a tilt about the one of x,
    y farther from the finger line (sensing frame; a tilt about it moves no spring), then rest."""
    d = np.asarray(finger_line_sensing, dtype=float)
    return probe_poses((0 if abs(d[0]) < abs(d[1]) else 1,))


def solve_ik(
    kinematics: Gen3Kinematics, q_start: NDArray, R_target: NDArray, p_target: NDArray
) -> NDArray[np.float64]:
    """Joints (rad) that put the tool at ``(R_target, p_target)`` (base), by Gauss–Newton from
    ``q_start`` (minimum joint motion); CommissioningError unless within 1e-9 m / rad."""
    q = np.array(q_start, dtype=float)
    for _ in range(30):
        pose, J = kinematics.tool_pose_and_jacobian(q)
        error = np.concatenate([p_target - pose.translation, pin.log3(R_target @ pose.rotation.T)])
        if float(np.max(np.abs(error))) < 1e-9:
            return q
        q = q + np.linalg.lstsq(J, error, rcond=None)[0]
    raise CommissioningError(
        "the probe's pose cannot be reached from the start joints (inverse kinematics did not"
        " converge). Fix: start the commissioning from a posture away from joint singularities"
    )


def grasp_targets(
    kinematics: Gen3Kinematics,
    q_start: NDArray,
    R_base_sensing: NDArray,
    settings: ProbeSettings,
    poses: list[ProbePose] | None = None,
) -> list[tuple[ProbePose, NDArray]]:
    """The grasp probe's joint targets (``poses``, default :func:`probe_poses`)."""
    start = kinematics.tool_pose(q_start)
    targets, q = [], np.array(q_start, dtype=float)
    for pose in probe_poses() if poses is None else poses:
        R, p = start.rotation.copy(), start.translation.copy()
        step = pose.sign * np.asarray(R_base_sensing, dtype=float)[:, pose.axis]
        if pose.kind == "shift":
            p += settings.shift_m * step
        elif pose.kind == "tilt":
            R = pin.exp3(settings.tilt_rad * step) @ R
        q = solve_ik(kinematics, q, R, p)
        targets.append((pose, q))
    return targets


def free_targets(
    kinematics: Gen3Kinematics, q_start: NDArray, settings: ProbeSettings
) -> list[tuple[ProbePose, NDArray]]:
    """The free probe's joint targets (a CommissioningError beyond a joint limit): rest, joint 6
    by ±``free_tilt``, joint 7 by ±``free_turn``, rest: gravity through three directions of the
    tool (joint 6's lever keeps its step small)."""
    rest, targets = ProbePose("rest", 0, 0), []
    for pose in [rest, *(ProbePose("joint", j, s) for j in (5, 6) for s in (1, -1)), rest]:
        q = np.array(q_start, dtype=float)
        if pose.kind == "joint":
            step = settings.free_turn_rad if pose.axis == 6 else settings.free_tilt_rad
            q[pose.axis] += pose.sign * step
        if np.any((q < kinematics.lower_limits) | (q > kinematics.upper_limits)):
            raise CommissioningError(
                f"the free probe's pose {pose.name!r} is beyond joint {pose.axis + 1}'s limit."
                " Fix: start from a posture with room on joints 5-7, or lower [commissioning]"
                " free_tilt_deg / free_turn_deg"
            )
        targets.append((pose, q))
    return targets


@dataclass
class _Hold:
    pose: ProbePose
    q_target: NDArray
    wrench_sum: NDArray = field(default_factory=lambda: np.zeros(6))
    wrench_sq: NDArray = field(default_factory=lambda: np.zeros(6))
    q_sum: NDArray = field(default_factory=lambda: np.zeros(7))
    tau_sum: NDArray = field(default_factory=lambda: np.zeros(7))
    samples: int = 0
    states: int = 0


@dataclass(frozen=True)
class ProbeTick:
    """One probe tick's result, as the loop reads it: references, health, no turn."""

    command: JointCommand
    health: TickHealth
    theta_rad: float = 0.0


class ProbeRun:
    """A probe as the loop's tick (an ``AlignmentPipeline``'s interface: a turn's supervisor and
    smooth stop): through ``targets`` by a quintic over ``move_s``, still ``settle_s`` at each,
    averaging over ``hold_s``. ``R_base_sensing``: sensor axes → base."""

    def __init__(
        self,
        kinematics: Gen3Kinematics,
        q_start: NDArray,
        R_base_sensing: NDArray,
        targets: list[tuple[ProbePose, NDArray]],
        move_s: float,
        settle_s: float,
        hold_s: float,
        smoother: RuckigSmoother,
    ) -> None:
        self.kinematics, self.move_s, self.settle_s = kinematics, move_s, settle_s
        self.R_base_sensing = np.array(R_base_sensing, dtype=float)
        self.q_start = np.array(q_start, dtype=float)
        start = kinematics.tool_pose(self.q_start)
        self.R0, self.p0 = start.rotation.copy(), start.translation.copy()
        self.holds = [_Hold(pose, np.array(q, dtype=float)) for pose, q in targets]
        self.segment_s = move_s + settle_s + hold_s
        self.duration_s = len(self.holds) * self.segment_s
        self._t0: float | None = None
        self._q_ref, self._dq_ref = self.q_start.copy(), np.zeros(7)
        self._smoother, self._stopping = smoother, False

    uses_estimate = False  # a probe runs no estimator: no estimator alarm can stop it

    def update(self, state: JointState, reading: WrenchReading | None) -> ProbeTick:
        """The references of this tick; a sample taken in a hold window is averaged."""
        if self._t0 is None:
            self._t0 = state.t
        t = state.t - self._t0
        index = min(int(t / self.segment_s), len(self.holds) - 1)
        hold = self.holds[index]
        q_from = self.q_start if index == 0 else self.holds[index - 1].q_target
        local = t - index * self.segment_s
        u = min(max(local / self.move_s, 0.0), 1.0)
        blend = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)  # quintic: rest to rest
        rate = 30.0 * u * u * (1.0 - u) ** 2 / self.move_s
        self._q_ref = q_from + blend * (hold.q_target - q_from)
        self._dq_ref = rate * (hold.q_target - q_from)
        if local >= self.move_s + self.settle_s:
            hold.q_sum += state.q
            hold.tau_sum += state.tau
            hold.states += 1
            if reading is not None and reading.valid:
                hold.wrench_sum += reading.wrench_sensor
                hold.wrench_sq += reading.wrench_sensor**2
                hold.samples += 1
        pose = self.kinematics.tool_pose(state.q)
        # As the QP's diagnostics count them: gripper-axis tilt and tool shift from the start.
        cos_tilt = float(pose.rotation[:, 2] @ self.R0[:, 2])
        tilt = math.acos(min(max(cos_tilt, -1.0), 1.0))
        shift = float(np.linalg.norm(pose.translation - self.p0))
        command = JointCommand(t=state.t, q=self._q_ref.copy(), dq=self._dq_ref.copy())
        return ProbeTick(command, TickHealth(True, "probe", False, "", tilt, shift))

    def stop_step(self, t: float) -> JointCommand:
        """A smooth stop from the probe's reference (Ruckig, jerk-limited)."""
        if not self._stopping:
            self._stopping = True
            self._smoother.reset(self._q_ref, self._dq_ref)
        q_ref, dq_ref, _ = self._smoother.stop_step()
        return JointCommand(t=t, q=q_ref, dq=dq_ref)

    @property
    def stopped(self) -> bool:
        return self._smoother.is_stopped if self._stopping else not np.any(self._dq_ref)

    def close(self) -> None:
        """Nothing outside this process (the loop's interface)."""

    def measurements(self) -> list[dict[str, Any]]:
        """Per pose: the mean wrench (sensing frame), its standard error, the mean joints."""
        rows = []
        for hold in self.holds:
            if hold.samples < 2 or hold.states < 1:
                raise CommissioningError(
                    f"the probe's pose {hold.pose.name!r} got {hold.samples} valid samples in"
                    " its hold window. Fix: check the sensor's stream, or raise"
                    " [commissioning] hold_s"
                )
            mean = hold.wrench_sum / hold.samples
            var = np.maximum(hold.wrench_sq / hold.samples - mean**2, 0.0)
            row = {"pose": hold.pose, "wrench_sensing": mean, "samples": hold.samples}
            row["wrench_std_error"] = np.sqrt(var / hold.samples)
            row["q"], row["tau"] = hold.q_sum / hold.states, hold.tau_sum / hold.states
            rows.append(row)
        return rows
