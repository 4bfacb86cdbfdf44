"""The plant's F/T sensor behind a device emulator: the real drivers, the real protocols.

Each factory returns ``sensor_factory(plant, sample=None) -> (driver, hook, close)``: the
emulator is fed by the plant's samples (``sample``: which sensor, default the valve's),
``hook`` runs once per plant tick (the emulator sends that tick's sample: a UDP datagram on
loopback, or the CAN replies on a python-can virtual bus), and the driver decodes it byte for
byte with the loop's clock (plant time), as it would the real box's.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

from align_ctrl.signals import WrenchReading
from sim.faults import FaultSpec
from sim.plant import SimWrenchSensor, SpringPlant

Factory = Callable[..., tuple[Any, Callable[[], None], Callable[[], None]]]
_channels = itertools.count()
# Options that say where a real sensor is: behind an emulator the emulator says it.
_UDP_CONNECTION = ("host", "rdt_port", "tcp_port")
# What both sides of the CAN link are given (the CAN protocol does not carry it).
_CAN_SHARED = ("base_id", "counts_per_force", "counts_per_torque", "short_scale_factors")


def udp_emulated_sensor(
    faults: FaultSpec | None = None, driver_options: dict[str, Any] | None = None
) -> Factory:
    """Net F/T over RDT/UDP on 127.0.0.1 (ephemeral ports), counts-per-unit read over TCP."""

    def factory(plant: SpringPlant, sample: Callable[[], WrenchReading] | None = None):
        from hw.netft_udp import NetFTUDP
        from sim.netft_udp_emulator import NetFTUDPEmulator

        options = dict(driver_options or {})
        clash = sorted(set(options) & set(_UDP_CONNECTION))
        if clash:  # before any socket is opened
            raise ValueError(
                f"hardware.sensor_options {', '.join(clash)}: with emulate_sensor the driver "
                "talks to the device emulator on 127.0.0.1 (its own ports). Fix: remove them, "
                "or set emulate_sensor = false to reach a real sensor."
            )
        source = SimWrenchSensor(plant, sample)
        source.start()
        # Emulator time = plant time: timed faults (silence) fall on the same simulated instant.
        emulator = NetFTUDPEmulator(source.read, faults=faults, clock=lambda: plant.t)
        try:
            driver = NetFTUDP(
                host="127.0.0.1",
                rdt_port=emulator.rdt_port,
                tcp_port=emulator.tcp_port,
                clock=lambda: plant.t,
                **options,
            )
        except BaseException:  # a rejected option: do not leak the emulator's sockets
            emulator.close()
            raise
        return driver, emulator.publish, emulator.close

    return factory


def can_emulated_sensor(
    faults: FaultSpec | None = None, driver_options: dict[str, Any] | None = None
) -> Factory:
    """Net F/T over CAN on a python-can ``virtual`` bus (one channel per run)."""

    def factory(plant: SpringPlant, sample: Callable[[], WrenchReading] | None = None):
        import can

        from hw.netft_can import NetFTCAN
        from sim.netft_can_emulator import NetFTCANEmulator

        # 16-bit short values at 1e6 counts per unit: 2000 for forces (2 mN steps, ±65 N, the
        # Mini40's ±60 N Fz) and 125 for torques (1/8000 N·m steps, its resolution, ±4.1 N·m).
        options = {
            "counts_per_force": 1_000_000.0,
            "counts_per_torque": 1_000_000.0,
            "short_scale_factors": (2000.0,) * 3 + (125.0,) * 3,
            **(driver_options or {}),
        }
        channel = f"align-ctrl-netft-{next(_channels)}"
        device_bus = can.Bus(interface="virtual", channel=channel)
        host_bus = can.Bus(interface="virtual", channel=channel)
        emulator = None

        def close() -> None:
            if emulator is not None:
                emulator.close()
            host_bus.shutdown()
            device_bus.shutdown()

        try:
            source = SimWrenchSensor(plant, sample)
            source.start()
            shared = {key: options[key] for key in _CAN_SHARED if key in options}
            emulator = NetFTCANEmulator(device_bus, source.read, faults=faults, **shared)
            driver = NetFTCAN(bus=host_bus, clock=lambda: plant.t, **options)
        except BaseException:  # a rejected option: do not leak the buses or the threads
            close()
            raise
        return driver, emulator.service, close

    return factory
