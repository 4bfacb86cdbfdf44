"""Put drivers, plant and controller together from an :class:`AlignConfig` (wiring only).

The one place that knows every driver: the sim arm/sensor on the spring-model plant, the
Net F/T drivers (with their device emulators when ``hardware.emulate_sensor`` is set: the
plant's F/T samples then travel over loopback UDP or a python-can virtual bus, byte for
byte as from the real box) and the Kortex arm.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from align_ctrl.build import belief_R_base_sensor, build_pipeline, build_supervisor
from align_ctrl.config import AlignConfig
from align_ctrl.pipeline import AlignmentPipeline
from align_ctrl.supervisor import Supervisor
from hw.interfaces import Arm, DriverError, WrenchSensor, create_arm, create_wrench_sensor


@dataclass
class Devices:
    """The drivers of one run, the simulated world (if any) and how to release them."""

    arm: Arm
    sensor: WrenchSensor
    R_base_sensor: np.ndarray
    world_step: Callable[[], None] | None = None
    world: Any = None  # the simulated world (sim.world.build_world) when the arm is simulated
    closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        for close in reversed(self.closers):
            with contextlib.suppress(Exception):
                close()
        self.closers.clear()


def _sim_devices(config: AlignConfig) -> Devices:
    """The simulated world of ``[world]``: its arm, its sensor (in process, through a device
    emulator, or a real sensor driver), stepped once per tick."""
    from sim.world import build_world

    hw = config.hardware
    if hw.arm_options:
        raise DriverError(
            f"hardware.arm_options {sorted(hw.arm_options)}: the sim arm takes no options; the"
            " simulated world is configured in [world]. Fix: move them there."
        )
    world = build_world(config)
    closers: list[Callable[[], None]] = []
    if hw.sensor == "sim" or hw.emulate_sensor:
        sensor, close = world.sensor(hw.sensor, driver_options=dict(hw.sensor_options) or None)
        closers.append(close)
    else:
        sensor = create_wrench_sensor(hw.sensor, **hw.sensor_options)
    closers += [sensor.close, world.arm.close]
    R_base_sensor = belief_R_base_sensor(config, world.R_base_sensor_nominal)
    return Devices(world.arm, sensor, R_base_sensor, world.step, world, closers)


def open_devices(config: AlignConfig) -> Devices:
    """Create the configured drivers (nothing is started). Raises DriverError/ValueError
    with the field to fix when a driver cannot be created."""
    hw = config.hardware
    if hw.arm == "sim":
        return _sim_devices(config)
    arm = create_arm(hw.arm, **hw.arm_options)
    try:
        sensor = create_wrench_sensor(hw.sensor, **hw.sensor_options)
    except BaseException:
        arm.close()
        raise
    R_base_sensor = belief_R_base_sensor(config)
    return Devices(arm, sensor, R_base_sensor, None, None, [sensor.close, arm.close])


def prepare_loop(config: AlignConfig, devices: Devices) -> tuple[AlignmentPipeline, Supervisor]:
    """Start the sensor stream and build the controller and its supervisor from the arm's
    current joints (nothing moves: servoing is the caller's next step)."""
    devices.sensor.start()
    q_start = devices.arm.read().q
    pipeline = build_pipeline(config, devices.R_base_sensor, q_start)
    return pipeline, build_supervisor(config, pipeline, devices.sensor.describe)
