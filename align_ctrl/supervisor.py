"""Safety supervisor: decides, every tick, whether the loop may go on or must stop smoothly
(it answers None or the reason; once tripped it stays tripped, the first reason kept).

It stops on stale, invalid or saturated sensor data; a wrench above its limits; tilt or shift
beyond the allowed correction (the QP keeps them below: reaching it means something else moved
the arm); the estimator's alarm when the controller uses the estimate; repeated QP failures; a
joint near its limit; non-finite joint readings. Thresholds: :class:`SupervisorSettings`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from align_ctrl.signals import JointState, WrenchReading


@dataclass(frozen=True)
class SupervisorSettings:
    """Stop thresholds: ``[supervisor]`` of the schema (:mod:`align_ctrl.config`), angles in
    radians."""

    sensor_timeout_s: float
    invalid_samples_to_stop: int
    stop_on_saturation: bool
    max_force_N: float
    max_torque_Nm: float
    max_total_tilt_rad: float
    max_total_shift_m: float
    stop_on_estimator_alarm: bool
    qp_failures_to_stop: int
    joint_limit_margin_rad: float
    startup_grace_s: float


class Supervisor:
    """Per-tick safety checks; ``reason`` holds why it tripped (None while all is well).

    ``q_lower``, ``q_upper``: joint limits, rad (±inf: continuous); ``describe_status``: the
    sensor driver's ``status word → text``; ``estimate_in_use``: the controller acts on the
    estimate (else its alarm is only noted). ``notices``: ``(t, text)`` of what did not stop
    the run.
    """

    def __init__(
        self,
        settings: SupervisorSettings,
        q_lower: np.ndarray | None = None,
        q_upper: np.ndarray | None = None,
        describe_status=None,
        *,
        estimate_in_use: bool = True,
    ) -> None:
        self.settings = settings
        self.estimate_in_use = bool(estimate_in_use)
        self.stops_on_estimator_alarm = settings.stop_on_estimator_alarm and self.estimate_in_use
        self._alarm_ignored_because = "supervisor.stop_on_estimator_alarm is off"
        if not self.estimate_in_use:
            self._alarm_ignored_because = "the controller does not use the estimate"
        self.notices: list[tuple[float, str]] = []
        self._alarm_noted = False
        self._describe = describe_status or (lambda status: f"status 0x{status:08x}")
        margin = settings.joint_limit_margin_rad
        limits = [] if q_lower is None or q_upper is None else zip(q_lower, q_upper, strict=True)
        self._limited = [  # (joint index, low, high), rad, of the position-limited joints
            (i, float(low) + margin, float(high) - margin)
            for i, (low, high) in enumerate(limits)
            if math.isfinite(low) or math.isfinite(high)
        ]
        self.reason: str | None = None
        self.tripped_at: float | None = None
        self._t_first: float | None = None
        self._t_last_valid: float | None = None
        self._invalid_run = self._qp_fail_run = 0

    @property
    def tripped(self) -> bool:
        return self.reason is not None

    def trip(self, t: float, reason: str) -> str:
        """Stop for ``reason`` at ``t`` (s); the first reason is kept. Returns the reason."""
        if self.reason is None:
            self.reason, self.tripped_at = reason, t
        return self.reason

    def trip_after_completion(self, t: float, reason: str) -> str:
        """As :meth:`trip`, but replacing ``"completed"`` (a fault cut its stop short)."""
        if self.reason == "completed":
            self.reason, self.tripped_at = reason, t
        return self.trip(t, reason)

    def _trip_wrench(self, t: float, reason: str) -> str:
        """A wrench check's stop; on the first sample, a refusal to start, with the fix."""
        if self._t_last_valid is not None or self._t_first is None or t > self._t_first:
            return self.trip(t, reason)
        return self.trip(
            t,
            f"refused before servoing: {reason} at the first sample, with the grasp as it is."
            " The reaction torque grows with the misalignment (~K tan(tilt), K = 2 k r_G r_V):"
            " fix: re-grasp with the gripper closer to the valve axis, or use a sensor"
            " with a larger range (the Mini40's largest calibration, SI-80-4, has 4 N·m; an"
            " Axia80-M20 has 20 N·m) and set the supervisor's limits within it",
        )

    def check_inputs(self, state: JointState, reading: WrenchReading | None) -> str | None:
        """Before the controller runs: joint readings and sensor data."""
        if self.reason is not None:
            return self.reason
        s, t, q = self.settings, state.t, state.q
        if self._t_first is None:
            self._t_first = t
        if not math.isfinite(t) or not math.isfinite(float(q @ q)):
            return self.trip(t, "non-finite joint state from the arm")
        values = q.tolist()  # floats: 3 comparisons are cheaper than 3 array operations
        for i, low, high in self._limited:
            if not low <= values[i] <= high:
                margin = math.degrees(s.joint_limit_margin_rad)
                return self.trip(t, f"joint {i + 1} within {margin:.1f}° of its limit")
        if reading is not None and (reason := self._check_reading(t, reading)) is not None:
            return reason
        if t - self._t_first >= s.startup_grace_s:
            last = self._t_first if self._t_last_valid is None else self._t_last_valid
            if t - last > s.sensor_timeout_s:
                stale, limit = 1e3 * (t - last), 1e3 * s.sensor_timeout_s
                text = f"F/T data stale: no valid sample for {stale:.0f} ms (limit {limit:.0f} ms)"
                return self.trip(t, text)
        return None

    def _check_reading(self, t: float, reading: WrenchReading) -> str | None:
        s = self.settings
        if reading.saturated and s.stop_on_saturation:
            return self._trip_wrench(t, f"F/T sensor saturated ({self._describe(reading.status)})")
        if not reading.valid:
            self._invalid_run += 1
            if self._invalid_run >= s.invalid_samples_to_stop:
                n, status = self._invalid_run, self._describe(reading.status)
                return self.trip(t, f"F/T sensor reports errors on {n} samples in a row ({status})")
            return None
        self._invalid_run = 0
        fx, fy, fz, tx, ty, tz = reading.wrench_sensor.tolist()
        force = math.sqrt(fx * fx + fy * fy + fz * fz)
        torque = math.sqrt(tx * tx + ty * ty + tz * tz)
        if not (math.isfinite(force) and math.isfinite(torque)):
            return self.trip(t, "F/T sample not finite")
        if force > s.max_force_N:
            return self._trip_wrench(t, f"force {force:.1f} N above the limit {s.max_force_N} N")
        if torque > s.max_torque_Nm:
            limit = s.max_torque_Nm
            return self._trip_wrench(t, f"torque {torque:.2f} N·m above the limit {limit} N·m")
        self._t_last_valid = t
        return None

    def check_result(self, t: float, result) -> str | None:
        """After the tick ran (its :class:`align_ctrl.pipeline.TickHealth`)."""
        if self.reason is not None:
            return self.reason
        s, health = self.settings, result.health
        if health.qp_ok:
            self._qp_fail_run = 0
        else:
            self._qp_fail_run += 1
            if self._qp_fail_run >= s.qp_failures_to_stop:
                n, status = self._qp_fail_run, health.qp_status
                return self.trip(t, f"QP failed on {n} ticks in a row: {status}")
        if health.estimator_alarm:
            if self.stops_on_estimator_alarm:
                return self.trip(t, f"estimator alarm: {health.alarm_reason}")
            if not self._alarm_noted:
                self._alarm_noted = True
                why = self._alarm_ignored_because
                text = f"estimator alarm, not a stop ({why}): {health.alarm_reason}"
                self.notices.append((t, text))
        if health.total_tilt_rad > s.max_total_tilt_rad:
            tilt, tilt_max = math.degrees(health.total_tilt_rad), math.degrees(s.max_total_tilt_rad)
            return self.trip(t, f"tilt {tilt:.2f}° beyond the allowed {tilt_max:.2f}°")
        if health.total_shift_m > s.max_total_shift_m:
            shift, shift_max = 1e3 * health.total_shift_m, 1e3 * s.max_total_shift_m
            return self.trip(t, f"shift {shift:.1f} mm beyond the allowed {shift_max:.1f} mm")
        return None
