"""The simulated world the configuration's ``[world]`` describes, behind the ``hw`` interfaces.

:func:`build_world` is the one way to make it (``run`` with the sim drivers finds the same
class by name: the ``align_ctrl.worlds`` entry point named by ``[world] engine``). Each world's
plant takes a settings object built here, once, from the configuration. The world is the
truth: the controller's beliefs (``[contact]``, ``[robot]``, ``[hardware] sensor_rpy_deg``)
never enter it, so a belief that differs from the world is an explicit difference between two
sections of one file.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from align_ctrl import registry
from align_ctrl.config import AlignConfig
from align_ctrl.configure import kinematic_calibration, valve_contact
from align_ctrl.sensing import reading_sign
from hw.interfaces import WrenchSensor
from sim.mjcf import MujocoSettings, build_mjcf
from sim.plant import (
    JointTorqueSettings,
    PlantSettings,
    PlantTruth,
    SensorSettings,
    SimArm,
    SimWrenchSensor,
    SpringPlant,
)


def _from_section(settings_class: type, section: Any, **others: Any) -> Any:
    """``settings_class`` with ``others``, every other field read from the configuration
    ``section``'s key of the same name."""
    names = [f.name for f in dataclasses.fields(settings_class) if f.name not in others]
    return settings_class(**{name: getattr(section, name) for name in names}, **others)


def sensor_settings(config: AlignConfig, location: str = "valve") -> SensorSettings:
    """The F/T sensor of ``[world.sensor]`` (under the valve, mounting in {V}) or of
    ``[world.wrist_sensor]`` (``location="wrist"``; mounting in end_effector_link)."""
    ws = {"valve": config.world.sensor, "wrist": config.world.wrist_sensor}[location]
    R = pin.rpy.rpyToMatrix(*(math.radians(v) for v in ws.mount_rpy_deg))
    if ws.flipped:  # mounted upside down: turned half a turn about its x axis
        R = R @ np.diag([1.0, -1.0, -1.0])
    mounting, sign = tuple(map(tuple, R.tolist())), reading_sign(ws.reports, not ws.flipped)
    return _from_section(SensorSettings, ws, R_valve_sensor=mounting, sign=sign)


def plant_settings(config: AlignConfig) -> PlantSettings:
    """The spring-model plant of ``[world]``, stepped once per control period."""
    w = config.world
    return PlantSettings(
        dt=config.runner.dt,
        q_start=tuple(math.radians(v) for v in w.q_start_deg),
        misalignment=w.misalignment,
        offset_m=tuple(w.offset),
        contact=valve_contact(w.contact, tuple(w.offset)),  # the plant reads k, r_G, r_V of it
        joint_stiffness_Nm_per_rad=math.degrees(w.joint_stiffness_Nm_per_deg),
        true_calibration=kinematic_calibration(w.calibration),
        tool_offset=tuple(w.tool_offset),
        coulomb_Nm=w.valve.coulomb_Nm,
        viscous_Nms=w.valve.viscous_Nms,
        sensor=sensor_settings(config),
        newton_iterations=w.newton_iterations,
        seed=w.seed,
    )


def mujoco_settings(config: AlignConfig) -> MujocoSettings:
    """The MuJoCo world of ``[world]`` (engine mujoco), stepped once per control period."""
    w, m, dt = config.world, config.world.mujoco, config.runner.dt
    substeps = dt / m.timestep_s
    if abs(substeps - round(substeps)) > 1e-9 or round(substeps) < 1:
        raise ValueError(
            f"world.mujoco.timestep_s = {m.timestep_s} does not divide the control period"
            f" runner.dt = {dt} s into whole steps. Fix: a timestep of dt/n, e.g."
            f" {dt / max(1, math.ceil(substeps))!r}"
        )
    return MujocoSettings(
        dt=dt,
        mjcf=build_mjcf(config),
        substeps=round(substeps),
        settle_steps=round(m.settle_s / m.timestep_s),
        q_start=tuple(np.radians(w.q_start_deg).tolist()),
        joint_stiffness_Nm_per_rad=math.degrees(w.joint_stiffness_Nm_per_deg),
        joint_damping_ratio=m.joint_damping_ratio,
        gravity_m_s2=tuple(m.gravity_m_s2),
        sensor=sensor_settings(config),
        wrist_sensor=sensor_settings(config, "wrist"),
        joint_torque=_from_section(JointTorqueSettings, w.joint_torque),
        seed=w.seed,
    )


