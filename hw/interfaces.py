"""Hardware interfaces: what every arm and every wrench sensor driver implements.

In the spirit of ros2_control, reading and writing are separate calls that the loop makes
once per tick (``read()`` → controller update → ``write()``); in the spirit of python-can's
``BusABC``, drivers are classes registered under a name and created from configuration, so
the same loop runs on the real devices and on the simulated plant (``sim``).
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from align_ctrl.signals import JointCommand, JointState, WrenchReading

__all__ = [
    "Arm",
    "DriverError",
    "SensorStats",
    "WrenchSensor",
    "arm_drivers",
    "create_arm",
    "create_wrench_sensor",
    "register_arm",
    "register_wrench_sensor",
    "wrench_sensor_drivers",
]


class DriverError(RuntimeError):
    """A driver cannot talk to its device (missing package, no reply, refused mode...).

    Raised only outside the control loop (connect, start, stop); inside it, ``read()``
    reports trouble through its return value and the driver's counters instead."""


@dataclass
class SensorStats:
    """Transport and device counters of a wrench-sensor driver since ``start()``.

    ``received``: datagrams/frames parsed into samples; ``lost``: gaps in the device
    sequence; ``duplicates`` and ``reordered``: samples older than or equal to the newest
    seen (dropped); ``malformed``: packets that did not parse (wrong length, bad header);
    ``invalid``: samples whose status word flags an error; ``timeouts``: reads that found
    nothing new for longer than the driver's receive timeout; ``last_status``: the last
    nonzero status word (latched for diagnostics)."""

    received: int = 0
    lost: int = 0
    duplicates: int = 0
    reordered: int = 0
    malformed: int = 0
    invalid: int = 0
    timeouts: int = 0
    last_status: int = 0


class Arm(ABC):
    """A 7-DoF arm streaming joint references at the control rate.

    Joint order is the robot's (joint 1 first), units rad, rad/s, N·m. ``read()`` and
    ``write()`` are called once per tick from the control loop and must not block longer
    than a fraction of the tick; everything slow (connecting, mode changes) happens in
    ``start_servoing()`` / ``stop_servoing()``."""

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

    def close(self) -> None:  # noqa: B027 - optional, no-op by default
        """Release the connection (after ``stop_servoing()``)."""

    def __enter__(self) -> Arm:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class WrenchSensor(ABC):
    """A six-axis force/torque sensor.

    ``read()`` is called once per control tick and never blocks for long: it drains whatever
    arrived and returns the newest sample, so lag never builds up. Readings are in SI units
    in the sensor frame (``WrenchReading.wrench_sensor``), converted with the device's own
    counts-per-unit, and stamped with the driver's clock (``clock`` option, default
    :func:`time.monotonic`)."""

    stats: SensorStats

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

    def close(self) -> None:  # noqa: B027 - optional, no-op by default
        """Stop streaming if needed and release sockets / buses."""

    def __enter__(self) -> WrenchSensor:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


_T = TypeVar("_T")
_ARMS: dict[str, type[Arm]] = {}
_SENSORS: dict[str, type[WrenchSensor]] = {}
# The real drivers of this package, imported on first use (so that importing hw stays cheap
# and an optional dependency such as kortex_api is only needed by whoever asks for it).
# Other packages register theirs by importing the module that defines them (sim does).
_BUILTIN_MODULES = {"netft-udp": "hw.netft_udp", "netft-can": "hw.netft_can", "kortex": "hw.kortex"}


def _load_builtin(name: str) -> None:
    module = _BUILTIN_MODULES.get(name)
    if module is not None:
        importlib.import_module(module)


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
    """Names of the arm drivers available (registered, or built in and importable on use)."""
    return tuple(sorted(set(_ARMS) | {"kortex"}))


def wrench_sensor_drivers() -> tuple[str, ...]:
    """Names of the wrench-sensor drivers available (registered or built in)."""
    return tuple(sorted(set(_SENSORS) | {"netft-udp", "netft-can"}))


def create_arm(name: str, **options: Any) -> Arm:
    """Instantiate the arm driver registered as ``name``."""
    if name not in _ARMS:
        _load_builtin(name)
    if name not in _ARMS:
        known = ", ".join(arm_drivers()) or "none registered"
        raise ValueError(f"unknown arm driver {name!r}; known drivers: {known}")
    return _ARMS[name](**options)


def create_wrench_sensor(name: str, **options: Any) -> WrenchSensor:
    """Instantiate the wrench-sensor driver registered as ``name``."""
    if name not in _SENSORS:
        _load_builtin(name)
    if name not in _SENSORS:
        known = ", ".join(wrench_sensor_drivers()) or "none registered"
        raise ValueError(f"unknown wrench sensor driver {name!r}; known drivers: {known}")
    return _SENSORS[name](**options)
