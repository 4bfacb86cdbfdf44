"""rdt_sequence accounting of one RDT stream: loss, duplicates, late and implausible records
(the plausibility limits and the window are arguments: the protocol does not state them)."""

from __future__ import annotations

import enum
from typing import NamedTuple

from hw.netft_protocol import SEQUENCE_MODULUS


def sequence_difference(newer: int, older: int) -> int:
    """``newer − older`` for 32-bit counters, in [−2^31, 2^31): positive when ``newer`` is
    ahead, correct across the wrap 2^32−1 → 0 (never the ~4e9 of an unsigned difference)."""
    return (newer - older + (1 << 31)) % SEQUENCE_MODULUS - (1 << 31)


class Arrival(enum.Enum):
    NEW = "new"  # ahead of everything seen: use it
    DUPLICATE = "duplicate"  # this sequence number was already received
    REORDERED = "reordered"  # older than the newest, not seen before (late)
    IMPLAUSIBLE = "implausible"  # a jump no real stream makes: bad content


class SequenceVerdict(NamedTuple):
    """``gap``: records skipped before a NEW one; ``recovered``: a late REORDERED record that
    fills a gap counted earlier (its loss should be un-counted); ``resynced``: the tracker
    jumped to a new numbering after ``resync_records`` consecutive records agreed on it."""

    arrival: Arrival
    gap: int = 0
    recovered: bool = False
    resynced: bool = False


class SequenceTracker:
    """Classifies rdt_sequence numbers of one stream as they arrive (loss, duplicates, order).

    Remembers which of the last ``window`` numbers arrived (a bit mask, as in an anti-replay
    window), so a late record can be told from a duplicate. A jump beyond ``max_ahead`` or
    ``max_jump`` is IMPLAUSIBLE (forged, or random bytes) and changes nothing, until
    ``resync_records`` such records in a row continue each other (steps of 1..``resync_step``)."""

    def __init__(
        self, *, last: int = 0, window: int, max_jump: int, resync_records: int, resync_step: int
    ) -> None:
        ints = (window, max_jump, resync_records, resync_step)
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in ints):
            raise TypeError("window, max_jump, resync_records and resync_step must be ints")
        if window < 1 or max_jump < window or resync_records < 2 or resync_step < 1:
            raise ValueError(
                "need window >= 1, max_jump >= window, resync_records >= 2, resync_step >= 1"
            )
        self.window = window
        self.max_jump = max_jump
        self.resync_records = resync_records
        self.resync_step = resync_step
        self.reset(last)

    def reset(self, last: int = 0) -> None:
        """Start a stream whose first record will be ``last + 1`` (RDT starts at 1)."""
        self.newest = last % SEQUENCE_MODULUS
        self._mask = 0  # bit k: sequence (newest - k) arrived
        self._span = 0  # stream positions up to newest (bits beyond it are not in the stream)
        self._run_last: int | None = None  # the latest implausible record of a run
        self._run_length = 0

    def observe(self, sequence: int, max_ahead: int | None = None) -> SequenceVerdict:
        """The verdict on ``sequence``; ``max_ahead``: the largest jump ahead that is plausible
        now (None: ``max_jump``)."""
        d = sequence_difference(sequence, self.newest)
        ahead = self.max_jump if max_ahead is None else min(max(max_ahead, 1), self.max_jump)
        if d > ahead or -d > self.max_jump:
            return self._implausible(sequence)
        self._run_last, self._run_length = None, 0
        if d > 0:
            self._advance(d)
            return SequenceVerdict(Arrival.NEW, gap=d - 1)
        age = -d
        if age < min(self._span, self.window):
            if self._mask >> age & 1:
                return SequenceVerdict(Arrival.DUPLICATE)
            self._mask |= 1 << age
            return SequenceVerdict(Arrival.REORDERED, recovered=True)
        # Older than the window (or than the stream): cannot tell; it is dropped either way.
        return SequenceVerdict(Arrival.REORDERED)

    def _advance(self, d: int) -> None:
        self._mask = ((self._mask << d) | 1) & ((1 << self.window) - 1) if d < self.window else 1
        self._span = min(self._span + d, SEQUENCE_MODULUS)
        self.newest = (self.newest + d) % SEQUENCE_MODULUS

    def _implausible(self, sequence: int) -> SequenceVerdict:
        previous, self._run_last = self._run_last, sequence
        continues = previous is not None and (
            0 < sequence_difference(sequence, previous) <= self.resync_step
        )
        self._run_length = self._run_length + 1 if continues else 1
        if self._run_length < self.resync_records:
            return SequenceVerdict(Arrival.IMPLAUSIBLE)
        d = sequence_difference(sequence, self.newest)
        self.reset(sequence - 1)
        self._advance(1)
        return SequenceVerdict(Arrival.NEW, gap=max(d - 1, 0), resynced=True)
