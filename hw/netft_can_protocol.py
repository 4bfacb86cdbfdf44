"""ATI Net F/T CAN protocol (the box's basic, non-DeviceNet one): IDs, opcodes, reply codecs.

Protocol (ATI Net F/T manual 9620-05-NET FT, section 15; docs/references.md):

* Every message uses an 11-bit identifier relative to a base address set by the box's DIP
  switches. The host sends one-byte commands to ``base``: REQUEST SHORT ``0x02``, BIAS
  ``0x04`` (zeroes F/T at the current load), CLEAR THRESHOLD LATCH, REQUEST LONG.
* REQUEST SHORT answers with two 8-byte frames: ``base+5`` = Fx, Tx, Fy, Ty and ``base+6`` =
  Fz, Tz, status, sample number, each a 16-bit little-endian two's-complement integer.
* REQUEST LONG answers with four 8-byte frames of 32-bit little-endian values.
* A request makes the box copy its current sample into an output buffer and send it; a new
  request that arrives during a transmission aborts that transmission.
* Byte order is little-endian (the opposite of UDP RDT): ATI's example bytes
  ``0F CF DA FD`` are ``0xFDDACF0F`` = −35991793.

The tags say how sure each fact is: [V] read in the manual, [I] inferred, [U] unknown (a
guess; an option of :class:`hw.netft_can.NetFTCAN`). Pure functions, no bus here.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import NamedTuple

MAX_STANDARD_ID = 0x7FF
DEFAULT_BASE_ID = 0x000  # [U] not documented; our assumption: all DIP switches off
OPCODE_REQUEST_SHORT = 0x02  # [V]
OPCODE_BIAS = 0x04  # [V]
OPCODE_REQUEST_LONG = 0x01  # [I]
OPCODE_CLEAR_LATCH = 0x08  # [U] a guess
SHORT_REPLY_OFFSETS = (5, 6)  # [V]
LONG_REPLY_OFFSETS = (1, 2, 3, 4)  # [I]


class RawSample(NamedTuple):
    """One decoded reply set as on the wire: ``counts`` in (Fx, Fy, Fz, Tx, Ty, Tz) order,
    ``status`` (16 bits in short mode, 32 in long) and the unsigned ``sample`` number."""

    counts: tuple[int, int, int, int, int, int]
    status: int
    sample: int


def decode_short_reply(frame1: bytes, frame2: bytes) -> RawSample:
    """Decode a REQUEST SHORT answer (frames base+5 and base+6); forces and torques signed,
    status and sample number read as unsigned bit patterns."""
    fx, tx, fy, ty = struct.unpack("<4h", frame1)
    fz, tz, status, sample = struct.unpack("<2h2H", frame2)
    return RawSample((fx, fy, fz, tx, ty, tz), status, sample)


def decode_long_reply(frames: Sequence[bytes]) -> RawSample:
    """Decode a REQUEST LONG answer of four 8-byte frames [I]: (Fx, Tx), (Fy, Ty), (Fz, Tz) as
    signed 32-bit little-endian, then (status, sample) as unsigned 32-bit little-endian."""
    if len(frames) != 4:
        raise ValueError(f"a long reply has 4 frames; got {len(frames)}")
    fx, tx, fy, ty, fz, tz = struct.unpack("<6i", b"".join(frames[:3]))
    status, sample = struct.unpack("<2I", frames[3])
    return RawSample((fx, fy, fz, tx, ty, tz), status, sample)


class SampleNumberUnwrapper:
    """Unwraps a device's ``bits``-bit sample number into an unbounded sequence.

    The step from the newest number seen is the signed difference modulo ``2**bits``, so the
    wrap (65535 → 0) is a step of +1 and a late older number is a negative step. This is
    unambiguous while samples are never more than ``2**(bits-1) - 1`` numbers apart."""

    NEW, DUPLICATE, OLDER = "new", "duplicate", "older"

    def __init__(self, bits: int) -> None:
        self._modulus = 1 << bits
        self._half = 1 << (bits - 1)
        self.newest: int | None = None

    def reanchor(self) -> None:
        """Forget the newest number: the next one is accepted as new, whatever it is."""
        self.newest = None

    def classify(self, raw: int) -> tuple[str, int]:
        """``(kind, sequence)`` of wire number ``raw``; a ``NEW`` one becomes the newest."""
        raw %= self._modulus
        if self.newest is None:
            self.newest = raw
            return self.NEW, raw
        step = (raw - self.newest + self._half) % self._modulus - self._half  # signed
        sequence = self.newest + step
        if step > 0:
            self.newest = sequence
            return self.NEW, sequence
        return (self.DUPLICATE if step == 0 else self.OLDER), sequence
