"""The control loop: faults end in a smooth stop with their reason; nothing escapes the loop.

Each run is the sim closed loop in lockstep (deterministic), with one piece made to fail at
a known tick. "Smooth" is checked on what the arm was sent: per tick the reference velocity
changes by at most a_max·dt and the acceleration by at most j_max·dt (Ruckig's limits), the
positions never jump, and the stop ends at rest.
"""

import math

import numpy as np
import pytest

from align_ctrl.supervisor import SupervisorSettings
from align_ctrl.loop import RunnerSettings, run_control_loop
from sim.closed_loop import Scenario, build_pipeline, build_plant
from sim.plant import SimArm, SimWrenchSensor

A_MAX, J_MAX, DT = 2.0, 20.0, 0.001


class RecordingArm(SimArm):
    def __init__(self, plant, fail_read_at=None):
        super().__init__(plant)
        self.sent = []
        self.reads = 0
        self.fail_read_at = fail_read_at

    def read(self):
        self.reads += 1
        if self.fail_read_at is not None and self.reads >= self.fail_read_at:
            raise ConnectionError("UDP feedback timeout")
        return super().read()

    def write(self, command):
        self.sent.append((command.q.copy(), command.dq.copy()))
        super().write(command)


class FaultySensor(SimWrenchSensor):
    """The plant's sensor, silent or raising from a given read on."""

    def __init__(self, plant, silent_from=None, raise_from=None, interrupt_at=None):
        super().__init__(plant)
        self.reads = 0
        self.silent_from, self.raise_from, self.interrupt_at = silent_from, raise_from, interrupt_at

    def read(self):
        self.reads += 1
        if self.interrupt_at is not None and self.reads == self.interrupt_at:
            raise KeyboardInterrupt
        if self.raise_from is not None and self.reads >= self.raise_from:
            raise OSError("socket closed")
        if self.silent_from is not None and self.reads >= self.silent_from:
            return None
        return super().read()


def _loop(seconds=1.5, arm_kw=None, sensor_kw=None, pipeline_hook=None, supervisor=None):
    plant = build_plant(Scenario())
    arm = RecordingArm(plant, **(arm_kw or {}))
    sensor = FaultySensor(plant, **(sensor_kw or {}))
    pipeline = build_pipeline(Scenario(), plant, plant.joint_state().q)
    if pipeline_hook is not None:
        pipeline_hook(pipeline)
    from align_ctrl.supervisor import Supervisor

    sup = Supervisor(supervisor, pipeline.kinematics.lower_limits, pipeline.kinematics.upper_limits)
    arm.start_servoing()
    sensor.start()
    result = run_control_loop(
        arm,
        sensor,
        pipeline,
        sup,
        duration_s=seconds,
        settings=RunnerSettings(freeze_gc=False),
        world_step=plant.tick,
    )
    return result, arm, plant


def _assert_smooth_to_rest(sent):
    q = np.array([s[0] for s in sent])
    dq = np.array([s[1] for s in sent])
    assert np.max(np.abs(dq[-1])) < 1e-6  # ended at rest
    if len(sent) < 3:
        return
    ddq = np.diff(dq, axis=0) / DT
    tol = 1e-6
    assert np.max(np.abs(ddq)) <= A_MAX * (1 + tol) + tol  # velocity: no step beyond a_max·dt
    assert np.max(np.abs(np.diff(ddq, axis=0))) / DT <= J_MAX * (1 + 1e-3) + 1e-3
    # positions integrate the velocities: no jump (|Δq| ≤ v_max·dt with v_max ≤ 1.4 rad/s).
    assert np.max(np.abs(np.diff(q, axis=0))) <= 1.4 * DT
    assert np.max(np.abs(dq[-1])) < 1e-6  # ended at rest


def test_completed_run_stops_smoothly_with_no_reason():
    result, arm, _ = _loop(seconds=1.0)
    assert result.stop_reason is None
    assert result.control_ticks == 1000
    assert result.stop_ticks > 100  # it was turning at 0.63 rad/s: the stop takes a while
    assert not arm.servoing
    _assert_smooth_to_rest(arm.sent)


@pytest.mark.parametrize(
    ("kwargs", "needle", "fault_tick"),
    [
        ({"sensor_kw": {"silent_from": 700}}, "F/T data stale", 750),
        ({"sensor_kw": {"raise_from": 700}}, "sensor read failed: OSError: socket closed", 699),
        ({"arm_kw": {"fail_read_at": 700}}, "arm read failed: ConnectionError", 699),
    ],
)
def test_driver_faults_end_in_a_smooth_stop_with_their_reason(kwargs, needle, fault_tick):
    result, arm, _ = _loop(**kwargs)
    assert result.stop_reason.startswith(needle)
    assert abs(result.control_ticks - fault_tick) <= 2
    _assert_smooth_to_rest(arm.sent)
    assert not arm.servoing


def test_a_controller_exception_is_caught_and_stops_smoothly():
    def break_it(pipeline):
        original, calls = pipeline.decide, [0]

        def decide(*args):
            calls[0] += 1
            if calls[0] == 500:
                raise ZeroDivisionError("bug in a task")
            return original(*args)

        pipeline.decide = decide

    result, arm, _ = _loop(pipeline_hook=break_it)
    assert result.stop_reason == "loop exception: ZeroDivisionError: bug in a task"
    _assert_smooth_to_rest(arm.sent)


def test_ctrl_c_stops_smoothly():
    result, arm, _ = _loop(sensor_kw={"interrupt_at": 600})
    assert result.stop_reason == "interrupted (Ctrl-C)"
    _assert_smooth_to_rest(arm.sent)


