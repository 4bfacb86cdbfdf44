"""Put drivers, plant and controller together from an :class:`AlignConfig` (wiring only).

The one place that knows every driver: the sim arm/sensor on the spring-model plant, the
Net F/T drivers (with their device emulators when ``hardware.emulate_sensor`` is set: the
plant's F/T samples then travel over loopback UDP or a python-can virtual bus, byte for
byte as from the real box) and the Kortex arm.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from align_ctrl.config import AlignConfig
from align_ctrl.pipeline import AlignmentPipeline, PipelineSettings
from align_ctrl.supervisor import Supervisor
from hw.interfaces import Arm, DriverError, WrenchSensor, create_arm, create_wrench_sensor


@dataclass
class Devices:
    """The drivers of one run, the simulated world (if any) and how to release them."""

    arm: Arm
    sensor: WrenchSensor
    R_base_sensor: np.ndarray
    world_step: Callable[[], None] | None = None
    plant: Any = None  # sim.plant.SpringPlant when the arm is simulated
    closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        for close in reversed(self.closers):
            with contextlib.suppress(Exception):
                close()
        self.closers.clear()


def _sim_scenario(options: dict[str, Any]):
    from sim.closed_loop import Scenario

    known = set(Scenario.__dataclass_fields__) - {"turns"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise DriverError(
            f"hardware.arm_options {unknown} are not options of the sim arm; known: "
            f"{', '.join(sorted(known))}"
        )
    values = dict(options)
    for key in ("offset_m", "torque_bias_Nm", "sensor_gain"):
        if key in values:
            values[key] = tuple(values[key])
    return Scenario(**values)


def _emulated_sensor(config: AlignConfig, plant, options: dict[str, Any]):
    """(driver, per-tick hook, close) with the plant's sensor behind a device emulator."""
    from sim.emulated import can_emulated_sensor, udp_emulated_sensor

    factories = {"netft-udp": udp_emulated_sensor, "netft-can": can_emulated_sensor}
    return factories[config.hardware.sensor](driver_options=options)(plant)


def open_devices(config: AlignConfig, seed: int | None = None) -> Devices:
    """Create the configured drivers (nothing is started). Raises DriverError/ValueError
    with the field to fix when a driver cannot be created."""
    hw = config.hardware
    closers: list[Callable[[], None]] = []
    plant = None
    world_step = None
    if hw.arm == "sim":
        from sim.closed_loop import build_plant
        from sim.plant import SimArm, SimWrenchSensor

        scenario = _sim_scenario(hw.arm_options)
        if seed is not None:
            scenario = type(scenario)(**{**vars(scenario), "seed": seed})
        plant = build_plant(scenario, dt=1.0 / config.runner.rate_hz)  # one plant step a tick
        arm: Arm = SimArm(plant)
        hooks: list[Callable[[], None]] = [plant.tick]
        if hw.sensor == "sim":
            sensor: WrenchSensor = SimWrenchSensor(plant)
        elif hw.emulate_sensor:
            sensor, hook, close = _emulated_sensor(config, plant, dict(hw.sensor_options))
            hooks.append(hook)
            closers.append(close)
        else:
            sensor = create_wrench_sensor(hw.sensor, **hw.sensor_options)

        def world_step() -> None:
            for hook in hooks:
                hook()

    else:
        if hw.sensor == "sim":
            raise DriverError(
                "hardware.sensor = 'sim' needs hardware.arm = 'sim' (the simulated sensor "
                "measures the simulated valve). Fix: name the real sensor's driver."
            )
        arm = create_arm(hw.arm, **hw.arm_options)
        sensor = create_wrench_sensor(hw.sensor, **hw.sensor_options)
    closers.append(sensor.close)
    closers.append(arm.close)
    if hw.sensor_rpy_deg is not None:
        R_base_sensor = pin.rpy.rpyToMatrix(*(math.radians(v) for v in hw.sensor_rpy_deg))
    else:
        R_base_sensor = plant.R_base_sensor
    return Devices(arm, sensor, np.array(R_base_sensor), world_step, plant, closers)


def build_pipeline(
    config: AlignConfig, R_base_sensor: np.ndarray, q_start: np.ndarray, mode: str
) -> AlignmentPipeline:
    """The controller the configuration describes, starting at ``q_start`` (rad)."""
    sm = config.smoothing
    return AlignmentPipeline(
        config.robot.kinematics(),
        config.contact.to_model(),
        R_base_sensor,
        q_start,
        PipelineSettings(
            mode=mode,
            dt=1.0 / config.runner.rate_hz,
            velocity_fraction=sm.velocity_fraction,
            max_acceleration=sm.max_acceleration_rad_s2,
            max_jerk=sm.max_jerk_rad_s3,
        ),
        config.controller.to_settings(),
        config.loop_estimator_settings(),
    )


def runner_settings(config: AlignConfig, realtime: bool = True, **overrides: Any):
    """:class:`hw.runner.RunnerSettings` from ``[runner]`` (``overrides``: fields to replace)."""
    from hw.runner import RunnerSettings

    rc = config.runner
    values = {
        "rate_hz": rc.rate_hz,
        "realtime": realtime,
        "spin_s": rc.spin_s,
        "sched_fifo_priority": rc.sched_fifo_priority,
        "cpu": rc.cpu,
        "freeze_gc": rc.freeze_gc,
        "max_stop_s": rc.max_stop_s,
    }
    return RunnerSettings(**{**values, **overrides})


def prepare_loop(
    config: AlignConfig, devices: Devices, mode: str = "estimator"
) -> tuple[AlignmentPipeline, Supervisor]:
    """Start the sensor stream and build the controller and its supervisor from the arm's
    current joints (nothing moves: servoing is the caller's next step)."""
    devices.sensor.start()
    q_start = devices.arm.read().q
    pipeline = build_pipeline(config, devices.R_base_sensor, q_start, mode)
    return pipeline, build_supervisor(config, pipeline, devices.sensor)


def build_supervisor(config: AlignConfig, pipeline: AlignmentPipeline, sensor) -> Supervisor:
    kin = pipeline.kinematics
    return Supervisor(
        config.supervisor.to_settings(),
        kin.lower_limits,
        kin.upper_limits,
        getattr(sensor, "describe", None),
    )
