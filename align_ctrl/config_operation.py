"""How a turn is run on a machine: the commissioning probe, the loop's clock, and the drivers
of the arm and the sensor."""

from __future__ import annotations

import os
from typing import Any, Literal

from pydantic import (
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from align_ctrl import registry
from align_ctrl.config_base import Reports, Strict, Vector3, reports_field


class CommissioningConfig(Strict):
    """The probe before the turn (``align-ctrl commission``, :mod:`align_ctrl.commissioning`,
    docs/commissioning.md) and how far ``run`` lets a configuration be from its record."""

    file: str | None = None
    """-, the record of `align-ctrl commission --out` that `run` checks the configuration
    against; required with a real arm; none: no check (simulation)"""
    shift_m: float = Field(0.002, gt=0, le=0.005)
    """m, each probe shift of the reference along the sensing frame's x, y, z (the compliant arm
    moves the tool far less)"""
    tilt_deg: float = Field(0.5, gt=0, le=2.0)
    """deg, each probe tilt about its x and y (a torque well above the noise, within range)"""
    move_s: float = Field(0.3, ge=0.05, le=5.0)
    """s, each move between probe poses"""
    settle_s: float = Field(0.3, ge=0, le=5.0)
    """s, still before averaging (the arm rings out)"""
    hold_s: float = Field(0.5, ge=0.01, le=10.0)
    """s, averaging at each probe pose"""
    preflight_settle_s: float = Field(0.2, ge=0.05, le=5.0)
    """s, still before averaging at each pose of run's pre-flight probe (before every turn)"""
    preflight_hold_s: float = Field(0.2, ge=0.05, le=10.0)
    """s, averaging at each pose of the pre-flight probe"""
    free_tilt_deg: float = Field(4.0, gt=0, le=45.0)
    """deg, the free probe's ±steps of joint 6 (with joint 7's, the tool's weight in three
    sensor directions; its swing within [supervisor] max_total_shift_m)"""
    free_turn_deg: float = Field(90.0, gt=0, le=180.0)
    """deg, the free probe's ±steps of joint 7"""
    free_move_s: float = Field(2.0, ge=0.5, le=20.0)
    """s, each move between free poses (90° of joint 7 in 2 s: 1.5 rad/s peak)"""
    frame_tolerance_deg: float = Field(2.0, gt=0, le=10.0)
    """deg, how far the believed sensor frame may be from the one found"""
    stiffness_tolerance: float = Field(0.1, gt=0, le=0.4)
    """-, how far the believed K may be from the one found, a fraction (docs/benchmarks.md)"""
    tool_mass_tolerance: float = Field(0.05, gt=0, le=0.2)
    """-, how far [sensing] tool_mass_kg may be from the mass found, a fraction"""
    tool_com_tolerance_m: float = Field(0.005, gt=0, le=0.02)
    """m, how far [sensing] tool_com_m may be from the centre of mass found"""
    joint_offset_tolerance_Nm: float = Field(0.1, gt=0, le=0.5)
    """N·m, how far each of [sensing] joint_torque_offsets_Nm may be from the offsets found"""


def _cpu_list(cpus: list[int]) -> str:
    """``[0, 1, 2, 5]`` → ``"CPUs 0-2, 5"``."""
    have = set(cpus)  # sorted: the n-th run starts at the n-th start and ends at the n-th end
    starts, ends = [c for c in cpus if c - 1 not in have], [c for c in cpus if c + 1 not in have]
    parts = [str(a) if a == b else f"{a}-{b}" for a, b in zip(starts, ends, strict=True)]
    return ("CPU " if len(cpus) == 1 else "CPUs ") + ", ".join(parts)


class RunnerConfig(Strict):
    """How the control loop keeps time (:mod:`align_ctrl.loop`)."""

    rate_hz: float = Field(1000.0, ge=100, le=4000)
    """Hz, control rate (Gen3: 1 kHz)"""
    turns: float = Field(1.0, gt=0, le=20)
    """turns, of the valve per run"""
    spin_s: float = Field(8.0e-4, ge=0)
    """s, busy-wait before each deadline (after sleeping)"""
    sched_fifo_priority: int | None = Field(80, ge=1, le=99)
    """-, SCHED_FIFO priority if permitted (none: leave)"""
    cpu: int | None = Field(None, ge=0)
    """-, CPU to pin the loop to, one this process may use (none: leave)"""
    freeze_gc: bool = True
    """-, gc.freeze() after set-up, no collection"""
    timer_slack_ns: int = Field(1000, ge=1, le=1_000_000)
    """ns, timer slack asked of prctl"""
    max_stop_s: float = Field(5.0, gt=0, le=60.0)
    """s, longest smooth stop"""
    max_turn_time_factor: float = Field(2.0, ge=1.0, le=10.0)
    """-, longest a turn may take, × its nominal time (turns / turn rate): a 'time limit' stop"""
    # Deadlines (real time only; docs/hardware.md, "Deadlines and the watchdog"): missed when no
    # tick starts within one period of it.
    max_consecutive_misses: int = Field(3, ge=1, le=10)
    """-, deadlines missed in a row that stop the turn smoothly (fewer warn; 3: a command at most
    3 ms old, a Refresh's timeout)"""
    max_miss_fraction: float = Field(0.2, gt=0, le=0.5)
    """-, more than this share of the last miss_window_s's deadlines missed stops the turn
    smoothly (0.2: 800 commands/s, noticeable on a Gen3; 0.5: audible)"""
    miss_window_s: float = Field(0.5, ge=0.01, le=1.0)
    """s, the window of max_miss_fraction (long enough to measure a command rate, short enough
    to stop a low one soon)"""
    watchdog_s: float = Field(0.02, ge=0.005, le=0.2)
    """s, no tick completed for this long: a watchdog thread takes the arm out of servoing from
    outside the loop (past the deadline rule and the kortex driver's own fault)"""

    @field_validator("cpu")
    @classmethod
    def _cpu_of_this_machine(cls, value: int | None) -> int | None:
        if value is None or not hasattr(os, "sched_getaffinity"):
            return value
        allowed = sorted(os.sched_getaffinity(0))
        if value not in allowed:
            raise ValueError(
                f"CPU {value} is not one this process may run on ({_cpu_list(allowed)});"
                " pinning to it would silently not apply. Fix: one of those, or leave it out"
            )
        return value

    @model_validator(mode="after")
    def _times_fit_the_period(self) -> RunnerConfig:
        if not self.spin_s < self.dt:
            raise ValueError(
                f"spin_s = {self.spin_s} s must be shorter than one period (1/rate_hz ="
                f" {self.dt:.6g} s): lower spin_s or rate_hz"
            )
        # A watchdog that fires before max_consecutive_misses could stop a slow loop smoothly
        # would replace the smooth stop by an abrupt one.
        periods = self.max_consecutive_misses + 1
        if not self.watchdog_s > periods / self.rate_hz:
            raise ValueError(
                f"watchdog_s = {self.watchdog_s} s must be longer than max_consecutive_misses + 1"
                f" = {periods} periods ({periods / self.rate_hz:.6g} s at rate_hz ="
                f" {self.rate_hz:g}), or the watchdog would cut off a loop the deadline rule stops"
                " smoothly: raise watchdog_s, or lower max_consecutive_misses"
            )
        return self

    @property
    def dt(self) -> float:
        """The control period, s."""
        return 1.0 / self.rate_hz


class HardwareConfig(Strict):
    """Which drivers the loop talks to (names registered in :mod:`align_ctrl.registry`), and
    their options, checked against the driver's ``Options`` model when the file is loaded."""

    # Documentation only: the names accepted are those registered (registry.names).
    arm: str = "sim"
    """-, arm driver: sim, kortex"""
    sensor: str = "sim"
    """-, F/T driver: sim, netft-udp, netft-can"""
    arm_options: dict[str, Any] = Field(default_factory=dict)
    """-, driver keywords"""
    sensor_options: dict[str, Any] = Field(default_factory=dict)
    """-, driver keywords"""
    emulate_sensor: bool = False
    """-, sim arm only: serve the world's F/T through a device emulator"""
    sensor_rpy_deg: Vector3 | None = None
    """deg, the sensor frame the controller believes in the base frame (roll, pitch, yaw; fixed
    axes x-y-z); required with a real sensor; none with the sim: its nominal mounting"""
    sensor_reports: Reports = reports_field("the F/T under the valve")
    sensor_tool_side: Literal["valve", "ground"] = "valve"
    """-, which way the valve F/T's tool side (ATI: the tool adapter plate) faces: valve (the
    normal mounting) or ground (upside down; sensor_rpy_deg is then the upturned frame)"""

    @field_validator("arm", "sensor")
    @classmethod
    def _registered(cls, value: str, info: ValidationInfo) -> str:
        return registry.check(info.field_name, value)  # a RegistryError lists the names

    @model_validator(mode="after")
    def _consistent(self) -> HardwareConfig:
        # One error with every problem: the options of both drivers and how they fit.
        problems = self._option_problems("arm") + self._option_problems("sensor")
        if reason := self._inconsistency():
            problems.append(_problem((), "value_error", reason, self.model_dump()))
        if problems:
            raise ValidationError.from_exception_data(type(self).__name__, problems)
        return self

    def _inconsistency(self) -> str | None:
        arm_simulated = registry.simulated("arm", self.arm)
        sensor_simulated = registry.simulated("sensor", self.sensor)
        if self.emulate_sensor and not arm_simulated:
            return "emulate_sensor needs arm = 'sim' (the emulator is fed by the world)"
        if self.emulate_sensor and sensor_simulated:
            return "emulate_sensor needs a protocol driver (netft-udp or netft-can)"
        if sensor_simulated and not arm_simulated:
            return (
                f"sensor = {self.sensor!r} needs arm = 'sim' (the simulated sensor measures the"
                " simulated valve). Fix: name the real sensor's driver."
            )
        real = not arm_simulated or not (sensor_simulated or self.emulate_sensor)
        if real and self.sensor_rpy_deg is None:
            return (
                "sensor_rpy_deg is required with real devices: measure the F/T sensor's"
                " mounting in the base frame (deg, roll pitch yaw)"
            )
        return None

    def _option_problems(self, kind: Literal["arm", "sensor"]) -> list[dict[str, Any]]:
        """``{kind}_options`` checked against the driver's ``Options`` (unknown ones refused);
        behind a device emulator the world gives the connection: missing options are no error."""
        name, options = getattr(self, kind), getattr(self, f"{kind}_options")
        model = registry.options_model(kind, name)  # none: a RegistryError names the driver
        strict = type(model.__name__, (model,), {"model_config": ConfigDict(extra="forbid")})
        try:
            strict.model_validate(options)
        except ValidationError as error:
            partial = kind == "sensor" and self.emulate_sensor
            items = [e for e in error.errors() if not (partial and e["type"] == "missing")]
            return [_option_problem(kind, name, model.model_fields, item) for item in items]
        except Exception as error:  # a driver's own check that raised, say, a TypeError
            reason = f"{type(error).__name__}: {error}"
            message = f"the {kind} driver {name!r} could not check its options ({reason})"
            return [_problem((f"{kind}_options",), "value_error", message, options)]
        return []


def _option_problem(kind: str, name: str, fields: dict[str, Any], item: Any) -> dict[str, Any]:
    """A driver's error on its options, said in the configuration's terms."""
    message, driver, loc = item["msg"], f"the {kind} driver {name!r}", item["loc"]
    if item["type"] == "missing" and loc[0] in fields:
        message = f"required by {driver} ({fields[loc[0]].description or 'no default'})"
    if item["type"] == "extra_forbidden" and fields:
        message = f"not an option of {driver}; its options: {', '.join(fields)}"
    elif item["type"] == "extra_forbidden":
        where = " (the simulated world is configured in [world])"
        message = f"{driver} takes no options" + (where if registry.simulated(kind, name) else "")
    return _problem((f"{kind}_options", *loc), item["type"], message, item["input"])


def _problem(loc: tuple, kind: str, message: str, value: Any) -> dict[str, Any]:
    """One error for :meth:`ValidationError.from_exception_data` (the message as given)."""
    error = PydanticCustomError(kind, "{message}", {"message": message})
    return {"type": error, "loc": loc, "input": value}
