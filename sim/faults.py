"""Faults the UDP and CAN device emulators inject into what they send, drawn per outgoing
sample (datagram or reply set) from the emulator's own seeded generator: reproducible."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class FaultSpec:
    """What goes wrong and how often (probabilities in [0, 1] per sample): loss, reorder (sent
    after the next one), duplicate, stale (the sample ``stale_age`` back re-sent with its old
    sequence number), status_error (``status_error_word``), saturation (flagged, counts at the
    limit), garbage (random bytes: wrong length or header), bus_error (CAN: an error frame);
    no output at all in [silence_after_s, + silence_for_s) of emulator time (cable pulled)."""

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

    def fires(self, name: str, injected: Counter[str]) -> bool:
        """:meth:`happens`, counted in ``injected`` (the emulator's counter) when it does."""
        happens = self.happens(name)
        if happens:
            injected[name] += 1
        return happens

    def silent(self, t_s: float) -> bool:
        """True while the device is silenced at emulator time ``t_s`` (s)."""
        start = self.spec.silence_after_s
        return start <= t_s < start + self.spec.silence_for_s

    def random_bytes(self, size: int) -> bytes:
        return self._rng.integers(0, 256, size=size, dtype=np.uint8).tobytes()

    def randint(self, low: int, high: int) -> int:
        return int(self._rng.integers(low, high))
