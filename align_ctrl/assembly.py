"""The one assembly of a closed loop from an :class:`AlignConfig`: devices, sensing,
controller and supervisor. Drivers and worlds are found by name (:mod:`align_ctrl.registry`),
so this module imports neither ``hw`` nor ``sim``; a simulated arm lives in the world of
``[world] engine``, whose sensor is in process or, with ``hardware.emulate_sensor``, a protocol
driver's device emulator (byte for byte as from the real box).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from align_ctrl import registry
from align_ctrl.build import build_pipeline, build_sensing, build_supervisor, check_sensing_source
from align_ctrl.config import AlignConfig, ConfigError
from align_ctrl.deadlines import RunnerSettings
from align_ctrl.loop import LoopArm, LoopSensor, run_control_loop
from align_ctrl.observers import LoopResult
from align_ctrl.pipeline import AlignmentPipeline
from align_ctrl.supervisor import Supervisor


class World(Protocol):
    """What the assembly asks of a simulated world, ``registry.load("world", engine)(config)``."""

    arm: Any  # its simulated Arm driver
    R_base_sensor_nominal: np.ndarray  # the mounting the controller is told by default
    sensor_locations: tuple[str, ...]  # the [sensing] sources it can serve

    def sensor(
        self,
        transport: str,
        faults: Any = None,
        driver_options: dict | None = None,
        location: str = "valve",
    ) -> tuple[Any, Callable[[], None]]:
        """Its F/T sensor at ``location`` through ``transport`` (a driver name), and its closer."""
        ...

    def step(self) -> None: ...  # one control period

    def truth(self) -> Any: ...  # what really happened, for the summary only


@dataclass
class Devices:
    """The drivers of one run, the simulated world (if any) and how to release them."""

    arm: LoopArm  # an hw.interfaces.Arm (with its lifecycle), found by name
    sensor: LoopSensor | None  # an hw.interfaces.WrenchSensor (None for joint-torque sensing)
    R_base_sensor_nominal: np.ndarray | None  # the world's nominal valve-sensor mounting
    world_step: Callable[[], None] | None = None
    world: World | None = None  # the simulated world, when the arm is simulated
    closers: list[Callable[[], None]] = field(default_factory=list)

    def start_sensor(self) -> None:
        """Start the F/T stream (joint-torque sensing has none to start)."""
        if self.sensor is not None:
            self.sensor.start()

    def close(self) -> None:
        for close in reversed(self.closers):
            with contextlib.suppress(Exception):
                close()
        self.closers.clear()


def simulated_arm(config: AlignConfig) -> bool:
    """True when ``hardware.arm`` lives in a simulated world (which then keeps the time)."""
    return registry.simulated("arm", config.hardware.arm)


def open_devices(
    config: AlignConfig, *, transport: str | None = None, faults: Any = None
) -> Devices:
    """Create the configured drivers (nothing started), in their world when the arm is simulated
    (``transport``: the sensor driver its F/T goes through instead; ``faults``: the emulator's).
    Raises DriverError, or ConfigError naming the options a driver rejects."""
    if simulated_arm(config):
        return _world_devices(config, transport, faults)
    hw = config.hardware
    arm = _driver("arm", hw.arm, hw.arm_options)
    if config.sensing.source == "joints":  # the torques come with the arm's feedback
        return Devices(arm, None, None, None, None, [arm.close])
    try:
        sensor = _driver("sensor", hw.sensor, hw.sensor_options)
    except BaseException:
        arm.close()
        raise
    return Devices(arm, sensor, None, None, None, [sensor.close, arm.close])


def _world_devices(config: AlignConfig, transport: str | None, faults: Any) -> Devices:
    """The world of ``[world] engine``: its arm and sensor, stepped once per tick."""
    hw = config.hardware
    world: World = registry.load("world", config.world.engine)(config)
    try:
        closers: list[Callable[[], None]] = []
        check_sensing_source(config, config.world.engine, world.sensor_locations)
        if config.sensing.source == "joints":  # the torques come with the arm's feedback
            return Devices(world.arm, None, None, world.step, world, [world.arm.close])
        in_world = registry.simulated("sensor", hw.sensor) or hw.emulate_sensor
        if transport is not None or in_world:
            transport = transport or hw.sensor
            with _options_of("sensor", transport):
                options = None if transport == "sim" else dict(hw.sensor_options) or None
                sensor, close = world.sensor(
                    transport, faults=faults, driver_options=options, location=config.sensing.source
                )
            closers.append(close)
        else:
            sensor = _driver("sensor", hw.sensor, hw.sensor_options)
    except BaseException:
        world.arm.close()
        raise
    closers += [sensor.close, world.arm.close]
    return Devices(world.arm, sensor, world.R_base_sensor_nominal, world.step, world, closers)


def _driver(kind: str, name: str, options: Mapping[str, Any]) -> Any:
    with _options_of(kind, name):
        return registry.load(kind, name)(**options)


@contextlib.contextmanager
def _options_of(kind: str, name: str) -> Iterator[None]:
    """A driver rejecting its options (ValueError) is an error of the configuration."""
    try:
        yield
    except ConfigError:
        raise
    except ValueError as error:
        raise ConfigError(
            f"hardware.{kind}_options: the {kind} driver {name!r} rejects them: {error}"
        ) from None


@dataclass
class Loop:
    """One assembled loop (nothing runs yet): the devices, the arm and sensor the loop drives for
    ``[sensing] source``, the controller and its supervisor."""

    devices: Devices
    arm: LoopArm  # the devices' arm, tapped for its state by wrist and joint sensing
    sensor: LoopSensor  # the contact wrench in the controller's convention
    pipeline: AlignmentPipeline  # the loop's tick (commissioning runs a ProbeRun in its place)
    supervisor: Supervisor

    def run(self, duration_s: float, settings: RunnerSettings, **options: Any) -> LoopResult:
        """:func:`align_ctrl.loop.run_control_loop` on these parts (``options``: its keywords)."""
        parts = (self.arm, self.sensor, self.pipeline, self.supervisor)
        return run_control_loop(*parts, duration_s, settings, self.devices.world_step, **options)

    def close(self) -> None:
        """Stop the estimator's refit worker, then release the devices."""
        try:
            self.pipeline.close()
        finally:
            self.devices.close()


def assemble(config: AlignConfig, devices: Devices) -> Loop:
    """The loop on ``devices`` (nothing moves or starts; on an error the devices are released)."""
    pipeline = None
    try:
        arm, sensor, R_base_sensor = build_sensing(
            config, devices.arm, devices.sensor, devices.R_base_sensor_nominal
        )
        pipeline = build_pipeline(config, R_base_sensor, arm.read().q)
        supervisor = build_supervisor(config, pipeline, sensor.describe)
    except BaseException:
        if pipeline is not None:
            pipeline.close()
        devices.close()
        raise
    return Loop(devices, arm, sensor, pipeline, supervisor)