class PlantWorld:
    """A simulated world around a plant, as the assembly uses it: ``arm`` (the ``sim`` arm
    driver), :meth:`sensor`, :meth:`step` (one control period, then the sensor transports'
    hooks) and :meth:`truth` (evaluation only). The plant has the spring plant's surface:
    ``t``, ``dt``, ``tick()``, ``command(q)``, ``joint_state()``, ``wrench_sample()``,
    ``truth()``, ``R_base_sensor``."""

    name = ""

    def __init__(self, plant: Any) -> None:
        self.plant = plant
        self.arm = SimArm(plant)
        self._hooks: list[Callable[[], None]] = []

    @property
    def dt(self) -> float:
        return self.plant.dt

    @property
    def R_base_sensor_nominal(self) -> NDArray[np.float64]:
        """The designed mounting (the valve frame): the controller's unless
        ``[hardware] sensor_rpy_deg`` says otherwise."""
        return self.plant.R_base_sensor

    def sensor(
        self,
        transport: str = "sim",
        faults: Any = None,
        driver_options: dict | None = None,
        location: str = "valve",
    ) -> tuple[WrenchSensor, Callable[[], None]]:
        """The world's F/T sensor at ``location`` (``valve`` or ``wrist``) over ``transport``:
        ``sim`` (in process) or ``netft-udp`` / ``netft-can`` (the device emulator and the real
        driver, with optional ``faults``). Returns (driver, close); the emulator's hook runs in
        :meth:`step`."""
        if location not in ("valve", "wrist") or location not in self.sensor_locations:
            raise ValueError(
                f"the {self.name} world has no {location} F/T sensor; it has:"
                f" {', '.join(self.sensor_locations)}"
            )
        sample = self.plant.wrench_sample
        if location == "wrist":
            self.plant.start_wrist_sensor()
            sample = self.plant.wrist_sample
        if transport == "sim":
            if faults is not None:
                raise ValueError("fault injection needs a protocol transport (netft-udp/can)")
            return SimWrenchSensor(self.plant, sample), lambda: None
        from sim.emulated import can_emulated_sensor, udp_emulated_sensor

        makers = {"netft-udp": udp_emulated_sensor, "netft-can": can_emulated_sensor}
        if transport not in makers:
            raise ValueError(
                f"unknown sensor transport {transport!r}; one of sim, {', '.join(makers)}"
            )
        driver, hook, close = makers[transport](faults=faults, driver_options=driver_options)(
            self.plant, sample
        )
        self._hooks.append(hook)
        return driver, close

    @property
    def sensor_locations(self) -> tuple[str, ...]:
        """The ``[sensing] source`` values this world supports."""
        wrist = hasattr(self.plant, "start_wrist_sensor")
        return ("valve", "wrist", "joints") if wrist else ("valve",)

    def step(self) -> None:
        self.plant.tick()
        for hook in self._hooks:
            hook()

    def truth(self) -> PlantTruth:
        return self.plant.truth()


class PaperWorld(PlantWorld):
    """The paper's quasi-static world (:class:`sim.plant.SpringPlant`), the world ``paper``."""

    name = "paper"

    def __init__(self, config: AlignConfig) -> None:
        super().__init__(SpringPlant(plant_settings(config)))


def build_world(config: AlignConfig) -> PlantWorld:
    """The world of ``config.world``: ``engine`` names an entry of ``align_ctrl.worlds``."""
    return registry.load("world", config.world.engine)(config)