def test_supervisor_limit_stops_the_real_loop():
    # A force limit below the ~4.5 N of the 5 mm offset (the compliant arm yields; rigid it
    # would be 2 k p_G = 100 N): stops on the first valid sample.
    result, arm, _ = _loop(supervisor=SupervisorSettings(max_force_N=3.0))
    assert result.stop_reason.startswith("force ")
    assert result.control_ticks <= 2
    _assert_smooth_to_rest(arm.sent)


def test_real_time_mode_keeps_absolute_deadlines_and_reports_timing():
    result, arm, _ = _loop(seconds=0.3)
    plant = build_plant(Scenario())
    arm = SimArm(plant)
    sensor = SimWrenchSensor(plant)
    pipeline = build_pipeline(Scenario(), plant, plant.joint_state().q)
    from align_ctrl.supervisor import Supervisor

    arm.start_servoing()
    sensor.start()
    settings = RunnerSettings(realtime=True, sched_fifo_priority=None)
    import time

    t0 = time.monotonic()
    result = run_control_loop(
        arm, sensor, pipeline, Supervisor(), 0.2, settings, world_step=plant.tick
    )
    wall = time.monotonic() - t0
    assert result.stop_reason is None
    assert result.lateness_s.shape == (result.ticks,)
    assert np.all(result.lateness_s >= 0)
    # Absolute deadlines: ticks + skipped deadlines = elapsed periods (never a burst).
    assert result.ticks + result.skipped_deadlines <= math.ceil(wall / DT) + 1
    summary = result.timing_summary()
    assert set(summary["lateness"]) == {"median_us", "p99_us", "max_us"}
    assert "sched_fifo" in result.realtime


def test_bad_runner_settings_name_the_field():
    with pytest.raises(ValueError, match="rate_hz"):
        RunnerSettings(rate_hz=0)
    with pytest.raises(ValueError, match="spin_s"):
        RunnerSettings(spin_s=0.01)


def test_a_trip_after_the_controller_ran_does_not_step_ruckig_twice():
    # The supervisor's post-controller checks (QP failures, tilt limit, estimator alarm) trip
    # on a tick whose references Ruckig already produced: those go out, the stop starts next.
    def trip_later(pipeline):
        from align_ctrl.supervisor import Supervisor

        original = Supervisor.check_result
        calls = [0]

        def check_result(self, t, result):
            calls[0] += 1
            if calls[0] == 600:
                return self.trip(t, "QP failed on 3 ticks in a row (injected)")
            return original(self, t, result)

        Supervisor.check_result = check_result
        pipeline._restore = lambda: setattr(Supervisor, "check_result", original)

    holder = {}

    def hook(pipeline):
        trip_later(pipeline)
        holder["p"] = pipeline

    try:
        result, arm, _ = _loop(pipeline_hook=hook)
    finally:
        holder["p"]._restore()
    assert result.stop_reason == "QP failed on 3 ticks in a row (injected)"
    _assert_smooth_to_rest(arm.sent)


def test_a_broken_world_step_stops_smoothly_instead_of_escaping():
    plant = build_plant(Scenario())
    arm, sensor = RecordingArm(plant), SimWrenchSensor(plant)
    pipeline = build_pipeline(Scenario(), plant, plant.joint_state().q)
    from align_ctrl.supervisor import Supervisor

    ticks = [0]

    def world_step():
        ticks[0] += 1
        if ticks[0] == 400:
            raise OSError("emulator socket closed")
        plant.tick()

    arm.start_servoing()
    sensor.start()
    result = run_control_loop(
        arm, sensor, pipeline, Supervisor(), 1.0, RunnerSettings(freeze_gc=False), world_step
    )
    assert result.stop_reason == "world step failed: OSError: emulator socket closed"
    _assert_smooth_to_rest(arm.sent)


class FaultingArm(RecordingArm):
    """A driver that loses its link at a given read: freezes its state and, if ``flags``,
    says so through ``faulted`` / ``fault_reason`` (as hw.kortex does)."""

    def __init__(self, plant, fault_at, flags):
        super().__init__(plant)
        self.fault_at, self.flags = fault_at, flags
        self.faulted, self.fault_reason, self._frozen = False, "", None

    def read(self):
        state = super().read()  # counts the read
        if self.reads < self.fault_at:
            return state
        if self.flags:
            self.faulted, self.fault_reason = True, "5 Refresh timeouts in a row"
        if self._frozen is None:
            self._frozen = state
        return self._frozen


@pytest.mark.parametrize("flags_fault", [True, False])
def test_an_arm_that_loses_its_link_is_stopped(flags_fault):
    # With the fault flag: stop at once. Without it (a driver that only freezes its state):
    # stop once the state has not moved for the sensor timeout, counted in loop ticks.
    plant = build_plant(Scenario())
    arm = FaultingArm(plant, fault_at=500, flags=flags_fault)
    sensor = SimWrenchSensor(plant)
    pipeline = build_pipeline(Scenario(), plant, plant.joint_state().q)
    from align_ctrl.supervisor import Supervisor

    arm.start_servoing()
    sensor.start()
    result = run_control_loop(
        arm, sensor, pipeline, Supervisor(), 1.5, RunnerSettings(freeze_gc=False), plant.tick
    )
    if flags_fault:
        assert result.stop_reason == "arm fault: 5 Refresh timeouts in a row"
        assert result.control_ticks == 499
    else:
        assert result.stop_reason.startswith("arm feedback stale")
        assert 540 <= result.control_ticks <= 560  # 50 ms of 1 ms ticks after the freeze
    _assert_smooth_to_rest(arm.sent)
