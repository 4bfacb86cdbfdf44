"""Faults a device emulator can inject into what it sends, shared by the UDP and CAN emulators.

Each rate is a probability per outgoing sample (datagram or reply set), drawn from the
emulator's own seeded generator so a run is reproducible. ``silence_after_s`` /
``silence_for_s`` make the device stop answering for a while (cable pulled, box rebooting).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

__all__ = ["FaultInjector", "FaultSpec"]


@dataclass(frozen=True)
class FaultSpec:
    """What goes wrong and how often (rates are probabilities in [0, 1] per sample).

    loss: the sample is not sent. reorder: it is held back and sent after the next one.
    duplicate: it is sent twice. stale: an old sample (the one ``stale_age`` samples back)
    is re-sent instead, with its old sequence number. status_error: the status word carries
    a serious error bit (``status_error_word``). saturation: the status word flags transducer
    saturation and the counts sit at the range limit. garbage: a packet of random bytes (wrong
    length or wrong header; never NaN: counts are integers on the wire). bus_error: (CAN) an
    error frame is sent instead. silence_after_s / silence_for_s: no output at all in
    [after, after + for) s of emulator time (``inf`` after: never).
    """

    loss: float = 0.0
    reorder: float = 0.0
    duplicate: float = 0.0
    stale: float = 0.0
    stale_age: int = 50
    status_error: float = 0.0
    status_error_word: int = 0x80000000 | 0x10000000  # summary + analog board error
    saturation: float = 0.0
    garbage: float = 0.0
    bus_error: float = 0.0
    silence_after_s: float = float("inf")
    silence_for_s: float = float("inf")
    seed: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in {"stale_age", "status_error_word", "seed"}:
                continue
            if f.name.startswith("silence"):
                if not value >= 0.0:
                    raise ValueError(f"FaultSpec.{f.name} must be >= 0 s; got {value}")
            elif not 0.0 <= value <= 1.0:
                raise ValueError(f"FaultSpec.{f.name} is a probability in [0, 1]; got {value}")
        if self.stale_age < 1:
            raise ValueError(f"FaultSpec.stale_age must be >= 1 sample; got {self.stale_age}")


class FaultInjector:
    """Draws, per sample, which faults of a :class:`FaultSpec` happen (seeded)."""

    def __init__(self, spec: FaultSpec | None = None) -> None:
        self.spec = spec or FaultSpec()
        self._rng = np.random.default_rng(self.spec.seed)

    def happens(self, name: str) -> bool:
        """True with probability ``spec.<name>`` (no draw when the rate is 0)."""
        rate = getattr(self.spec, name)
        return rate > 0.0 and bool(self._rng.random() < rate)

    def silent(self, t_s: float) -> bool:
        """True while the device is silenced at emulator time ``t_s`` (s)."""
        start = self.spec.silence_after_s
        return start <= t_s < start + self.spec.silence_for_s

    def random_bytes(self, size: int) -> bytes:
        return self._rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()

    def randint(self, low: int, high: int) -> int:
        return int(self._rng.integers(low, high))
