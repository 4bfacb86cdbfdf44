"""What the two Net F/T drivers (:mod:`hw.netft_udp`, :mod:`hw.netft_can`) share, so that
they cannot drift apart on what a sample means: the status word → reading rule, the counters,
the silence episodes behind ``stats.timeouts`` and the option checks."""

from __future__ import annotations

import contextlib
import functools
import math
import numbers
from abc import abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from align_ctrl.signals import WrenchReading
from hw import netft_protocol as proto
from hw.interfaces import SensorStats, WrenchSensor, read_only


@dataclass
class NetFTCounters(SensorStats):
    """:class:`SensorStats` plus ``saturated`` samples (bit 17; Axia: bit 30 or 27) and
    ``foreign`` datagrams or frames (from another sender; ignored)."""

    saturated: int = 0
    foreign: int = 0


class _DeviceDescribe:
    """``describe(status) -> str``: one line on a 32-bit status word, for operators and the
    supervisor's reasons, in the table of the driver's ``device`` (on the class: its default,
    so ``NetFTUDP.describe(word)`` works without a driver)."""

    def __get__(self, driver: NetFTSensor | None, owner: type) -> Callable[[int], str]:
        return functools.partial(
            proto.status_reason, device=(owner if driver is None else driver).device
        )


class NetFTSensor(WrenchSensor):
    """What both Net F/T drivers share: the clock (s), the silence episodes behind
    ``stats.timeouts`` (one per episode longer than the receive timeout: dropouts, not control
    ticks) and the status word → reading rule."""

    device = "netft"  # the status table
    si_per_count: NDArray[np.float64]
    stats: NetFTCounters
    silent = read_only("_silent", "True while a timeout episode is ongoing.")
    describe = _DeviceDescribe()

    def __init__(self, clock: Callable[[], float], receive_timeout_s: float, deliver_invalid: bool):
        if not callable(clock):
            raise ValueError(f"clock must be a callable returning seconds; got {clock!r}")
        self.clock = clock
        self.deliver_invalid = deliver_invalid
        self._receive_timeout_s = receive_timeout_s
        self._heard(None)

    def _heard(self, t: float | None) -> None:
        """A new sample at ``t`` (None: none yet) ends any silence episode."""
        self._silent, self._last_new_t = False, t

    def _nothing_new(self, now: float) -> bool:
        """Nothing new at ``now``; True when that begins a silence episode."""
        last = self._last_new_t
        if self._silent or last is None or now - last <= self._receive_timeout_s:
            return False
        self.stats.timeouts += 1
        self._silent = True
        return True

    @contextlib.contextmanager
    def _interruptible(self, what: str) -> Iterator[None]:
        """Ctrl-C during a start-up wait: :meth:`_abandon` what it opened, and a one-line
        :class:`~hw.netft_protocol.StartInterrupted` saying what was interrupted."""
        try:
            yield
        except KeyboardInterrupt:
            self._abandon()
            raise proto.StartInterrupted(
                f"interrupted (Ctrl-C) while {what}; nothing was started"
            ) from None

    @abstractmethod
    def _abandon(self) -> None:
        """Release what an interrupted start-up wait left half open."""

    def _reading(
        self, counts: tuple[int, ...], status: int, t: float, sequence: int
    ) -> WrenchReading:
        """One sample as a reading: a serious status means ``valid=False`` and, unless
        ``deliver_invalid``, a NaN wrench so that it cannot be used by accident."""
        serious = proto.classify_status(status) is proto.StatusClass.SERIOUS
        saturated = proto.is_saturated(status, self.device)
        if status:
            self.stats.last_status = status
        self.stats.invalid += serious
        self.stats.saturated += saturated
        if serious and not self.deliver_invalid:
            wrench = np.full(6, np.nan)
        else:
            wrench = np.asarray(counts, dtype=float) * self.si_per_count
        return WrenchReading(
            t=t,
            sequence=sequence,
            wrench_sensor=wrench,
            status=status,
            valid=not serious,
            saturated=saturated,
        )


def require_flag(name: str, value: object) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False; got {value!r}")
    return value


def require_int(name: str, value: object, low: int, high: int, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in {low}..{high} ({what}); got {value!r}")
    return value


def require_positive(name: str, value: object, unit: str, hint: str = "") -> float:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number ({unit}); got {value!r}{hint}")
    return float(value)


def require_seconds(name: str, value: object, upper: float) -> float:
    """A wait or timeout in s, at most ``upper``: a longer one only delays the error."""
    seconds = require_positive(name, value, "s")
    if seconds > upper:
        raise ValueError(
            f"{name} = {value!r} s is longer than any answer or start-up wait needs (at most "
            f"{upper:g} s); a longer one only delays the error: give at most that"
        )
    return seconds
