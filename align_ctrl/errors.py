"""Errors that cross the layers: raised by drivers in ``hw`` (and ``sim``), caught by the CLI.

They live here, at the bottom of the dependency arrows, so that the command line can catch a
driver's error without importing ``hw`` (:mod:`hw.interfaces` re-exports them, and drivers
keep writing ``from hw.interfaces import DriverError``).
"""

from __future__ import annotations

__all__ = ["DriverError"]


class DriverError(RuntimeError):
    """A driver cannot talk to its device (missing package, no reply, refused mode...).

    Raised only outside the control loop (the lifecycle transitions, and an illegal one);
    inside it, ``read()`` reports trouble through its return value and the driver's counters,
    and a driver that finds a fault while running latches ``Driver.faulted`` instead."""
