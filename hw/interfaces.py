"""Hardware interfaces: what every arm and every wrench sensor driver implements.

In the spirit of ros2_control, reading and writing are separate calls that the loop makes
once per tick (``read()`` → controller update → ``write()``); in the spirit of python-can's
``BusABC``, drivers are classes registered under a name and created from configuration, so
the same loop runs on the real devices and on the simulated plant (``sim``).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, TypeVar

from align_ctrl.signals import JointCommand, JointState, WrenchReading

__all__ = [
    "Arm",
    "WrenchSensor",
    "arm_drivers",
    "create_arm",
    "create_wrench_sensor",
    "register_arm",
    "register_wrench_sensor",
    "wrench_sensor_drivers",
]


class Arm(ABC):
    """A 7-DoF arm streaming joint references at the control rate."""

    @abstractmethod
    def start_servoing(self) -> None:
        """Enter the mode in which ``write()`` commands move the arm (e.g. low-level)."""

    @abstractmethod
    def stop_servoing(self) -> None:
        """Leave it; the arm holds its position under its own controller."""

    @abstractmethod
    def read(self) -> JointState:
        """The newest measured joint state."""

    @abstractmethod
    def write(self, command: JointCommand) -> None:
        """Send joint position + velocity references for this tick."""


class WrenchSensor(ABC):
    """A six-axis force/torque sensor."""

    @abstractmethod
    def start(self) -> None:
        """Start streaming."""

    @abstractmethod
    def stop(self) -> None:
        """Stop streaming."""

    @abstractmethod
    def read(self) -> WrenchReading | None:
        """The newest sample since the last call (older ones are dropped), or None if none."""

    def bias(self) -> None:  # noqa: B027 - optional capability, no-op by default
        """Tare the sensor (devices that cannot leave this as a no-op)."""


_T = TypeVar("_T")
_ARMS: dict[str, type[Arm]] = {}
_SENSORS: dict[str, type[WrenchSensor]] = {}


def _register(table: dict[str, Any], name: str) -> Callable[[_T], _T]:
    def decorate(cls: _T) -> _T:
        table[name] = cls
        return cls

    return decorate


def register_arm(name: str) -> Callable[[type[Arm]], type[Arm]]:
    """Class decorator: make an :class:`Arm` driver available under ``name``."""
    return _register(_ARMS, name)


def register_wrench_sensor(name: str) -> Callable[[type[WrenchSensor]], type[WrenchSensor]]:
    """Class decorator: make a :class:`WrenchSensor` driver available under ``name``."""
    return _register(_SENSORS, name)


def arm_drivers() -> tuple[str, ...]:
    return tuple(sorted(_ARMS))


def wrench_sensor_drivers() -> tuple[str, ...]:
    return tuple(sorted(_SENSORS))


def create_arm(name: str, **options: Any) -> Arm:
    """Instantiate the arm driver registered as ``name``."""
    if name not in _ARMS:
        known = ", ".join(arm_drivers()) or "none registered"
        raise ValueError(f"unknown arm driver {name!r}; known drivers: {known}")
    return _ARMS[name](**options)


def create_wrench_sensor(name: str, **options: Any) -> WrenchSensor:
    """Instantiate the wrench-sensor driver registered as ``name``."""
    if name not in _SENSORS:
        known = ", ".join(wrench_sensor_drivers()) or "none registered"
        raise ValueError(f"unknown wrench sensor driver {name!r}; known drivers: {known}")
    return _SENSORS[name](**options)
