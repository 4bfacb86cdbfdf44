"""Errors that cross the layers: raised by drivers in ``hw`` and ``sim``, caught by the CLI
without importing ``hw`` (:mod:`hw.interfaces` re-exports them)."""

from __future__ import annotations


class DriverError(RuntimeError):
    """A driver cannot talk to its device (missing package, no reply, refused mode...); raised
    outside the control loop only (inside it a driver latches ``faulted``)."""
