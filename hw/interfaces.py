"""Hardware interfaces: what every arm and every wrench sensor driver implements.

As in ros2_control, the loop calls ``read()`` → controller update → ``write()`` once per tick
and every driver goes through one checked lifecycle; as with python-can's ``BusABC``, drivers
are found by name (:mod:`align_ctrl.registry`) and declare their options, so one loop runs on
devices and in ``sim``.
"""

from __future__ import annotations

import contextlib
import operator
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator

from align_ctrl import registry
from align_ctrl.errors import DriverError
from align_ctrl.signals import JointCommand, JointState, WrenchReading


class DriverOptions(BaseModel):
    """The keyword options a driver takes from configuration, with their defaults and checks.

    A driver subclasses it as its ``Options``, validated when the configuration is loaded and
    when the driver is created. Strict: a value of the wrong type (``rdt_port = "49152"``) is
    an error, not converted, since it hides a typo in a file that talks to a device. Integers
    are accepted where a float belongs."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def checks(table: Mapping[str, Callable[[str, Any], Any]]) -> Any:
    """One pydantic "before" validator for the fields of ``table``: each value becomes
    ``table[field](field, value)``, which raises ValueError saying what to give."""

    def check(cls: type, value: Any, info: ValidationInfo) -> Any:
        return table[info.field_name](info.field_name, value)

    return field_validator(*table, mode="before")(check)


def read_only(attribute: str, doc: str = "") -> property:
    """A property returning ``self.<attribute>`` (a dotted path may reach into a member)."""
    return property(operator.attrgetter(attribute), doc=doc)


@dataclass
class SensorStats:
    """Counters of a wrench-sensor driver since ``activate()``. ``received``: datagrams or
    frames parsed into samples; ``lost``: gaps in the device
    sequence; ``duplicates``/``reordered``: samples not newer than the newest (dropped);
    ``malformed``: packets that did not parse; ``invalid``: samples whose status flags an
    error; ``timeouts``: silences longer than the receive timeout; ``last_status``: the last
    nonzero status word."""

    received: int = 0
    lost: int = 0
    duplicates: int = 0
    reordered: int = 0
    malformed: int = 0
    invalid: int = 0
    timeouts: int = 0
    last_status: int = 0


class LifecycleState(StrEnum):
    """ros2_control's hardware-component states. ``inactive``: connected, the device does
    nothing on our behalf; ``active``: streaming / servoing; ``error``: unknown mode."""

    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    ERROR = "error"
    FINALIZED = "finalized"


_U, _I, _A, _E, _F = LifecycleState
# transition -> (the one state it starts from, the state it leads to)
_TRANSITIONS: dict[str, tuple[LifecycleState, LifecycleState]] = {
    "configure": (_U, _I),
    "activate": (_I, _A),
    "deactivate": (_A, _I),
    "cleanup": (_I, _U),
    "recover": (_E, _U),
}
# What to call first, for a transition asked for in a state it does not start from.
_FIX: dict[tuple[str, LifecycleState], str] = {
    ("activate", _U): "call configure() first (or start() / start_servoing(), which do both)",
    ("configure", _A): "call deactivate() and cleanup() first to configure it again",
    ("cleanup", _A): "call deactivate() first",
    ("recover", _I): "recover() only leaves the error state; use cleanup() to unconfigure",
    ("recover", _A): "recover() only leaves the error state; use deactivate(), then cleanup()",
}


def _what(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"


class Driver(ABC):
    """What every device driver shares: the checked lifecycle (docs/hardware.md, "Lifecycle"),
    the fault flag and status words::

        unconfigured --configure()--> inactive --activate()--> active
        active --deactivate()--> inactive --cleanup()--> unconfigured
        error --recover()--> unconfigured           any --close()--> finalized

    Drivers implement the ``on_*`` callbacks. A :class:`DriverError` from one means the device
    refused and the driver stays where it was, except from ``deactivate`` and ``cleanup``
    (then, as after any other exception, ``error``: the device's mode is unknown). Faults found
    while running are latched (:meth:`_latch_fault`), not a state, so the loop can still stop
    smoothly."""

    Options: ClassVar[type[DriverOptions]] = DriverOptions  # the empty base: none
    simulated: ClassVar[bool] = False  # True: the world of ``[world] engine`` makes it

    # Class-level defaults: a subclass that does not call super().__init__() still works.
    _lifecycle: LifecycleState = LifecycleState.UNCONFIGURED
    _fault: str | None = None

    state = read_only("_lifecycle", "Where the driver is in its lifecycle.")

    @property
    def faulted(self) -> bool:
        """True while a fault is latched (until ``activate()``) or in the error state. Cheap:
        polled every tick."""
        return self._fault is not None  # the error state always carries its reason here

    @property
    def fault_reason(self) -> str:
        """Why :attr:`faulted` is set ("" while it is not)."""
        return self._fault or ""

    def _latch_fault(self, reason: str) -> None:
        """Flag a fault found while running; the first reason is kept until ``activate()``."""
        if self._fault is None:
            self._fault = reason or "unknown"

    def describe(self, status: int) -> str:
        """One line on a device status word, for operators and the supervisor's reasons."""
        return f"status 0x{status:08x}"

    def configure(self) -> None:
        """unconfigured → inactive: connect, open sockets or buses, read calibration."""
        self._transition("configure", self.on_configure)

    def activate(self) -> None:
        """inactive → active: enter streaming / servoing. Clears a latched fault."""
        if self._lifecycle is LifecycleState.INACTIVE:
            self._fault = None  # before the callback: a fault it latches must stay
        self._transition("activate", self.on_activate)

    def deactivate(self) -> None:
        """active → inactive: leave streaming / servoing (a no-op in every other state)."""
        if self._lifecycle is LifecycleState.ACTIVE:
            self._transition("deactivate", self.on_deactivate)

    def cleanup(self) -> None:
        """inactive → unconfigured: release what ``configure()`` opened."""
        self._transition("cleanup", self.on_cleanup)

    def recover(self) -> None:
        """error → unconfigured: release everything (best effort); then ``configure()``."""
        self._transition("recover", self.on_cleanup)
        self._fault = None

    def close(self) -> None:
        """Any state → finalized: deactivate if active and release, trying every step (a
        :class:`DriverError` then lists those that failed). Idempotent."""
        state = self._lifecycle
        if state is LifecycleState.FINALIZED:
            return
        errors = []
        steps = [self.on_deactivate] if state is LifecycleState.ACTIVE else []
        if state is not LifecycleState.UNCONFIGURED:
            steps.append(self.on_cleanup)
        for step in steps:
            try:
                step()
            except Exception as error:  # go on releasing: report everything at the end
                errors.append(str(error) if isinstance(error, DriverError) else _what(error))
        self._lifecycle = LifecycleState.FINALIZED
        if errors:
            raise DriverError(f"closing {type(self).__name__}: " + "; ".join(errors))

    def _transition(self, name: str, callback: Callable[[], None]) -> None:
        source, target = _TRANSITIONS[name]
        state = self._lifecycle
        if state is target:
            return  # already there: asking twice is harmless
        if state is not source:
            raise DriverError(self._illegal(name, state))
        try:
            callback()
        except DriverError as error:
            # A refused start leaves the driver where it was; a failed stop or release leaves
            # the device streaming / servoing / half open: its state is unknown.
            if name in ("deactivate", "cleanup"):
                self._enter_error(f"{name}() failed: {error}")
            raise
        except Exception as error:
            self._enter_error(f"{name}() failed: {_what(error)}")
            raise DriverError(
                f"{type(self).__name__}.{name}() failed ({_what(error)}); the driver is now in "
                "state error: call recover() and configure() again, or close()"
            ) from error
        self._lifecycle = target

    def _enter_error(self, reason: str) -> None:
        self._lifecycle = LifecycleState.ERROR
        self._fault = reason

    def _illegal(self, name: str, state: LifecycleState) -> str:
        where = f"{type(self).__name__}.{name}() is not allowed in state {state.value}"
        if state is LifecycleState.FINALIZED:
            return f"{where} (the driver was closed): create a new driver to use the device"
        if state is LifecycleState.ERROR:
            return f"{where} ({self.fault_reason}): call recover(), then configure(); or close()"
        return f"{where}: {_FIX[(name, state)]}"

    def on_configure(self) -> None:  # noqa: B027 - optional, no-op by default
        """Connect, open, read calibration; raise DriverError saying what to check."""

    @abstractmethod
    def on_activate(self) -> None:
        """Enter the mode in which the device streams (sensor) or follows ``write()`` (arm)."""

    @abstractmethod
    def on_deactivate(self) -> None:
        """Leave it; an arm holds its position under its own controller."""

    def on_cleanup(self) -> None:  # noqa: B027 - optional, no-op by default
        """Release what ``on_configure`` opened; also recovers, so safe on a half-open driver."""

    def _bring_up(self) -> None:
        """``configure()`` if needed, then ``activate()``; all or nothing."""
        configured_here = self._lifecycle is LifecycleState.UNCONFIGURED
        if configured_here:
            self.configure()
        try:
            self.activate()
        except DriverError:
            if configured_here and self._lifecycle is LifecycleState.INACTIVE:
                with contextlib.suppress(DriverError):
                    self.cleanup()
            raise

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class Arm(Driver):
    """A 7-DoF arm streaming joint references at the control rate (joint 1 first, rad, rad/s,
    N·m). ``read()`` and ``write()`` must not block longer than a fraction of the tick
    (connecting and mode changes are transitions); ``write()`` moves the arm only while active,
    ``read()`` works whenever configured (a dry run reads without activating)."""

    @abstractmethod
    def read(self) -> JointState:
        """The newest measured joint state."""

    @abstractmethod
    def write(self, command: JointCommand) -> None:
        """Send joint position + velocity references for this tick."""

    def start_servoing(self) -> None:
        """``configure()`` if needed, then ``activate()`` (all or nothing)."""
        self._bring_up()

    def stop_servoing(self) -> None:
        self.deactivate()


class WrenchSensor(Driver):
    """A six-axis force/torque sensor. ``read()``, once per tick, never blocks for long: it
    drains what arrived and returns the newest sample (SI units, sensor frame, converted with
    the device's own counts per unit, stamped with the driver's ``clock``)."""

    stats: SensorStats

    @abstractmethod
    def read(self) -> WrenchReading | None:
        """The newest sample since the last call (older ones are dropped), or None if none."""

    def bias(self) -> None:  # optional capability: a no-op by default
        """Tare the sensor."""

    def start(self) -> None:
        """``configure()`` if needed, then ``activate()`` (all or nothing)."""
        self._bring_up()

    def stop(self) -> None:
        self.deactivate()


# Drivers by name, over align_ctrl.registry (entry points align_ctrl.arms / align_ctrl.sensors).


def create_arm(name: str, **options: Any) -> Arm:
    """The arm driver registered as ``name`` (a ValueError lists the others)."""
    return registry.load("arm", name)(**options)


def create_wrench_sensor(name: str, **options: Any) -> WrenchSensor:
    """The wrench-sensor driver registered as ``name``."""
    return registry.load("sensor", name)(**options)
